"""The store contract: the in-memory store (embedded mode) and the Redis store (a real Redis,
database 12) behave the same on every operation the job engine relies on — job records, the
state machine, counters, claim-check blobs held by jobs, stage leases, idempotency, operations
data. A difference here is a job that behaves differently in embedded and distributed mode."""

from __future__ import annotations

import time

import pytest

from services.jobs.model import Fields, ItemView, new_job
from services.store import (BlobBudgetExceeded, IdempotencyConflict, JobFinished, MemoryStore,
                            RedisStore)

URL = "redis://127.0.0.1:6379/12"


@pytest.fixture(params=["memory", "redis"])
def store(request):
    if request.param == "memory":
        yield MemoryStore()
        return
    try:
        s = RedisStore(URL)
        s.ping()
    except Exception as exc:  # pragma: no cover - the machine has Redis
        pytest.skip(f"no Redis at {URL}: {exc}")
    s.r.flushdb()
    yield s
    s.r.flushdb()


def _job(fingerprint="fp", **kw):
    items = [{"name": "a", "source": {"path": "/data/a.h5"}, "frames": 2, "points": 10, "digest": "da"},
             {"name": "b", "source": {"path": "/data/b.h5"}, "frames": 3, "points": 20, "digest": "db"}]
    return new_job(kind="batch", items=items, params={"estimator": "rigid", **kw}, fingerprint=fingerprint)


def _until(cond, timeout=30.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.05)
    return False


def test_a_job_record_round_trips_with_json_values(store):
    job, created = store.create_job(_job(), 600)
    assert created
    got = store.get_job(job["id"])
    assert got["items"] == job["items"] and got["params"] == job["params"] and got["state"] == "queued"
    store.update_job(job["id"], **{Fields.progress(1): {"stage": "flow", "frames_done": 2, "frames_total": 3}})
    iv = ItemView(store.get_job(job["id"]), 1)
    assert iv.progress == {"stage": "flow", "frames_done": 2, "frames_total": 3} and not iv.done
    assert store.job_state(job["id"]) == "queued"
    assert store.get_job("0" * 32) is None and store.job_state("0" * 32) is None


def test_the_state_machine_never_leaves_a_final_state(store):
    job, _ = store.create_job(_job(), 600)
    assert store.active_counts()["queued"] == 1
    assert store.set_state(job["id"], "running", stage="flow")
    assert store.active_counts() == {"queued": 0, "running": 1}
    assert store.set_state(job["id"], "succeeded", stage="done", finished_at=1.0)
    assert not store.set_state(job["id"], "running")  # final: no way back
    assert not store.set_state(job["id"], "failed")
    j = store.get_job(job["id"])
    assert j["state"] == "succeeded" and j["stage"] == "done" and j["finished_at"] == 1.0
    assert store.active_counts() == {"queued": 0, "running": 0}
    assert not store.set_state("0" * 32, "running")  # an unknown job


def test_counters_and_set_once_fields(store):
    job, _ = store.create_job(_job(), 600)
    assert store.incr(job["id"], Fields.ITEMS_DONE) == 1
    assert store.incr(job["id"], Fields.ITEMS_DONE) == 2
    assert store.incr(job["id"], Fields.ITEMS_FAILED, 0) == 0
    assert store.setnx_field(job["id"], Fields.done(0), 12.5)
    assert not store.setnx_field(job["id"], Fields.done(0), 99.0)  # once, however often
    j = store.get_job(job["id"])
    assert j[Fields.done(0)] == 12.5 and ItemView(j, 0).done and not ItemView(j, 1).done


def test_idempotency_keys_return_the_first_job_and_refuse_another_request(store):
    first, created = store.create_job(_job("fp-1"), 600, ("owner:k", "fp-1"))
    again, created2 = store.create_job(_job("fp-1"), 600, ("owner:k", "fp-1"))
    assert created and not created2 and again["id"] == first["id"]
    with pytest.raises(IdempotencyConflict) as exc:  # the same key, another request
        store.create_job(_job("fp-2"), 600, ("owner:k", "fp-2"))
    assert exc.value.job_id == first["id"]
    other, created3 = store.create_job(_job("fp-2"), 600, ("owner:other", "fp-2"))  # keys are per owner
    assert created3 and other["id"] != first["id"]


def test_stage_leases_one_execution_at_a_time_and_counted_attempts(store):
    job, _ = store.create_job(_job(), 600)
    jid = job["id"]
    assert store.acquire_stage(jid, 0, "flow", "tok-a", 60_000) == ("run", 1)
    status, left = store.acquire_stage(jid, 0, "flow", "tok-b", 60_000)
    assert status == "busy" and 0 < left <= 60_000
    assert store.acquire_stage(jid, 0, "flow", "tok-a", 60_000) == ("run", 1)  # the same delivery: uncounted
    assert store.renew_stage(jid, 0, "flow", "tok-a", 60_000)
    assert not store.renew_stage(jid, 0, "flow", "tok-b", 60_000)
    assert store.acquire_stage(jid, 1, "flow", "tok-c", 60_000) == ("run", 1)  # another item: its own lease
    store.end_stage(jid, 0, "flow", "tok-a", True)
    assert store.acquire_stage(jid, 0, "flow", "tok-b", 60_000) == ("done", 0)
    assert ItemView(store.get_job(jid), 0).started("flow")
    assert store.acquire_stage("0" * 32, 0, "flow", "tok", 1000) == ("gone", 0)


def test_a_lapsed_lease_lets_the_next_delivery_run_as_a_new_attempt(store):
    job, _ = store.create_job(_job(), 600)
    jid = job["id"]
    assert store.acquire_stage(jid, 0, "ground", "dead-worker", 200) == ("run", 1)
    # the holder died (no renewal): after the TTL another delivery takes over, counted
    assert _until(lambda: store.acquire_stage(jid, 0, "ground", "next", 200)[0] == "run")
    assert int(store.get_job(jid)[Fields.attempts(0, "ground")]) == 2
    store.end_stage(jid, 0, "ground", "next", False)  # failed, not done: the lease is free at once
    assert store.acquire_stage(jid, 0, "ground", "third", 60_000) == ("run", 3)


def test_job_blobs_are_counted_against_the_budget_and_released_per_item(store):
    job, _ = store.create_job(_job(), 600)
    jid = job["id"]
    store.put_job_blob(jid, 0, "k-flow-0", b"x" * 600, 600, 1000)
    assert store.job_blob_bytes(jid) == 600 and store.get_blob("k-flow-0") == b"x" * 600
    store.put_job_blob(jid, 0, "k-flow-0", b"x" * 600, 600, 1000)  # the same key again: not counted twice
    assert store.job_blob_bytes(jid) == 600
    with pytest.raises(BlobBudgetExceeded):
        store.put_job_blob(jid, 1, "k-flow-1", b"y" * 500, 600, 1000)
    store.put_job_blob(jid, 1, "k-res-1", b"r" * 100, 600, 1000, kind="k")  # a result: kept
    assert not store.claim_blob(jid, 1, "no-such-blob", 1000)
    store.release_blobs(jid, 0)  # item 0 ended: its intermediates go
    assert store.get_blob("k-flow-0") is None
    assert store.get_blob("k-res-1") == b"r" * 100
    # a second job holding a blob keeps it alive when the first releases it
    other, _ = store.create_job(_job(), 600)
    store.put_job_blob(jid, 1, "shared", b"s" * 10, 600, 0)
    assert store.claim_blob(other["id"], 0, "shared", 0)
    store.release_blobs(jid, 1)
    assert store.get_blob("shared") == b"s" * 10
    store.release_blobs(other["id"], 0)
    assert store.get_blob("shared") is None


def test_a_kept_input_outlives_the_job_and_a_later_upload_does_not_shorten_it(store):
    """The input of a result stored as arrays is encoded with it at download: kept as long as the
    result, whatever the job's release, another job's release or a re-upload of the same bytes."""
    store.put_blob("in", b"i" * 50, 600)
    job, _ = store.create_job({**_job(), "items": [{"name": "a", "source": {"blob": "in", "encoding": "x"},
                                                    "frames": 2, "points": 10, "digest": "da"}]}, 600)
    jid = job["id"]
    assert not store.keep_blob(jid, "no-such-blob", 5000)
    assert store.keep_blob(jid, "in", 5000)
    store.release_blobs(jid)  # the item ended: a kept input is not released
    other, _ = store.create_job({**_job(), "items": job["items"]}, 600)
    store.put_blob("in", b"i" * 50, 60)  # the same bytes again, with a short TTL
    store.release_blobs(other["id"])
    if isinstance(store, RedisStore):
        assert store.r.ttl("himo:blob:in") > 4000
    else:
        assert store._blobs["in"][1] - time.monotonic() > 4000
    assert store.get_blob("in") == b"i" * 50


def test_a_staged_upload_becomes_the_blob_only_when_committed(store):
    """Uploads are written while the sandbox decodes them: a discarded one leaves nothing (and
    never touches a blob of the same bytes another job holds); a committed one is the blob, its
    life never shortened."""
    store.put_blob("kept", b"k" * 10, 5000)
    t = store.stage_blob(b"k" * 10, 60)
    assert store.get_blob("kept") == b"k" * 10
    store.discard_blob(t)  # rejected (e.g. 503, queue full): the existing blob stays as it was
    assert store.get_blob("kept") == b"k" * 10
    store.commit_blob(store.stage_blob(b"k" * 10, 60), "kept", 60)  # accepted: its life is not shortened
    t2 = store.stage_blob(b"n" * 7, 60)
    assert store.get_blob("new") is None  # not visible before the commit
    store.commit_blob(t2, "new", 300)
    assert store.get_blob("new") == b"n" * 7
    if isinstance(store, RedisStore):
        assert store.r.ttl("himo:blob:kept") > 4000 and 0 < store.r.ttl("himo:blob:new") <= 300
        assert list(store.r.scan_iter("himo:blobstage:*")) == []
    else:
        assert store._blobs["kept"][1] - time.monotonic() > 4000 and not store._staged


def _blobs() -> dict[str, bytes]:
    import os

    import numpy as np

    flow = np.zeros((300_000, 3), np.float32)
    flow[::7] = np.random.default_rng(0).normal(size=(len(flow[::7]), 3))
    return {"compressible": flow.tobytes(), "random": os.urandom(2 << 20), "empty": b"",
            "small": b"\x89HDF\r\n\x1a\n" + b"x" * 100,
            # uploads that begin like the Redis store's own markers come back as they went in
            "marker-packed": b"HIMOBZ1\0" + b"\0" * 8 + os.urandom(64),
            "marker-packed-big": b"HIMOBZ1\0" + (2 << 20).to_bytes(8, "little") + bytes(2 << 20),
            "marker-escaped": b"HIMOBR1\0" + b"rest"}


def test_blobs_read_back_as_written_whatever_their_bytes(store):
    """Every write path gives back exactly the bytes written; Redis stores large compressible
    blobs LZ4-framed (fewer bytes through its fsync'd AOF) and the rest as they are."""
    job, _ = store.create_job(_job(), 600)
    for name, data in _blobs().items():
        store.put_blob(f"p-{name}", data, 300)
        store.commit_blob(store.stage_blob(data, 60), f"s-{name}", 300)
        store.put_job_blob(job["id"], 0, f"j-{name}", data, 300, 1 << 30)
        for how in "psj":
            assert store.get_blob(f"{how}-{name}") == data, (how, name)
    if isinstance(store, RedisStore):
        raw = len(_blobs()["compressible"])
        for how in "psj":
            assert store.r.strlen(f"himo:blob:{how}-compressible") < raw / 3
            assert store.r.strlen(f"himo:blob:{how}-random") >= 2 << 20


def test_no_blob_is_added_to_a_finished_job(store):
    job, _ = store.create_job(_job(), 600)
    store.set_state(job["id"], "cancelled", finished_at=time.time())
    with pytest.raises(JobFinished):
        store.put_job_blob(job["id"], 0, "late", b"z", 600, 0)
    with pytest.raises(JobFinished):
        store.put_job_blob("0" * 32, 0, "orphan", b"z", 600, 0)


def test_operations_data_dead_letters_heartbeats_stats(store):
    store.dead_letter({"job": "j1", "item": 0, "stage": "flow", "reason": "killed 3 times"})
    store.dead_letter({"job": "j2", "item": 1, "stage": "ground", "reason": "again"})
    assert [d["job"] for d in store.dead_letters()] == ["j2", "j1"]  # newest first
    store.heartbeat("w1", {"id": "w1", "queues": ["himo.cpu"]}, ttl_s=30)
    assert [w["id"] for w in store.workers()] == ["w1"]
    store.inc_stat("task_redeliveries_total", 2, stage="flow")
    store.observe_stage("flow", 0.3, 2, 1000)
    st = store.stats()
    assert any("task_redeliveries_total" in k and v == 2 for k, v in st.items()), st
    assert any("dead_letter_total" in k for k in st)
    assert store.ping() >= 0.0


def test_expire_and_delete(store):
    job, _ = store.create_job(_job(), 600)
    store.expire_job(job["id"], 1)
    assert _until(lambda: store.get_job(job["id"]) is None, timeout=10)
    job2, _ = store.create_job(_job(), 600)
    store.delete_job(job2["id"])
    assert store.get_job(job2["id"]) is None and store.job_state(job2["id"]) is None


def test_redis_blob_writes_leave_no_staging_key_and_keep_their_ttl():
    """Blobs are SET to a staging key and renamed into place by the budget script (a 50 MB
    script argument costs ~3× a SET): whatever the script decides, no staging key is left."""
    try:
        s = RedisStore(URL)
        s.ping()
    except Exception as exc:  # pragma: no cover - the machine has Redis
        pytest.skip(f"no Redis at {URL}: {exc}")
    s.r.flushdb()
    try:
        job, _ = s.create_job(_job(), 600)
        s.put_job_blob(job["id"], 0, "ok", b"a" * 100, 300, 1000)
        assert s.get_blob("ok") == b"a" * 100 and 0 < s.r.ttl("himo:blob:ok") <= 300
        s.put_job_blob(job["id"], 0, "empty", b"", 300, 1000)
        assert s.get_blob("empty") == b""
        with pytest.raises(BlobBudgetExceeded):
            s.put_job_blob(job["id"], 0, "big", b"b" * 2000, 300, 1000)
        assert s.get_blob("big") is None
        s.set_state(job["id"], "cancelled", finished_at=time.time())
        with pytest.raises(JobFinished):
            s.put_job_blob(job["id"], 0, "late", b"z", 300, 0)
        assert list(s.r.scan_iter("himo:blobstage:*")) == []
        # a call retried after a timeout (its first run renamed the staged data) is a success
        job2, _ = s.create_job(_job(), 600)
        staging = "himo:blobstage:again:1"
        s.r.set(staging, b"q" * 5)
        keys = [*s._blob_keys(job2["id"], "again"), staging]
        for _ in range(2):
            assert s._put_blob(keys=keys, args=[job2["id"], "0|t", 1000, 300])[0] == 1
        assert s.get_blob("again") == b"q" * 5 and s.job_blob_bytes(job2["id"]) == 5
        s.r.set("himo:blobstage:upload:tok", b"u")
        s.commit_blob("tok", "up", 300)
        s.commit_blob("tok", "up", 300)  # the retry
        assert s.get_blob("up") == b"u"
        with pytest.raises(RuntimeError):
            s.commit_blob("never-staged", "nothing", 300)
    finally:
        s.r.flushdb()
