"""Idempotency keys whose job is gone (a request recorded its job, could not dispatch it, deleted
it and answered 503): the client's retry with the same key must get a job, never an error, in the
Redis store (a real Redis, database 13) and in the in-memory store."""

from __future__ import annotations

import pytest

from services.jobs import new_job
from services.store import MemoryStore, RedisStore

URL = "redis://127.0.0.1:6379/13"


def _redis():
    try:
        s = RedisStore(URL)
        s.ping()
    except Exception as exc:  # pragma: no cover - the machine has Redis
        pytest.skip(f"no Redis at {URL}: {exc}")
    s.r.flushdb()
    return s


@pytest.mark.parametrize("kind", ["redis", "memory"])
def test_retry_after_an_undispatched_job_was_deleted_gets_a_new_job(kind):
    store = _redis() if kind == "redis" else MemoryStore()
    items = [{"name": "x", "source": {"path": "/data/x.h5"}, "frames": 2, "points": 10, "digest": "d"}]
    first = new_job(kind="batch", items=items, params={}, fingerprint="fp")
    job, created = store.create_job(first, 600, ("owner:key-1", "fp"))
    assert created
    store.delete_job(job["id"])  # what the API does when the dispatch fails
    again = new_job(kind="batch", items=items, params={}, fingerprint="fp")
    job2, created2 = store.create_job(again, 600, ("owner:key-1", "fp"))
    assert created2 and job2["id"] == again["id"] and store.get_job(job2["id"]) is not None
    # and from now on the key names the new job
    third = new_job(kind="batch", items=items, params={}, fingerprint="fp")
    job3, created3 = store.create_job(third, 600, ("owner:key-1", "fp"))
    assert not created3 and job3["id"] == job2["id"]
