"""The Redis half of the gRPC session store (services/grpc/session_redis.py) against a real Redis
(127.0.0.1:6379 database 11; skipped with the reason when it does not answer): create once, fenced
writes, takeover by epoch, a resume on the owner that keeps it, counters that only grow, blobs
dropped below a sequence number, and a session rebuilt with its pending jobs."""

from __future__ import annotations

import asyncio
import uuid

import pytest

redis = pytest.importorskip("redis")

from himo_lib.sim import simulate  # noqa: E402
from services.grpc import wire  # noqa: E402
from services.grpc.session import Session  # noqa: E402
from services.grpc.session_redis import KEPT, Fenced, RedisSessions, session_from_snapshot  # noqa: E402
from services.grpc.wire import pb  # noqa: E402

URL = "redis://127.0.0.1:6379/11"


@pytest.fixture(scope="module", autouse=True)
def _redis():
    try:
        redis.Redis.from_url(URL, socket_connect_timeout=2).ping()
    except redis.RedisError as exc:
        pytest.skip(f"no Redis at {URL} ({exc})")


def _session(sid: str) -> Session:
    return Session(sid, pb.MODE_CENTRED, "gt", 0.1, "av2", 4, {})


def test_create_fence_take_over_and_monotonic_counters():
    async def run():
        a, b = RedisSessions(URL, 60), RedisSessions(URL, 60)
        sid = f"t-{uuid.uuid4().hex}"
        s = _session(sid)
        assert await a.create(s) and s.epoch == 1
        assert not await b.create(_session(sid))  # one session per id, whichever replica
        s.highest_received = 3
        await a.write(s, frames={0: b"f0", 1: b"f1", 2: b"f2", 3: b"f3"})
        s.highest_received = 2  # an older snapshot of the counters, arriving late: ignored
        await a.write(s)
        assert (await a.meta(sid))["highest_received"] == "3"
        assert await a.take_over(sid, mine=1) == KEPT  # the owner's own resume: nothing changes
        await a.write(s, drop_frames_below=2)
        snap = await b.take_over(sid)  # another replica: epoch 2, the owner is fenced out
        assert snap.epoch == 2 and sorted(snap.frames) == [2, 3] and snap.frames[3] == b"f3"
        with pytest.raises(Fenced):
            await a.write(s, results={0: b"r0"})
        assert not redis.Redis.from_url(URL).hexists(f"himo:stream:{sid}:results", "0")  # nothing written
        assert await a.take_over(sid, mine=1) != KEPT  # A's epoch is stale: a takeover (epoch 3)
        assert await b.take_over(f"none-{uuid.uuid4().hex}") is None
        await a.forget(sid)
        assert await a.meta(sid) is None
        await a.close()
        await b.close()

    asyncio.run(run())


def test_a_snapshot_rebuilds_the_session_and_its_pending_jobs():
    """Centred: results 0 and 1 produced (1 not acknowledged), frames up to 4 received and jobs
    up to 3 scheduled: the rebuilt session re-sends result 1 and computes 2 and 3 again, with
    the windows the original scheduling gave them."""
    scene = simulate("av2", frames=5, seed=3, column_scale=0.02)

    async def run():
        st = RedisSessions(URL, 60)
        sid = f"t-{uuid.uuid4().hex}"
        s = _session(sid)
        assert await st.create(s)
        s.highest_received, s.scheduled_upto, s.acked, s.highest_result = 4, 3, 0, 1
        s.n_frames, s.n_results = 5, 2
        frames = {q: wire.frame_to_proto(scene.frames[q], with_gt=True).SerializeToString() for q in range(1, 5)}
        res1 = pb.StreamResult(seq=1, mode=s.mode, prev_seq=0, next_seq=2)
        await st.write(s, frames=frames, results={1: res1.SerializeToString()})
        snap = await st.take_over(sid)
        r = session_from_snapshot(sid, snap)
        assert list(r.results) == [1] and r.results[1].next_seq == 2
        jobs = [r.jobs.get_nowait() for _ in range(r.jobs.qsize())]
        assert [(j.seq, j.prev_seq, j.next_seq, j.index) for j in jobs] == [(2, 1, 3, 1), (3, 2, 4, 1)]
        assert r.busy == 2 and r.epoch == 2
        assert [f.key for f in jobs[0].frames] == [scene.frames[q].key for q in (1, 2, 3)]
        assert sorted(r.frames) == [3, 4]  # what the next job (4, after frame 5) still needs
        await st.forget(sid)
        await st.close()

    asyncio.run(run())


def test_a_20_hz_snapshot_rebuilds_windows_two_frames_wide_and_one_an_older_server_wrote():
    """rigid at 20 Hz compares t with t±2: the rebuilt jobs span t−2 … t+2. A snapshot written by
    a server that kept one frame back (no frame t−2 in Redis) still resumes, its first window
    starting at the oldest frame held."""
    scene = simulate("av2", frames=7, seed=3, column_scale=0.02, sensor_hz=20.0)

    async def run():
        st = RedisSessions(URL, 60)
        for kept_from, want in ((1, [(3, 1, 5, 2), (4, 2, 6, 2)]), (2, [(3, 2, 5, 1), (4, 2, 6, 2)])):
            sid = f"t20-{uuid.uuid4().hex}"
            s = Session(sid, pb.MODE_CENTRED, "rigid", 0.05, "av2", 4, {})
            assert s.stride == 2 and s.credit >= 3
            assert await st.create(s)
            s.highest_received, s.scheduled_upto, s.acked, s.highest_result = 6, 4, 2, 2
            s.n_frames, s.n_results = 7, 3
            frames = {q: wire.frame_to_proto(scene.frames[q], with_gt=True).SerializeToString()
                      for q in range(kept_from, 7)}
            await st.write(s, frames=frames)
            r = session_from_snapshot(sid, await st.take_over(sid))
            jobs = [r.jobs.get_nowait() for _ in range(r.jobs.qsize())]
            assert [(j.seq, j.prev_seq, j.next_seq, j.index) for j in jobs] == want, kept_from
            assert [f.key for f in jobs[1].frames] == [scene.frames[q].key for q in range(2, 7)]
            await st.forget(sid)
        await st.close()

    asyncio.run(run())
