"""Temp files live in the service temp dir and do not outlive a SIGKILLed API or worker."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx

from core.tempdir import process_dir, sweep
from tests.paths import SCANS

from .api.helpers import submit, wait_for


def _wait(pred, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        got = pred()
        if got:
            return got
        time.sleep(0.1)
    raise AssertionError(f"{what} not within {timeout} s")


def test_sweep_removes_only_dead_processes_folders(tmp_path):
    code = "import sys; from core.tempdir import process_dir; print(process_dir(sys.argv[1]))"
    child = subprocess.Popen(
        [sys.executable, "-c", code + "; sys.stdout.flush(); import time; time.sleep(60)",
         str(tmp_path)], stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    dead = Path(child.stdout.readline().strip())
    (dead / "geola-up-x.npy").write_bytes(b"x" * 1000)
    mine = process_dir(tmp_path, "worker")
    (tmp_path / "other-file").write_text("not ours")
    assert sweep(tmp_path) == []  # the child is alive
    child.kill()
    child.wait()
    assert sweep(tmp_path) == [dead] and not dead.exists()
    assert mine.is_dir() and (tmp_path / "other-file").exists()


def _slow_upload(url: str, key: str, stop: threading.Event) -> None:
    """A multipart upload that sends 256 KiB of the file and then stalls."""
    boundary = "b0undary"

    def body():
        yield (
            f'--{boundary}\r\nContent-Disposition: form-data; name="file"; '
            f'filename="big.npy"\r\nContent-Type: application/octet-stream\r\n\r\n'
        ).encode()
        yield b"\x93NUMPY" + b"\0" * (256 * 1024)
        stop.wait(60)
        yield f"\r\n--{boundary}--\r\n".encode()

    try:
        httpx.post(
            url + "/v1/jobs", content=body(), timeout=60,
            headers={"X-API-Key": key, "Content-Type": f"multipart/form-data; boundary={boundary}"},
        )  # fmt: skip
    except httpx.HTTPError:
        pass  # the API was killed under it


def test_killed_api_and_worker_leave_nothing_after_restart(service_env, api_keys, tmp_path):
    from service.stack import free_port, start_api, start_worker, stop

    temp = tmp_path / "geola-tmp"
    env = dict(service_env, GEOLA_TEMP_DIR=str(temp))
    env["GEOLA_QUEUE_GPU"] += "-tmp"
    env["GEOLA_QUEUE_CPU"] += "-tmp"
    queues = [env["GEOLA_QUEUE_GPU"], env["GEOLA_QUEUE_CPU"]]
    procs: dict[str, subprocess.Popen] = {}
    stop_upload = threading.Event()
    try:
        port = free_port()
        procs["api"] = start_api(env, port=port, log=tmp_path / "api.log")
        url = f"http://127.0.0.1:{port}"
        t = threading.Thread(target=_slow_upload, args=(url, api_keys["alpha"], stop_upload))
        t.start()
        spooled = _wait(
            lambda: [p for p in temp.glob("api-*/geola-up-*") if p.stat().st_size > 0],
            20, "a spooled upload",
        )  # fmt: skip
        os.killpg(procs["api"].pid, signal.SIGKILL)
        procs["api"].wait(5)
        stop_upload.set()
        t.join(10)
        assert spooled[0].exists()  # a SIGKILL runs no clean-up

        # the worker: SIGKILLed while a job has its input in the worker's folder
        procs["worker"] = start_worker(env, queues=queues, name="tmp1@%h", log=tmp_path / "w.log")
        procs["api"] = start_api(env, port=port, log=tmp_path / "api.log")  # start-up sweeps
        assert not spooled[0].parent.exists()
        client = httpx.Client(base_url=url, headers={"X-API-Key": api_keys["alpha"]}, timeout=30)
        r = submit(client, SCANS / "laspy_autzen_trim.laz", resolution=128)
        assert r.status_code == 202, r.text
        wait_for(client, r.json()["id"], {"running"}, poll=0.1, timeout=60)
        job_dir = _wait(lambda: list(temp.glob("worker-*/job-*")), 30, "the job's temp dir")[0]
        os.killpg(procs["worker"].pid, signal.SIGKILL)
        procs["worker"].wait(5)
        assert job_dir.exists()
        procs["worker"] = start_worker(env, queues=queues, name="tmp2@%h", log=tmp_path / "w.log")
        _wait(lambda: not job_dir.parent.exists(), 30, "the dead worker's folder removed")
        client.close()
    finally:
        stop_upload.set()
        for p in procs.values():
            stop(p, grace=5)
