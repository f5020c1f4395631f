"""GET /metrics on the real stack, parsed with prometheus_client's own parser."""

from __future__ import annotations

import time

import httpx
from prometheus_client.parser import text_string_to_metric_families

from tests.paths import SCANS


def _scrape(api_url: str) -> dict:
    r = httpx.get(api_url + "/metrics", timeout=30)
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
    return {f.name: f for f in text_string_to_metric_families(r.text)}


def _value(family, **labels) -> float:
    return sum(
        s.value for s in family.samples if all(s.labels.get(k) == v for k, v in labels.items())
        and s.name in (family.name, family.name + "_total")
    )  # fmt: skip


def test_metrics(api_url, client, worker):
    before = _scrape(api_url)
    up0 = _value(before["geola_upload_bytes"]) if "geola_upload_bytes" in before else 0.0
    data = (SCANS / "laspy_simple.las").read_bytes()
    r = client.post(
        "/v1/jobs", files={"file": ("laspy_simple.las", data)}, data={"resolution": "64"}
    )
    assert r.status_code == 202, r.text
    job_id = r.json()["id"]
    deadline = time.monotonic() + 180
    while client.get(f"/v1/jobs/{job_id}").json()["state"] in ("queued", "running"):
        assert time.monotonic() < deadline
        time.sleep(0.5)
    time.sleep(10.5)  # the records' cache
    fams = _scrape(api_url)
    assert _value(fams["geola_upload_bytes"]) - up0 >= len(data)
    assert fams["geola_jobs"].type == "gauge"
    assert _value(fams["geola_jobs"], state="succeeded") >= 1
    stage = fams["geola_stage_duration_seconds"]
    assert stage.type == "histogram"
    count = [s for s in stage.samples if s.name.endswith("_count") and s.labels["stage"] == "udf"]
    assert count and count[0].value >= 1
    inf = [s for s in stage.samples if s.labels.get("le") == "+Inf" and s.labels["stage"] == "udf"]
    assert inf[0].value == count[0].value
    depth = fams["geola_queue_depth"]
    assert {s.labels["queue"] for s in depth.samples} == {
        worker.env["GEOLA_QUEUE_GPU"],
        worker.env["GEOLA_QUEUE_CPU"],
    }
    http = fams["geola_http_request_duration_seconds"]
    routes = {s.labels["route"] for s in http.samples}
    assert "/v1/jobs/{job_id}" in routes and "/v1/jobs" in routes
    posted = [
        s for s in http.samples
        if s.name.endswith("_count") and s.labels["route"] == "/v1/jobs"
        and s.labels["method"] == "POST" and s.labels["status"] == "202"
    ]  # fmt: skip
    assert posted and posted[0].value >= 1
