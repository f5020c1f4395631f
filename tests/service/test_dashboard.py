"""The dashboard at / against the real stack (API, Redis, SeaweedFS, a Celery worker):
its option endpoints over HTTP, then Debian's chromium (headless, WebGL on
SwiftShader) driven by its chromedriver: sign in, upload the example scan, watch
the job succeed, open the job page, check the viewer drew the mesh and the
confidence legend is shown. Screenshots go to the test's tmp dir;
``GEOLA_UPDATE_SCREENSHOT=1`` also copies one to docs/img/dashboard.png."""

from __future__ import annotations

import io
import os
import secrets
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

from pipeline.config import Mode

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "examples" / "angle_pipe.ply"
CHROMIUM, CHROMEDRIVER = Path("/usr/bin/chromium"), Path("/usr/bin/chromedriver")


def test_page_config_and_validation(api_url, client):
    import httpx

    page = httpx.get(api_url + "/", timeout=30)
    assert page.status_code == 200 and "geola dashboard" in page.text
    assert httpx.get(api_url + "/dashboard/static/vendor/three.module.js").status_code == 200
    cfg = httpx.get(api_url + "/v1/dashboard/config").json()
    assert cfg["options"]["mode"]["enum"] == [m.value for m in Mode]
    assert cfg["options"]["formats"]["enum"] == ["ply", "obj", "glb"]
    assert cfg["options"]["resolution"]["maximum"] == 512 and cfg["storage_backend"] == "s3"
    assert "succeeded" in cfg["states"] and len(cfg["colormap"]) >= 2
    bad = client.post("/v1/dashboard/validate", json={"resolution": "17"})
    assert bad.status_code == 422 and "even integer >= 8" in bad.json()["detail"]
    bad = client.post("/v1/dashboard/validate", json={"formats": "ply,stl"})
    assert bad.status_code == 422 and "stl" in bad.json()["detail"]
    ok = client.post("/v1/dashboard/validate", json={"resolution": "64", "tags": "a,b"})
    assert (
        ok.status_code == 200 and ok.json()["resolution"] == 64 and ok.json()["tags"] == ["a", "b"]
    )
    assert httpx.post(api_url + "/v1/dashboard/validate", json={}).status_code == 401


@pytest.fixture
def browser(tmp_path):
    if not (CHROMIUM.exists() and CHROMEDRIVER.exists()):
        pytest.skip(
            "Debian's chromium and chromium-driver are needed (scripts/test.sh installs them)"
        )
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = str(CHROMIUM)
    for arg in (
        "--headless=new",
        "--no-sandbox",
        "--disable-dev-shm-usage",
        "--window-size=1400,1050",
        "--use-angle=swiftshader",
        "--enable-unsafe-swiftshader",
        "--ignore-gpu-blocklist",
        f"--user-data-dir={tmp_path / 'profile'}",
    ):
        opts.add_argument(arg)
    driver = webdriver.Chrome(service=Service(str(CHROMEDRIVER)), options=opts)
    driver.set_page_load_timeout(60)
    yield driver
    driver.quit()


def _wait(what, fn, timeout: float, poll: float = 0.25):
    deadline = time.monotonic() + timeout
    while True:
        try:
            out = fn()
            if out:
                return out
        except Exception:  # element not there yet, stale element
            if time.monotonic() > deadline:
                raise
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(poll)


def _pixels(png: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.float64)


def test_dashboard_upload_watch_view(browser, api_url, api_keys, worker, tmp_path):
    from selenium.webdriver.common.by import By

    d = browser
    shots = tmp_path / "screenshots"
    shots.mkdir()
    d.get(api_url + "/")
    key = _wait("sign-in form", lambda: d.find_element(By.ID, "key"), 30)
    key.send_keys("gk_wrong_key")
    d.find_element(By.CSS_SELECTOR, "#signin-form button").click()
    _wait("refusal", lambda: "not valid" in d.find_element(By.ID, "signin-error").text, 15)
    key.clear()
    key.send_keys(api_keys["alpha"])
    d.find_element(By.CSS_SELECTOR, "#signin-form button").click()
    _wait("the app", lambda: d.find_element(By.ID, "app").is_displayed(), 15)
    assert d.execute_script("return sessionStorage.getItem('geola.apiKey')") == api_keys["alpha"]

    # the options as the API offers them; a bad resolution is refused with its message
    form = _wait(
        "options", lambda: d.find_element(By.CSS_SELECTOR, "#options input[name=resolution]"), 15
    )
    form.clear()
    form.send_keys("17")
    _wait("422", lambda: "even integer" in d.find_element(By.ID, "options-error").text, 15)
    form.clear()
    form.send_keys("64")
    _wait("valid options", lambda: d.find_element(By.ID, "options-error").text == "", 15)
    tag = "dash" + secrets.token_hex(3)
    d.find_element(By.CSS_SELECTOR, "#options input[name=tags]").send_keys(tag)
    _wait("valid options", lambda: d.find_element(By.ID, "options-error").text == "", 15)
    time.sleep(0.5)  # the last option check answers

    files = d.find_element(By.ID, "files")
    d.execute_script("arguments[0].hidden = false", files)
    files.send_keys(str(EXAMPLE))
    link = _wait(
        "upload queued",
        lambda: d.find_element(By.CSS_SELECTOR, "#uploads li .msg a"),
        60,
    )
    job_id = link.text
    assert d.find_element(By.CSS_SELECTOR, "#uploads li progress").get_attribute("value") == "100"

    # the job list follows the job live, filtered by its tag
    d.find_element(By.ID, "f-tag").send_keys(tag)
    row = f"#jobs tr[data-id='{job_id}']"
    seen = set()

    def ended():
        st = d.find_element(By.CSS_SELECTOR, row).get_attribute("data-state")
        seen.add(st)
        return st if st not in ("queued", "running") else None

    state = _wait("the job to end", ended, 180, poll=0.5)
    assert state == "succeeded", (state, d.find_element(By.CSS_SELECTOR, row).text)
    cells = d.find_element(By.CSS_SELECTOR, row).text
    assert "coverage" in cells and "total" in cells, cells
    d.save_screenshot(str(shots / "jobs.png"))

    # the job page: the viewer draws the mesh coloured by distance, with the legend
    d.find_element(By.CSS_SELECTOR, f"{row} a[href='#/job/{job_id}']").click()
    _wait(
        "viewer drawn",
        lambda: d.find_element(By.ID, "viewer").get_attribute("data-state") == "drawn",
        60,
    )
    legend = d.find_element(By.ID, "legend")
    assert legend.is_displayed() and "Distance to the nearest input point" in legend.text
    ticks = d.find_element(By.ID, "legend-ticks").text.split()
    assert len(ticks) == 5 and float(ticks[0]) == 0 and float(ticks[-1].rstrip("+")) > 0
    time.sleep(0.5)
    canvas = d.find_element(By.CSS_SELECTOR, "#viewer canvas")
    img = _pixels(canvas.screenshot_as_png)
    background = np.array([0x20, 0x26, 0x2E], dtype=np.float64)
    differs = np.abs(img - background).sum(axis=2) > 30
    assert img.std() > 8 and differs.mean() > 0.03, (img.std(), differs.mean())
    (shots / "canvas.png").write_bytes(canvas.screenshot_as_png)
    d.find_element(By.ID, "v-wire").click()
    time.sleep(0.3)
    wire = _pixels(canvas.screenshot_as_png)
    assert np.abs(wire - img).mean() > 0.5  # the toggle redrew the mesh as a wireframe
    d.find_element(By.ID, "v-wire").click()
    time.sleep(0.3)
    details = d.find_element(By.ID, "job-details").text
    assert "mesh.ply" in details and "report.json" in details and "p95" in details
    d.save_screenshot(str(shots / "job.png"))
    if os.environ.get("GEOLA_UPDATE_SCREENSHOT") == "1":
        (ROOT / "docs" / "img").mkdir(exist_ok=True)
        shutil.copy(shots / "job.png", ROOT / "docs" / "img" / "dashboard.png")
    print("screenshots in", shots)
