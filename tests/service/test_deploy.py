"""docker-compose.yml and the Dockerfile, checked statically (no docker engine here).

The checks are the mistakes that would only show at ``docker compose up``: a
setting name the code does not read, a command naming a module that does not
exist, a service without a health check, an API that starts before its broker.
"""

from __future__ import annotations

import importlib
import re

import pytest
import yaml

from core.config import Settings
from tests.paths import REPO


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load((REPO / "docker-compose.yml").read_text())


def test_services_and_health_checks(compose):
    services = compose["services"]
    assert set(services) == {"api", "worker", "worker-cpu", "redis", "seaweedfs"}
    for name, svc in services.items():
        assert "healthcheck" in svc and svc["healthcheck"]["test"], name
    for name in ("api", "worker", "worker-cpu"):
        deps = services[name]["depends_on"]
        assert deps["redis"]["condition"] == deps["seaweedfs"]["condition"] == "service_healthy"
    assert "/readyz" in " ".join(services["api"]["healthcheck"]["test"])
    for name, svc in services.items():  # a container that dies comes back (docker's supervision)
        assert svc.get("restart") in ("unless-stopped", "always", "on-failure"), name
        hc = svc["healthcheck"]
        assert hc.get("interval") and hc.get("retries", 0) >= 1, name
    assert set(compose["volumes"]) >= {"redis-data", "seaweed-data"}
    assert services["redis"]["volumes"][0].startswith("redis-data:")
    assert services["seaweedfs"]["volumes"][0].startswith("seaweed-data:")


def test_gpu_worker_and_cpu_profile(compose):
    gpu = compose["services"]["worker"]
    dev = gpu["deploy"]["resources"]["reservations"]["devices"][0]
    assert (
        dev["driver"] == "nvidia" and "gpu" in dev["capabilities"] and len(dev["device_ids"]) == 1
    )
    assert gpu["environment"]["GEOLA_DEVICE"] == "cuda"
    assert "profiles" not in gpu
    cpu = compose["services"]["worker-cpu"]
    assert cpu["profiles"] == ["cpu"] and cpu["environment"]["GEOLA_DEVICE"] == "cpu"
    assert "deploy" not in cpu
    for svc in (gpu, cpu):
        cmd = svc["command"]
        assert cmd[:4] == ["celery", "-A", "worker.app", "worker"]
        assert cmd[cmd.index("-c") + 1] == "1"  # one process per GPU
        queues = cmd[cmd.index("-Q") + 1].split(",")
        assert Settings().queue_gpu in queues


def test_every_geola_variable_is_a_setting(compose):
    fields = {f"GEOLA_{n.upper()}" for n in Settings.model_fields}
    for name, svc in compose["services"].items():
        for var in svc.get("environment", {}) or {}:
            if var.startswith("GEOLA_"):
                assert var in fields, f"{name}: {var} is not a setting"
    env = compose["services"]["api"]["environment"]
    assert env["GEOLA_STORAGE_BACKEND"] == "s3"
    assert env["GEOLA_S3_ENDPOINT_URL"] == "http://seaweedfs:8333"
    assert env["GEOLA_REDIS_URL"].startswith("redis://redis:6379")
    assert int(env["GEOLA_VISIBILITY_TIMEOUT_S"]) > int(env["GEOLA_JOB_TIME_LIMIT_S"])


def test_commands_name_real_modules(compose):
    api_cmd = compose["services"]["api"]["command"]
    module, attr = api_cmd[1].split(":")
    assert api_cmd[0] == "uvicorn" and hasattr(importlib.import_module(module), attr)
    assert hasattr(importlib.import_module("worker.app"), "app")
    sw = compose["services"]["seaweedfs"]["command"][0]
    assert "weed mini" in sw and "-s3.config=/tmp/s3.json" in sw


def test_dockerfile():
    text = (REPO / "Dockerfile").read_text()
    lines = [
        ln.strip() for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")
    ]
    assert lines[0].startswith("FROM python:3.11")
    for src in re.findall(r"^COPY (\S+)", text, flags=re.M):
        assert (REPO / src).exists(), src
    assert re.search(r'pip install .*"\.\[service\]"', text)
    assert not re.search(r"pip install[^\n]*\btorch\b(?!==)", text)  # never an unpinned torch
    assert "USER geola" in text and "EXPOSE 8000" in text
    fields = {f"GEOLA_{n.upper()}" for n in Settings.model_fields}
    for var in re.findall(r"\b(GEOLA_[A-Z0-9_]+)=", text):
        assert var in fields, f"Dockerfile: {var} is not a setting"
    cmd = re.search(r"^CMD (.+)$", text, flags=re.M).group(1)
    assert "service.api.main:app" in cmd
    pyproject = (REPO / "pyproject.toml").read_text()
    assert re.search(r"^service = \[", pyproject, flags=re.M)
