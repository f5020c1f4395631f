"""Job records: the JSON document in storage that is the truth about a job.

A record lives at ``jobs/<tenant>/<job id>/job.json`` beside the job's input
and artifacts, so deleting a job is deleting one prefix, and listing a
tenant's jobs is listing one folder (tenants are isolated by key layout).
"""

from __future__ import annotations

import re
import secrets
import time
from collections.abc import Callable, Iterator
from datetime import UTC, datetime
from enum import StrEnum
from typing import Any

from pydantic import BaseModel, Field

from .storage import NotFound, Storage


class JobState(StrEnum):
    """A job's state; :mod:`core.lifecycle` owns the changes between them."""

    QUEUED = "queued"
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    DEGRADED = "degraded"  # a mesh was made and stored, but its self-check failed
    FAILED = "failed"
    CANCELLED = "cancelled"


#: The states a job ends in (everything but queued and running).
TERMINAL: frozenset[JobState] = frozenset(JobState) - {JobState.QUEUED, JobState.RUNNING}
#: The states whose mesh and report are stored and downloadable.
HAS_OUTPUTS: frozenset[JobState] = frozenset({JobState.SUCCEEDED, JobState.DEGRADED})
MESH_FORMATS = ("ply", "obj", "glb")
#: Content type of a stored output by suffix (uploads by the worker, downloads by the API).
CONTENT_TYPES = {
    ".ply": "application/octet-stream",
    ".obj": "text/plain",
    ".glb": "model/gltf-binary",
    ".json": "application/json",
}
_TENANT_RE = re.compile(r"^[a-z0-9][a-z0-9_-]{0,63}$")
_ID_RE = re.compile(r"^[0-9a-f]{20}$")
_ID_EPOCH_MAX = 16**12 - 1


def content_type(name: str) -> str:
    """The content type of an output named ``name`` (octet-stream when unknown)."""
    suffix = "." + name.rsplit(".", 1)[-1].lower() if "." in name else ""
    return CONTENT_TYPES.get(suffix, "application/octet-stream")


def now_iso() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def parse_time(iso: str) -> float:
    """Seconds since the epoch of a :func:`now_iso` timestamp."""
    return datetime.fromisoformat(iso.replace("Z", "+00:00")).timestamp()


def new_job_id() -> str:
    """20 hex chars; lexicographic order = newest first (inverted millisecond clock).

    Listing a folder in key order is then the natural "latest jobs" page, and
    the cursor is simply the last id seen.
    """
    ms = int(time.time() * 1000)
    return f"{_ID_EPOCH_MAX - ms:012x}{secrets.token_hex(4)}"


def valid_job_id(job_id: str) -> bool:
    return bool(_ID_RE.match(job_id))


def check_tenant(tenant: str) -> str:
    if not _TENANT_RE.match(tenant):
        raise ValueError(f"tenant {tenant!r} must match {_TENANT_RE.pattern}")
    return tenant


class Artifact(BaseModel):
    name: str  # mesh.ply, report.json, ...
    key: str
    bytes: int
    kind: str  # mesh, report, input, gt


class InputFile(BaseModel):
    key: str
    filename: str
    format: str | None = None
    bytes: int = 0
    points: int | None = None


class WebhookAttempt(BaseModel):
    """One delivery attempt of a job's callback (core/webhooks.py)."""

    attempt: int
    at: str
    state: str  # the job state the delivery announced
    status: int | None = None  # the receiver's HTTP status; None when no answer
    error: str | None = None
    seconds: float = 0.0


class JobRecord(BaseModel):
    id: str
    tenant: str
    name: str | None = None
    tags: list[str] = Field(default_factory=list)
    state: JobState = JobState.QUEUED
    stage: str | None = None
    progress: float = 0.0  # percent
    options: dict[str, Any] = Field(default_factory=dict)
    formats: list[str] = Field(default_factory=lambda: ["ply"])
    input: InputFile
    gt: InputFile | None = None
    timings: dict[str, float] = Field(default_factory=dict)
    counts: dict[str, int] = Field(default_factory=dict)
    metrics: dict[str, Any] = Field(default_factory=dict)
    error: str | None = None
    warnings: list[str] = Field(default_factory=list)  # a degraded result's self-check reasons
    created_at: str = Field(default_factory=now_iso)
    started_at: str | None = None
    finished_at: str | None = None
    updated_at: str = Field(default_factory=now_iso)
    attempts: int = 0
    cancel_requested: bool = False
    worker: str | None = None
    artifacts: list[Artifact] = Field(default_factory=list)
    callback_url: str | None = None  # POSTed the record on every terminal state (webhooks)
    webhooks: list[WebhookAttempt] = Field(default_factory=list)  # delivery attempts
    expires_at: str | None = None  # the sweeper deletes the job after this (retention)
    request_id: str | None = None  # X-Request-ID of the request that created it (logs)

    @property
    def prefix(self) -> str:
        return job_prefix(self.tenant, self.id)

    def artifact(self, name: str) -> Artifact | None:
        return next((a for a in self.artifacts if a.name == name), None)


def job_prefix(tenant: str, job_id: str) -> str:
    return f"jobs/{check_tenant(tenant)}/{job_id}/"


class JobStore:
    """Reads and writes records; ``update`` serialises writers with a Redis lock.

    The API (cancel, retry) and the worker (progress, results) both rewrite a
    record; the lock turns their read-modify-write cycles into a sequence so
    neither loses the other's fields.
    """

    def __init__(self, storage: Storage, live=None) -> None:
        self.storage = storage
        self.live = live

    def key(self, tenant: str, job_id: str) -> str:
        return job_prefix(tenant, job_id) + "job.json"

    def get(self, tenant: str, job_id: str) -> JobRecord | None:
        if not valid_job_id(job_id):
            return None
        try:
            raw = self.storage.get_bytes(self.key(tenant, job_id))
        except NotFound:
            return None
        return JobRecord.model_validate_json(raw)

    def save(self, record: JobRecord) -> JobRecord:
        record.updated_at = now_iso()
        raw = record.model_dump_json(indent=1)
        self.storage.put_bytes(
            self.key(record.tenant, record.id), raw.encode(), content_type="application/json"
        )
        self._mirror(record.tenant, record.id, None if record.state in TERMINAL else raw)
        return record

    #: seconds a cached record of an unfinished job serves polls (bounds staleness if a
    #: cache write was lost while Redis was unreachable)
    CACHE_TTL_S = 30

    #: after a failed Redis call the copies are left alone this long (a client's retries
    #: against a dead Redis take seconds; polls then read storage at its own speed)
    REDIS_BACKOFF_S = 5.0
    _redis_down_until = 0.0

    def redis_usable(self) -> bool:
        """Is there a Redis, and has it not just failed (see :data:`REDIS_BACKOFF_S`)?"""
        return self.live is not None and time.monotonic() >= self._redis_down_until

    def redis_failed(self) -> None:
        """Leave Redis alone for :data:`REDIS_BACKOFF_S` (also the API's async polls)."""
        self._redis_down_until = time.monotonic() + self.REDIS_BACKOFF_S

    def _redis(self, call, *args, **kw):
        """``call(*args)`` on Redis, or None while Redis has just failed."""
        if not self.redis_usable():
            return None
        try:
            return call(*args, **kw)
        except Exception:  # Redis down: storage stays the truth
            self.redis_failed()
            return None

    def _mirror(self, tenant: str, job_id: str, raw: str | None) -> None:
        """Copy an unfinished job's record to Redis; ``raw=None`` drops the copy."""
        if self.live is None:
            return
        if raw is None:  # rare (a job's end, a delete) and it matters: always tried
            try:
                self.live.drop_record(tenant, job_id)
            except Exception:
                pass  # the copy expires within CACHE_TTL_S
        else:
            self._redis(self.live.cache_record, tenant, job_id, raw, ttl=self.CACHE_TTL_S)

    @staticmethod
    def servable_copy(raw: str | bytes | None, tenant: str) -> JobRecord | None:
        """The record in a Redis copy when it may answer a poll: the caller's tenant's,
        and unfinished (a finished job is always read from storage); else None."""
        if not raw:
            return None
        rec = JobRecord.model_validate_json(raw)
        return rec if rec.tenant == tenant and rec.state not in TERMINAL else None

    def get_for_poll(self, tenant: str, job_id: str) -> JobRecord | None:
        """:meth:`get`, served from the Redis copy while the job is unfinished.

        The storage record stays the truth: a finished job is always read from it
        (its copy is dropped when the end is written), and so is a job with no copy
        (then copied for the next polls). The copy's key holds the tenant."""
        if not valid_job_id(job_id) or self.live is None:
            return self.get(tenant, job_id)
        rec = self.servable_copy(self._redis(self.live.cached_record, tenant, job_id), tenant)
        if rec is not None:
            return rec
        rec = self.get(tenant, job_id)
        if rec is not None and rec.state not in TERMINAL:
            self._mirror(tenant, job_id, rec.model_dump_json(indent=1))
        return rec

    def update(
        self, tenant: str, job_id: str, change: Callable[[JobRecord], JobRecord | None]
    ) -> JobRecord | None:
        """Apply ``change`` to the current record under the job's lock; None if gone.

        ``change`` edits the record in place (or returns a replacement); returning
        the sentinel ``False`` skips the write.
        """

        def run() -> tuple[JobRecord | None, bool]:
            rec = self.get(tenant, job_id)
            if rec is None:
                return None, False
            before = rec.state
            out = change(rec)
            if out is False:
                return rec, False
            saved = self.save(out or rec)
            return saved, before not in TERMINAL and saved.state in TERMINAL

        if self.live is None:
            return run()[0]
        with self.live.record_lock(job_id):
            saved, ended = run()
        if ended:  # the one place a job's end is seen written: webhooks, quota release
            from .webhooks import job_ended

            job_ended(self, saved)
        return saved

    def delete(self, tenant: str, job_id: str) -> int:
        n = self.storage.delete_prefix(job_prefix(tenant, job_id))
        self._mirror(tenant, job_id, None)
        return n

    def iter_ids(self, tenant: str, *, after: str | None = None) -> Iterator[str]:
        for name in self.storage.list_dirs(f"jobs/{check_tenant(tenant)}/", start_after=after):
            job_id = name.rstrip("/")
            if valid_job_id(job_id):
                yield job_id

    def list(
        self,
        tenant: str,
        *,
        state: str | frozenset[str] | None = None,
        tag: str | None = None,
        name: str | None = None,
        cursor: str | None = None,
        limit: int = 50,
    ) -> tuple[list[JobRecord], str | None]:
        """One page of a tenant's jobs, newest first, filtered; returns (page, next cursor).

        ``state`` is one state or a set of them (e.g. :data:`HAS_OUTPUTS`)."""
        states = {state} if isinstance(state, str) else set(state or ())
        out: list[JobRecord] = []
        last = None
        for job_id in self.iter_ids(tenant, after=cursor):
            last = job_id
            rec = self.get(tenant, job_id)
            if rec is None:
                continue
            if states and rec.state not in states:
                continue
            if tag and tag not in rec.tags:
                continue
            if name and rec.name != name:
                continue
            out.append(rec)
            if len(out) >= limit:
                break
        more = len(out) >= limit and last is not None
        return out, (last if more else None)
