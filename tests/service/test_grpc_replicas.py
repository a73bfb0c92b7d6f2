"""Streams that survive a replica: two real ``himo serve --no-rest`` processes sharing one real
Redis (``HIMO_GRPC_SESSIONS=redis``). A stream cut from the first — killed mid-stream
(SIGKILL: a crash), or drained by SIGTERM (a rolling update) — resumes on the second: every
frame's result arrives exactly once, in order, equal to the library's uninterrupted run
(``rigid`` carries motion priors from frame to frame: they travel through Redis too).

Redis: 127.0.0.1:6379 database 11 (skipped with the reason when it does not answer).
A failing test prints both servers' logs.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import grpc
import numpy as np
import pytest

from himo_lib.pipeline import undistort_frame, undistort_scene
from himo_lib.estimators import build_estimator
from himo_lib.sim import simulate
from himo_lib.types import Scene

REPO = Path(__file__).resolve().parents[2]
REDIS_URL = "redis://127.0.0.1:6379/11"

redis = pytest.importorskip("redis")
pytest.importorskip("grpc_health")
from services.grpc import client  # noqa: E402
from services.grpc.wire import pb  # noqa: E402


def _redis_or_skip():
    r = redis.Redis.from_url(REDIS_URL, socket_connect_timeout=2)
    try:
        r.ping()
    except redis.RedisError as exc:
        pytest.skip(f"no Redis at {REDIS_URL} ({exc}); these tests need a real one")
    return r


class Replica:
    """One ``himo serve --no-rest`` process; its stderr is collected for the failure report."""

    def __init__(self, name: str, extra_env: dict | None = None) -> None:
        """Started with ``--ops-port 0``: ``self.ops`` is its /healthz /readyz /metrics base URL."""
        env = {k: v for k, v in os.environ.items() if not k.startswith("HIMO_")}
        env.update({"HIMO_REDIS_URL": REDIS_URL, "HIMO_GRPC_SESSIONS": "redis",
                    "HIMO_ESTIMATOR_OPTIONS": "threads=1", **(extra_env or {})})
        self.name = name
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "services.entry", "serve", "--no-rest", "--grpc-port", "0", "--host",
             "127.0.0.1", "--estimator", "rigid", "--grace", "5", "--log-level", "info", "--ops-port", "0"],
            cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.log: list[str] = []
        line = self.proc.stdout.readline()
        ops_line = self.proc.stdout.readline()
        threading.Thread(target=self._drain, daemon=True).start()
        if "listening on port" not in line or "ops" not in ops_line:
            self.proc.wait(timeout=60)
            raise AssertionError(f"{name} did not start: {line!r} {ops_line!r}\n{self.logs()}")
        self.target = f"127.0.0.1:{int(line.split()[-1])}"
        self.ops = f"http://127.0.0.1:{int(ops_line.split()[-1])}"
        from grpc_health.v1 import health_pb2, health_pb2_grpc

        deadline = time.monotonic() + 90
        stub = health_pb2_grpc.HealthStub(client.make_channel(self.target))
        while True:
            try:
                if stub.Check(health_pb2.HealthCheckRequest(service="himo.v1.Himo"), timeout=5).status == \
                        health_pb2.HealthCheckResponse.SERVING:
                    break
            except grpc.RpcError:
                pass
            if time.monotonic() > deadline:
                raise AssertionError(f"{name} never became SERVING\n{self.logs()}")
            time.sleep(0.1)

    def get(self, path: str) -> tuple[int, str]:
        import urllib.error
        import urllib.request

        try:
            with urllib.request.urlopen(self.ops + path, timeout=10) as r:
                return r.status, r.read().decode()
        except urllib.error.HTTPError as exc:
            return exc.code, exc.read().decode()

    def metric(self, name: str) -> float:
        """The value of one sample line of /metrics (``name`` with its labels, as printed)."""
        code, text = self.get("/metrics")
        assert code == 200, text
        for line in text.splitlines():
            if line.startswith(name + " "):
                return float(line.split()[-1])
        raise AssertionError(f"{name} not in /metrics:\n{text}")

    def _drain(self) -> None:
        for line in self.proc.stderr:
            self.log.append(line)

    def logs(self) -> str:
        return f"--- {self.name} log ---\n" + "".join(self.log[-200:])

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(timeout=60)


@pytest.fixture()
def replicas():
    """Starts replicas; at teardown stops them and prints their logs (pytest shows them only
    when the test failed)."""
    _redis_or_skip()
    started: list[Replica] = []

    def start(name: str) -> Replica:
        started.append(Replica(name))
        return started[-1]

    yield start
    for r in started:
        r.stop()
        print(r.logs())


_SCENES: dict[float, Scene] = {}


def _scene_at(hz: float) -> Scene:
    if hz not in _SCENES:
        _SCENES[hz] = simulate("av2", frames=8, seed=1, scenario="urban", column_scale=0.02, sensor_hz=hz)
    return _SCENES[hz]


@pytest.fixture(scope="module")
def scene() -> Scene:
    return _scene_at(10.0)


def _assert_equal(got, ref, what: str) -> None:
    assert got.key == ref.key, what
    for name in ("points_undistorted", "comp_dis", "flow_est"):
        np.testing.assert_array_equal(getattr(got, name), getattr(ref, name), err_msg=f"{what}: {name}")
    np.testing.assert_array_equal(got.dynamic, ref.dynamic, err_msg=what)


def _reference(scene: Scene, mode: str) -> list:
    if mode == "centred":
        return list(undistort_scene(scene, build_estimator("rigid", threads=1)).frames)
    est = build_estimator("rigid", threads=1)  # causal: window (t-1, t); one estimator carries its priors
    return [undistort_frame(Scene(frames=scene.frames[:t + 1], sensor_period_s=scene.sensor_period_s), t, est)
            for t in range(len(scene))]


@pytest.mark.parametrize("mode,cut,hz", [("centred", "kill", 10.0), ("causal", "kill", 10.0), ("centred", "drain", 10.0),
                                         # rigid compares t with t±2 at 20 Hz: the new replica
                                         # needs two frames back and the state after two results
                                         ("centred", "kill", 20.0), ("causal", "kill", 20.0)])
def test_a_stream_cut_from_one_replica_resumes_on_another(replicas, mode, cut, hz):
    scene = _scene_at(hz)
    a, b = replicas("replica-A"), replicas("replica-B")
    want = _reference(scene, mode)
    cut_after = 2
    got = []
    for item in client.stream_scene(scene, [a.target, b.target], mode=mode, estimator="rigid",
                                    session_id=f"replica-{uuid.uuid4().hex}", max_reconnects=4,
                                    reconnect_delay_s=0.2, connect_timeout_s=20):
        got.append(item)
        if item.seq == cut_after:
            if cut == "kill":
                a.proc.kill()  # a crash: nothing is flushed, the connection just dies
            else:
                a.proc.send_signal(signal.SIGTERM)  # a rolling update: drain, UNAVAILABLE
    seqs = [i.seq for i in got]
    assert seqs == list(range(len(scene))), seqs  # every result once, in order
    assert a.proc.wait(timeout=60) is not None
    attempts = [i.attempt for i in got]
    assert attempts == sorted(attempts) and attempts[cut_after] == 0, attempts
    assert attempts[-1] >= 1, f"the last results came from B after a reconnect: {attempts}"
    if cut == "kill":  # a crash: everything after the cut is B's
        assert min(attempts[cut_after + 1:]) >= 1, attempts
    assert any("resumed from Redis" in line for line in b.log), b.logs()
    assert b.metric('himo_grpc_session_resumes_total{source="redis"}') == 1
    assert b.metric("himo_grpc_stream_results_total") >= 1
    assert b.metric("himo_grpc_session_store_writes_total") > 0
    assert b.get("/healthz")[0] == 200 and b.get("/readyz")[0] == 200
    for it, w in zip(got, want):
        _assert_equal(it.result, w, f"{mode} seq {it.seq}")


def test_the_old_replica_is_fenced_out_when_another_resumes(replicas, scene):
    """A replica whose connection only looked alive loses the session the moment another
    replica resumes it: its next write is refused and its stream ends ABORTED, while the new
    replica finishes the session; the old one never writes a result again."""
    a, b = replicas("replica-A"), replicas("replica-B")
    sid = f"fence-{uuid.uuid4().hex}"
    first = scene.frames[:3]
    stub_a = client.himo_pb2_grpc.HimoStub(client.make_channel(a.target))
    header = pb.StreamHeader(session_id=sid, sensor_hz=10.0, sensor_period_s=0.1, estimator="rigid",
                             mode=pb.MODE_CAUSAL, last_acked_seq=-1)
    out_a: list = []
    release = threading.Event()

    def requests():
        yield pb.StreamRequest(header=header)
        for seq, f in enumerate(first):
            for c in client.wire.chunk_frame(seq, client.wire.frame_to_proto(f, with_gt=False).SerializeToString(),
                                             1 << 20):
                yield pb.StreamRequest(chunk=c)
        release.wait(120)  # keep A's stream open (a half-open connection)
        yield pb.StreamRequest(ack=pb.ResultAck(seq=0))

    err: list = []

    def run_a():
        try:
            for r in stub_a.StreamUndistort(requests(), timeout=120):
                out_a.append(r)
        except grpc.RpcError as exc:
            err.append(exc)

    t = threading.Thread(target=run_a, daemon=True)
    t.start()
    deadline = time.monotonic() + 120
    while sum(r.WhichOneof("msg") == "result" for r in out_a) < 3:
        assert time.monotonic() < deadline and not err, (err, a.logs())
        time.sleep(0.05)
    assert a.metric("himo_grpc_active_streams") == 1  # what the HPA of deploy/k8s/grpc.yaml scales on
    assert a.metric("himo_grpc_sessions") == 1
    # B resumes after result 0 while A's stream is still open: B sends results 1, 2 again
    items = list(client.stream_scene(Scene(frames=scene.frames[:5], sensor_period_s=scene.sensor_period_s),
                                     b.target, mode="causal", estimator="rigid", session_id=sid,
                                     resume=True, last_acked_seq=0))
    assert [i.seq for i in items] == [1, 2, 3, 4]
    want = _reference(Scene(frames=scene.frames[:5], sensor_period_s=scene.sensor_period_s), "causal")
    for it in items:
        _assert_equal(it.result, want[it.seq], f"seq {it.seq}")
    release.set()  # A's stream acts again (an ack): A finds it lost the session
    t.join(timeout=120)
    assert err and err[0].code() == grpc.StatusCode.ABORTED, (err, a.logs())
    assert "another server" in err[0].details()


def test_a_resume_on_the_same_replica_keeps_its_warm_session(replicas, scene):
    """A client that drops its connection and comes back to the same replica continues the
    session that replica still holds (no takeover, no recompute: its writes in flight stay
    valid), every result once, equal to the library."""
    a = replicas("replica-A")
    sid = f"same-{uuid.uuid4().hex}"
    want = _reference(scene, "causal")
    first = client.stream_scene(scene, a.target, mode="causal", estimator="rigid", session_id=sid,
                                max_reconnects=0)
    got = []
    for item in first:
        got.append(item)
        if item.seq == 2:
            break
    first.close()  # the generator's cleanup cancels the call: a dropped connection
    rest = list(client.stream_scene(scene, a.target, mode="causal", estimator="rigid", session_id=sid,
                                    resume=True, last_acked_seq=2))
    got += rest
    assert [i.seq for i in got] == list(range(len(scene)))
    for it in got:
        _assert_equal(it.result, want[it.seq], f"seq {it.seq}")
    assert a.metric('himo_grpc_session_resumes_total{source="memory"}') == 1
    assert a.metric('himo_grpc_session_resumes_total{source="redis"}') == 0
    assert not any("resumed from Redis" in line for line in a.log)
