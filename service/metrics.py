"""``GET /metrics`` in the Prometheus text format (``prometheus_client``).

- ``geola_http_request_duration_seconds`` (histogram: method, route template, status)
  and ``geola_upload_bytes_total`` (bytes of accepted ``POST /v1/jobs`` bodies),
  observed by a middleware in the API process;
- at scrape time, from the job records in storage (cached ``CACHE_S`` seconds,
  every tenant): ``geola_jobs`` (gauge by state) and
  ``geola_stage_duration_seconds`` (histogram by stage, over finished jobs'
  timings), and from Redis ``geola_queue_depth`` (messages waiting per Celery queue).

Each API process has its own registry (one per app), so tests that build several
apps do not collide.
"""

from __future__ import annotations

import json
import threading
import time
from collections import Counter as Tally

from fastapi import FastAPI
from fastapi.responses import Response
from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    Counter,
    Histogram,
    generate_latest,
)
from prometheus_client.core import GaugeMetricFamily, HistogramMetricFamily

from core.jobs import TERMINAL, JobState

STAGES = ("queue_wait", "fetch", "read", "patch", "udf", "extract", "metrics", "store", "total")
BUCKETS = (0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60, 120, 300, 600, 1800, 3600, float("inf"))
CACHE_S = 10.0
#: kombu's Redis transport keeps priorities 3, 6, 9 in lists named queue + sep + priority
_PRIORITY_SUFFIXES = ("", "\x06\x163", "\x06\x166", "\x06\x169")


class JobCollector:
    """Jobs by state, stage-duration histograms and queue depths, read at scrape time."""

    def __init__(self, app: FastAPI) -> None:
        self.app = app
        self.lock = threading.Lock()
        self.cached: tuple[float, list[dict]] = (0.0, [])

    def _records(self) -> list[dict]:
        with self.lock:
            at, recs = self.cached
            if time.monotonic() - at < CACHE_S:
                return recs
            storage = self.app.state.services.storage
            recs = []
            for obj in storage.list("jobs/"):
                if obj.key.endswith("/job.json"):
                    try:
                        recs.append(json.loads(storage.get_bytes(obj.key)))
                    except Exception:  # deleted meanwhile, half written: skip
                        continue
            self.cached = (time.monotonic(), recs)
            return recs

    def collect(self):
        services = getattr(self.app.state, "services", None)
        if services is None:
            return
        recs = self._records()
        states = Tally(r.get("state") for r in recs)
        jobs = GaugeMetricFamily("geola_jobs", "jobs in storage by state", labels=["state"])
        for st in JobState:
            jobs.add_metric([st.value], states.get(st.value, 0))
        yield jobs
        hist = HistogramMetricFamily(
            "geola_stage_duration_seconds",
            "seconds per pipeline stage of finished jobs",
            labels=["stage"],
        )
        done = [r for r in recs if r.get("state") in {s.value for s in TERMINAL}]
        for stage in STAGES:
            values = [float(r["timings"][stage]) for r in done if stage in (r.get("timings") or {})]
            buckets = [(str(b) if b != float("inf") else "+Inf", sum(v <= b for v in values))
                       for b in BUCKETS]  # fmt: skip
            hist.add_metric([stage], buckets, sum_value=float(sum(values)))
        yield hist
        depth = GaugeMetricFamily(
            "geola_queue_depth", "messages waiting in each Celery queue", labels=["queue"]
        )
        s = services.settings
        try:
            r = services.live.r
            for queue in (s.queue_gpu, s.queue_cpu):
                key = s.redis_prefix + "celery:" + queue
                depth.add_metric([queue], sum(r.llen(key + x) for x in _PRIORITY_SUFFIXES))
        except Exception:  # Redis down: no depth rather than a failed scrape
            pass
        yield depth


class _Timing:
    """Request latency by route, and accepted upload bytes. Pure ASGI: Starlette's
    ``@app.middleware("http")`` wraps every request in a task group and a streamed
    body copy, a large share of a status poll's cost."""

    def __init__(self, app, *, latency: Histogram, upload: Counter) -> None:
        self.app, self.latency, self.upload = app, latency, upload

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        t0 = time.perf_counter()
        status = [500]  # an exception before the response starts is a 500 to the client

        async def send_status(message) -> None:
            if message["type"] == "http.response.start":
                status[0] = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_status)
        finally:
            route = scope.get("route")  # set by the router on this same scope dict
            path = getattr(route, "path", None) or "unmatched"
            method = scope["method"]
            self.latency.labels(method, path, str(status[0])).observe(time.perf_counter() - t0)
            if path == "/v1/jobs" and method == "POST" and status[0] == 202:
                length = next((v for k, v in scope["headers"] if k == b"content-length"), b"0")
                self.upload.inc(int(length) if length.isdigit() else 0)


def install(app: FastAPI) -> None:
    """Add ``GET /metrics`` and the request-timing middleware to ``app``."""
    registry = CollectorRegistry()
    latency = Histogram(
        "geola_http_request_duration_seconds",
        "HTTP request latency by route",
        ["method", "route", "status"],
        registry=registry,
    )
    upload = Counter(
        "geola_upload_bytes", "bytes of accepted scan uploads (POST /v1/jobs)", registry=registry
    )
    registry.register(JobCollector(app))

    app.add_middleware(_Timing, latency=latency, upload=upload)

    @app.get("/metrics", include_in_schema=False)
    def metrics() -> Response:
        return Response(generate_latest(registry), media_type=CONTENT_TYPE_LATEST)
