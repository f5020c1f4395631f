"""``geola serve --check`` brings up API + worker on the embedded defaults and reports ready."""

from __future__ import annotations

import json
import os
import secrets
import subprocess
import sys

from service.stack import free_port


def test_serve_check(tmp_path, redis_url, redis_prefix):
    tag = secrets.token_hex(3)
    env = {
        k: v for k, v in os.environ.items() if not k.startswith("GEOLA_")
    } | {
        "GEOLA_REDIS_URL": redis_url,
        "GEOLA_REDIS_PREFIX": f"{redis_prefix}serve{tag}:",
        "GEOLA_QUEUE_GPU": f"gpu-serve-{tag}",
        "GEOLA_QUEUE_CPU": f"cpu-serve-{tag}",
        "CUDA_VISIBLE_DEVICES": "",
    }  # fmt: skip
    port = free_port()
    cmd = [sys.executable, "-m", "pipeline", "serve", "--check", "--port", str(port)]
    cmd += ["--data-dir", str(tmp_path / "var")]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    assert out.returncode == 0, out.stdout + out.stderr
    lines = out.stdout.strip().splitlines()
    status = json.loads(lines[-1])
    assert status["status"] == "ready" and status["workers"]["count"] == 1
    assert status["storage"]["backend"] == "local"
    assert any(line.startswith("API key for tenant 'local'") for line in lines)
    assert (tmp_path / "var" / "storage" / "_system" / "api-keys.json").is_file()
