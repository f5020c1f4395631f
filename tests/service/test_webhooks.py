"""Completion webhooks on the real stack: a receiver on 127.0.0.1 that fails twice."""

from __future__ import annotations

import json
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest

from core.webhooks import SIGNATURE_HEADER, check_callback_url, sign, verify
from tests.paths import SCANS

from .api.helpers import submit, wait_for


class Receiver:
    """An http.server in a thread: answers ``fail`` times 500, then 200; keeps each request."""

    def __init__(self, fail: int) -> None:
        self.fail, self.requests = fail, []
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self):
                body = self.rfile.read(int(self.headers["Content-Length"]))
                outer.requests.append((dict(self.headers), body))
                code = 500 if len(outer.requests) <= outer.fail else 200
                self.send_response(code)
                self.send_header("Content-Length", "0")
                self.end_headers()

            def log_message(self, *a):
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.server.server_port}/hook"
        threading.Thread(target=self.server.serve_forever, daemon=True).start()

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()


def test_sign_and_verify_with_a_replay_window():
    body = b'{"id": "x"}'
    header = sign("whsec_k", body, t=1_000_000)
    assert verify("whsec_k", body, header, now=1_000_100)
    assert not verify("whsec_k", body, header, now=1_000_400)  # outside 300 s
    assert not verify("whsec_other", body, header, now=1_000_100)
    assert not verify("whsec_k", body + b" ", header, now=1_000_100)
    assert not verify("whsec_k", body, "t=abc,v1=00", now=1_000_100)
    for bad in ("ftp://h/x", "javascript:alert(1)", "http://", "http://u:p@h/", "h" * 3000):
        with pytest.raises(ValueError):
            check_callback_url(bad)
    assert check_callback_url(" https://example.org/hook ") == "https://example.org/hook"


def test_callback_url_is_validated(client):
    path = SCANS / "pcl_lamppost.pcd"
    r = submit(client, path, callback_url="file:///etc/passwd")
    assert r.status_code == 422 and "callback_url" in r.json()["detail"], r.text
    r = submit(client, path, callback_url="http://x/" + "a" * 2100)
    assert r.status_code == 422, r.text


def test_webhook_signed_retried_and_recorded(client, worker):
    rx = Receiver(fail=2)
    try:
        r = submit(client, SCANS / "pcl_lamppost.pcd", resolution=64, callback_url=rx.url)
        assert r.status_code == 202, r.text
        assert r.json()["callback_url"] == rx.url
        job_id = r.json()["id"]
        wait_for(client, job_id, timeout=120)
        deadline = time.monotonic() + 60  # backoff 2 s, then 4 s (+-20 %)
        while time.monotonic() < deadline:
            job = client.get(f"/v1/jobs/{job_id}").json()
            if len(job["webhooks"]) >= 3:
                break
            time.sleep(0.3)
        attempts = job["webhooks"]
        assert [a["attempt"] for a in attempts] == [1, 2, 3], attempts
        assert [a["status"] for a in attempts] == [500, 500, 200]
        assert attempts[0]["error"] == "HTTP 500" and attempts[2]["error"] is None
        assert all(a["state"] == job["state"] for a in attempts)
        assert len(rx.requests) == 3
        secret = client.get("/v1/webhooks/secret").json()["secret"]
        for headers, body in rx.requests:
            assert verify(secret, body, headers[SIGNATURE_HEADER])
            assert headers["X-Geola-Event"] == f"job.{job['state']}"
        bodies = {body for _, body in rx.requests}
        assert len(bodies) == 1  # every attempt carries the same record
        sent = json.loads(bodies.pop())
        assert "webhooks" not in sent
        assert {k: v for k, v in job.items() if k not in ("webhooks", "updated_at")} == {
            k: v for k, v in sent.items() if k != "updated_at"
        }
        gap1 = _t(attempts[1]["at"]) - _t(attempts[0]["at"])
        gap2 = _t(attempts[2]["at"]) - _t(attempts[1]["at"])
        assert gap2 > gap1 > 1.0  # exponential
    finally:
        rx.close()


def _t(iso: str) -> float:
    from core.jobs import parse_time

    return parse_time(iso)
