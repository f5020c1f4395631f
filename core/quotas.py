"""Per-tenant quota state in Redis: a request token bucket, the set of a tenant's
unfinished jobs, and the bytes it submitted per UTC day (the API's checks are in
``service/api/limits.py``; a job's end releases its slot, ``core.webhooks.job_ended``)."""

from __future__ import annotations

import time
from datetime import UTC, datetime

# KEYS[1] bucket hash; ARGV rate (tokens/s), burst, cost. Returns {allowed, wait ms}.
_BUCKET = """
local t = redis.call('TIME')
local now = tonumber(t[1]) * 1000 + math.floor(tonumber(t[2]) / 1000)
local rate, burst, cost = tonumber(ARGV[1]), tonumber(ARGV[2]), tonumber(ARGV[3])
local b = redis.call('HMGET', KEYS[1], 'tokens', 'ts')
local tokens = tonumber(b[1]) or burst
local ts = tonumber(b[2]) or now
tokens = math.min(burst, tokens + (now - ts) * rate / 1000)
local allowed, wait = 0, 0
if tokens >= cost then
  tokens = tokens - cost
  allowed = 1
else
  wait = math.ceil((cost - tokens) * 1000 / rate)
end
redis.call('HSET', KEYS[1], 'tokens', tostring(tokens), 'ts', now)
redis.call('PEXPIRE', KEYS[1], math.ceil(burst * 1000 / rate) + 1000)
return {allowed, wait}
"""


def take_token(live, tenant: str, *, rate: float, burst: float) -> float:
    """Take one request token of ``tenant``; 0 when allowed, else seconds to wait."""
    allowed, wait_ms = live.r.eval(_BUCKET, 1, f"{live.p}quota:bucket:{tenant}", rate, burst, 1)
    return 0.0 if int(allowed) else max(0.001, int(wait_ms) / 1000)


def _active(live, tenant: str) -> str:
    return f"{live.p}quota:active:{tenant}"


def track(live, tenant: str, job_id: str) -> None:
    live.r.sadd(_active(live, tenant), job_id)


def release(live, tenant: str, job_id: str) -> None:
    live.r.srem(_active(live, tenant), job_id)


def active_ids(live, tenant: str) -> set[str]:
    return set(live.r.smembers(_active(live, tenant)))


def _day_key(live, tenant: str, now: float | None = None) -> str:
    day = datetime.fromtimestamp(now or time.time(), UTC).strftime("%Y%m%d")
    return f"{live.p}quota:bytes:{tenant}:{day}"


def bytes_today(live, tenant: str) -> int:
    return int(live.r.get(_day_key(live, tenant)) or 0)


def add_bytes(live, tenant: str, n: int) -> int:
    key = _day_key(live, tenant)
    pipe = live.r.pipeline()
    pipe.incrby(key, int(n))
    pipe.expire(key, 2 * 86400)
    return int(pipe.execute()[0])


def seconds_to_midnight(now: float | None = None) -> int:
    now = now or time.time()
    return int(86400 - now % 86400) + 1
