"""Job records in storage: ids order newest first, locked updates, filtered cursor pages."""

from __future__ import annotations

import threading
import time

import pytest
import redis

from core.jobs import InputFile, JobRecord, JobStore, new_job_id, valid_job_id
from core.live import Live
from core.storage import LocalStorage


@pytest.fixture
def store(tmp_path, redis_url, redis_prefix):
    live = Live(redis.Redis.from_url(redis_url, decode_responses=True), redis_prefix + "jobs:")
    return JobStore(LocalStorage(tmp_path), live)


def _record(tenant="alpha", **kw) -> JobRecord:
    inp = InputFile(key="x", filename="s.ply", bytes=1)
    return JobRecord(id=new_job_id(), tenant=tenant, input=inp, **kw)


def test_ids_sort_newest_first():
    a = new_job_id()
    time.sleep(0.003)
    b = new_job_id()
    assert valid_job_id(a) and valid_job_id(b)
    assert b < a
    assert not valid_job_id("../etc") and not valid_job_id("A" * 20)


def test_save_get_and_tenant_isolation(store):
    rec = store.save(_record(name="n1"))
    assert store.get("alpha", rec.id).name == "n1"
    assert store.get("beta", rec.id) is None
    assert store.get("alpha", "not-an-id") is None


def test_concurrent_updates_lose_nothing(store):
    rec = store.save(_record())

    def bump(i: int) -> None:
        def change(r):
            r.counts[f"k{i}"] = i
            return r

        store.update("alpha", rec.id, change)

    threads = [threading.Thread(target=bump, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert store.get("alpha", rec.id).counts == {f"k{i}": i for i in range(8)}


def test_list_filters_and_cursor(store):
    ids = []
    for i in range(7):
        r = _record(tags=["even"] if i % 2 == 0 else [], state="succeeded" if i < 4 else "queued")
        store.save(r)
        ids.append(r.id)
        time.sleep(0.002)
    store.save(_record(tenant="beta"))
    newest_first = ids[::-1]
    page, cur = store.list("alpha", limit=3)
    assert [r.id for r in page] == newest_first[:3] and cur == newest_first[2]
    page2, cur2 = store.list("alpha", limit=3, cursor=cur)
    assert [r.id for r in page2] == newest_first[3:6]
    page3, cur3 = store.list("alpha", limit=3, cursor=cur2)
    assert [r.id for r in page3] == newest_first[6:] and cur3 is None
    even, _ = store.list("alpha", tag="even")
    assert {r.id for r in even} == {ids[i] for i in (0, 2, 4, 6)}
    done, _ = store.list("alpha", state="succeeded", tag="even")
    assert {r.id for r in done} == {ids[0], ids[2]}
    assert store.delete("alpha", ids[0]) == 1
    assert store.get("alpha", ids[0]) is None
