"""``geola serve`` supervises its children: one that dies is restarted, or serve gives up naming it."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import httpx
import pytest

from service.stack import free_port
from service.supervise import ChildFailed, Supervisor


def _sleeper() -> subprocess.Popen:
    return subprocess.Popen(["sleep", "60"], start_new_session=True)


def test_supervisor_restarts_with_backoff_then_gives_up(tmp_path, capsys):
    sup = Supervisor(max_restarts=2, backoff=0.2, state_file=tmp_path / "s.json")
    try:
        first = sup.add("sleeper", _sleeper)
        sup.add("crasher", lambda: subprocess.Popen(["false"], start_new_session=True))
        os.killpg(first.pid, signal.SIGKILL)
        first.wait(5)
        deadline = time.monotonic() + 10
        with pytest.raises(ChildFailed, match="crasher exited with code 1 after 2 restart"):
            while time.monotonic() < deadline:
                sup.check()
                time.sleep(0.05)
        sleeper = sup.children[0]
        assert sleeper.restarts == 1 and sleeper.pid != first.pid
        assert sleeper.handle.poll() is None
        state = json.loads((tmp_path / "s.json").read_text())
        assert state["children"]["sleeper"]["pid"] == sleeper.pid
        err = capsys.readouterr().err
        assert "sleeper (pid" in err and "exited with code -9; restarting in 0 s" in err
        assert "crasher restarted" in err
    finally:
        sup.stop_all()
    assert not (tmp_path / "s.json").exists()


def _wait(pred, timeout, what):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            if pred():
                return
        except (httpx.HTTPError, OSError, ValueError, KeyError):
            pass
        time.sleep(0.3)
    raise AssertionError(f"{what} not within {timeout} s")


def test_serve_restarts_a_killed_child(tmp_path, redis_prefix):
    """SIGKILL the API, the Redis serve started and the worker: each comes back and the API
    answers; with GEOLA_SERVE_MAX_RESTARTS=1 a second worker death ends serve with code 1."""
    tag = os.urandom(3).hex()
    redis_url = f"redis://127.0.0.1:{free_port()}/0"  # serve's own redis-server (a child)
    env = {k: v for k, v in os.environ.items() if not k.startswith("GEOLA_")} | {
        "GEOLA_REDIS_PREFIX": f"{redis_prefix}sup{tag}:",
        "GEOLA_QUEUE_GPU": f"gpu-sup-{tag}",
        "GEOLA_QUEUE_CPU": f"cpu-sup-{tag}",
        "GEOLA_SERVE_MAX_RESTARTS": "1",
        "GEOLA_TEMP_DIR": str(tmp_path / "tmp"),
        "CUDA_VISIBLE_DEVICES": "",
        "OMP_NUM_THREADS": "1",
    }
    port = free_port()
    data = tmp_path / "var"
    cmd = [sys.executable, "-m", "pipeline", "serve", "--port", str(port), "--data-dir", str(data)]
    cmd += ["--redis-url", redis_url]
    serve = subprocess.Popen(cmd, env=env, stderr=subprocess.PIPE, text=True)
    url = f"http://127.0.0.1:{port}"
    state_file = data / "serve.json"

    def pids() -> dict[str, int]:
        return {n: c["pid"] for n, c in json.loads(state_file.read_text())["children"].items()}

    def ready() -> bool:
        body = httpx.get(url + "/readyz", timeout=3).json()
        return body["status"] == "ready" and body["workers"]["count"] >= 1

    try:
        _wait(ready, 90, "stack ready")
        assert set(pids()) == {"redis", "worker-cpu0", "api"}
        for name in ("api", "redis", "worker-cpu0"):
            old = pids()[name]
            os.killpg(old, signal.SIGKILL)
            _wait(lambda n=name, o=old: pids()[n] != o, 30, f"{name} restarted")
            _wait(ready, 60, f"ready after {name} was killed")
            assert httpx.get(url + "/healthz", timeout=3).status_code == 200
        os.killpg(pids()["worker-cpu0"], signal.SIGKILL)  # second death: past the cap
        assert serve.wait(30) == 1
        err = serve.stderr.read()
        assert "worker-cpu0 exited with code -9 after 1 restart(s); giving up" in err, err
        assert "api (pid" in err and "redis restarted" in err
        assert not state_file.exists()  # everything stopped
    finally:
        if serve.poll() is None:
            serve.send_signal(signal.SIGTERM)
            serve.wait(60)
