"""Schemathesis against the live API (S3 backend, real Redis): no 5xx, responses match the spec.

Bounded: a few examples per operation (coverage + fuzzing phases), one worker,
about 20-60 s. Tenant beta's key, so alpha's rate-limit bucket is untouched.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

CHECKS = (
    "not_a_server_error,response_schema_conformance,status_code_conformance,"
    "content_type_conformance"
)


def test_schemathesis_finds_no_5xx_and_no_schema_violation(api_url, api_keys, tmp_path):
    st = Path(sys.executable).parent / "st"
    cmd = [
        str(st), "run", api_url + "/openapi.json", "-H", f"X-API-Key: {api_keys['beta']}",
        "--max-examples", "5", "--phases", "coverage,fuzzing", "-c", CHECKS, "-w", "1",
        "--request-timeout", "30", "--seed", "16",
    ]  # fmt: skip
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=240, cwd=tmp_path)
    assert out.returncode == 0, out.stdout[-8000:] + out.stderr[-2000:]
