"""Live job state in Redis: progress, cancel flags, record locks, run leases.

Nothing here is the source of truth (the job record in storage is): losing
Redis loses at most the progress of running jobs, never a finished one.
"""

from __future__ import annotations

import json
import secrets
import time
from contextlib import contextmanager

import redis


class Live:
    """Key helpers under one prefix (tests use their own prefix and DB)."""

    def __init__(self, client: redis.Redis, prefix: str = "geola:") -> None:
        self.r = client
        self.p = prefix

    #: seconds; a Redis that stops answering fails a call instead of hanging it
    SOCKET_TIMEOUT_S = 5
    CONNECT_TIMEOUT_S = 3

    @classmethod
    def from_settings(cls, settings) -> Live:
        client = redis.Redis.from_url(
            settings.redis_url,
            socket_timeout=cls.SOCKET_TIMEOUT_S,
            socket_connect_timeout=cls.CONNECT_TIMEOUT_S,
            decode_responses=True,
        )
        return cls(client, settings.redis_prefix)

    def async_client(self, settings) -> redis.asyncio.Redis:
        """An asyncio client of the same Redis and timeouts, for the API's hot reads
        (status polls) that must not cost a thread hand-off. Make it inside the
        serving event loop (the app's lifespan): its connections belong to that loop."""
        import redis.asyncio

        return redis.asyncio.Redis.from_url(
            settings.redis_url,
            socket_timeout=self.SOCKET_TIMEOUT_S,
            socket_connect_timeout=self.CONNECT_TIMEOUT_S,
            decode_responses=True,
        )

    async def poll_view(
        self, client: redis.asyncio.Redis, tenant: str, job_id: str
    ) -> tuple[str | None, dict | None]:
        """One round trip for a status poll: the job's cached record and its progress."""
        raw, progress = await client.mget(self._rec_key(tenant, job_id), self._progress_key(job_id))
        return raw, json.loads(progress) if progress else None

    # progress ----------------------------------------------------------------
    def set_progress(self, job_id: str, stage: str, fraction: float, *, ttl: int = 86400) -> None:
        key = self._progress_key(job_id)
        self.r.set(
            key, json.dumps({"stage": stage, "progress": fraction, "at": time.time()}), ex=ttl
        )

    def _progress_key(self, job_id: str) -> str:
        return f"{self.p}progress:{job_id}"

    def get_progress(self, job_id: str) -> dict | None:
        raw = self.r.get(self._progress_key(job_id))
        return json.loads(raw) if raw else None

    def clear_progress(self, job_id: str) -> None:
        self.r.delete(self._progress_key(job_id))

    # cached records of unfinished jobs (status polls without a storage read) --
    def _rec_key(self, tenant: str, job_id: str) -> str:
        return f"{self.p}rec:{tenant}:{job_id}"  # the tenant in the key: no cross-tenant hit

    def cache_record(self, tenant: str, job_id: str, raw: str, *, ttl: int) -> None:
        self.r.set(self._rec_key(tenant, job_id), raw, ex=ttl)

    def cached_record(self, tenant: str, job_id: str) -> str | None:
        return self.r.get(self._rec_key(tenant, job_id))

    def drop_record(self, tenant: str, job_id: str) -> None:
        self.r.delete(self._rec_key(tenant, job_id))

    # cancel ------------------------------------------------------------------
    def request_cancel(self, job_id: str, *, ttl: int = 7 * 86400) -> None:
        self.r.set(f"{self.p}cancel:{job_id}", "1", ex=ttl)

    def cancel_requested(self, job_id: str) -> bool:
        return bool(self.r.exists(f"{self.p}cancel:{job_id}"))

    def clear_cancel(self, job_id: str) -> None:
        self.r.delete(f"{self.p}cancel:{job_id}")

    # record lock: serialises read-modify-write of one job record -------------
    @contextmanager
    def record_lock(self, job_id: str, *, timeout: float = 30.0):
        lock = self.r.lock(f"{self.p}lock:{job_id}", timeout=timeout, blocking_timeout=timeout)
        if not lock.acquire():
            raise TimeoutError(f"could not lock job {job_id} within {timeout} s")
        try:
            yield
        finally:
            try:
                lock.release()
            except redis.exceptions.LockError:
                pass  # expired meanwhile: the write still happened atomically

    # run lease: which worker runs a job; refreshed by a heartbeat -------------
    def acquire_run(self, job_id: str, owner: str, *, ttl: float) -> str | None:
        token = f"{owner}:{secrets.token_hex(4)}"
        ok = self.r.set(f"{self.p}run:{job_id}", token, nx=True, px=int(ttl * 1000))
        if ok:
            self.r.sadd(f"{self.p}active", job_id)
            return token
        return None

    def refresh_run(self, job_id: str, token: str, *, ttl: float) -> bool:
        key = f"{self.p}run:{job_id}"
        script = (
            "if redis.call('get', KEYS[1]) == ARGV[1] then "
            "return redis.call('pexpire', KEYS[1], ARGV[2]) else return 0 end"
        )
        return bool(self.r.eval(script, 1, key, token, int(ttl * 1000)))

    def release_run(self, job_id: str, token: str) -> None:
        key = f"{self.p}run:{job_id}"
        script = (
            "if redis.call('get', KEYS[1]) == ARGV[1] then return redis.call('del', KEYS[1]) "
            "else return 0 end"
        )
        self.r.eval(script, 1, key, token)
        self.r.srem(f"{self.p}active", job_id)

    def run_owner(self, job_id: str) -> str | None:
        return self.r.get(f"{self.p}run:{job_id}")

    def active_jobs(self) -> set[str]:
        return set(self.r.smembers(f"{self.p}active"))

    def forget_active(self, job_id: str) -> None:
        self.r.srem(f"{self.p}active", job_id)

    def track_active(self, job_id: str, tenant: str) -> None:
        """Remember a job that was sent to a queue (the reaper's list of candidates)."""
        self.r.sadd(f"{self.p}active", job_id)
        self.r.hset(f"{self.p}tenant", job_id, tenant)

    def tenant_of(self, job_id: str) -> str | None:
        return self.r.hget(f"{self.p}tenant", job_id)

    # tiled jobs: the chord of tile tasks (a set of finished tiles, a total, a merge guard)
    def _tiled(self, job_id: str) -> tuple[str, str, str]:
        p = f"{self.p}tiled:{job_id}:"
        return p + "done", p + "total", p + "merge"

    def start_tiles(self, job_id: str, total: int, *, ttl: int = 7 * 86400) -> None:
        """A fan-out of ``total`` tiles begins: no tile done, no merge claimed yet."""
        done, total_key, merge = self._tiled(job_id)
        self.r.delete(done, merge)
        self.r.set(total_key, total, ex=ttl)

    def tile_done(self, job_id: str, name: str) -> bool:
        return bool(self.r.sismember(self._tiled(job_id)[0], name))

    def finish_tile(self, job_id: str, name: str) -> tuple[int, int]:
        """Count tile ``name`` done (once, however often it is redelivered); returns
        (tiles done, tiles in all)."""
        done, total_key, _ = self._tiled(job_id)
        self.r.sadd(done, name)
        return int(self.r.scard(done)), int(self.r.get(total_key) or 0)

    def claim_merge(self, job_id: str, *, ttl: int = 7 * 86400) -> bool:
        """True for exactly one caller: the one that enqueues the merge."""
        return bool(self.r.set(self._tiled(job_id)[2], "1", nx=True, ex=ttl))

    # recovery: a marker that tells a Redis that lost its data from one that kept it
    def mark_epoch(self) -> bool:
        """True when this Redis had no epoch marker (fresh or emptied): the caller
        must rebuild the live state (the reaper's list) from storage."""
        return bool(self.r.set(f"{self.p}epoch", str(time.time()), nx=True))

    def ping(self) -> float:
        t = time.perf_counter()
        self.r.ping()
        return time.perf_counter() - t
