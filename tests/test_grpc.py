"""gRPC front end (services/grpc): a real grpc.aio server on loopback and real clients, no mocks.

The module's server runs on its own asyncio loop in a background thread (as the REST app would
embed it); the standalone process is tested for SIGTERM. Scenes are tiny simulations
(column_scale=0.02, ~1.8k points per frame) so the rigid estimator takes ~0.2 s per frame.
"""

from __future__ import annotations

import asyncio
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

from himo_lib.estimators import build_estimator
from himo_lib.pipeline import undistort_frame, undistort_scene
from himo_lib.sim import simulate
from himo_lib.types import Scene
from services.grpc import client, codegen, wire
from services.grpc._gen.himo.v1 import himo_pb2_grpc
from services.grpc.server import start_grpc_server
from services.grpc.wire import pb

REPO = Path(__file__).resolve().parents[1]
N_FRAMES = 20


# ----------------------------------------------------------------------------- fixtures
class _LoopThread:
    """An asyncio loop in a daemon thread; servers started on it share it like the REST app's."""

    def __init__(self) -> None:
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()

    def run(self, coro, timeout: float = 30.0):
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout)

    def close(self) -> None:
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(5)


@pytest.fixture(scope="module")
def loop_thread():
    lt = _LoopThread()
    yield lt
    lt.close()


@pytest.fixture(scope="module")
def ready_flag():
    return {"ready": True}


@pytest.fixture(scope="module")
def server(loop_thread, ready_flag):
    handle = loop_thread.run(start_grpc_server(
        0, host="127.0.0.1", readiness=lambda: ready_flag["ready"], readiness_poll_s=0.1,
        credit_window=4, compute_workers=2))
    yield handle
    loop_thread.run(handle.stop(2.0))


@pytest.fixture(scope="module")
def target(server) -> str:
    return f"127.0.0.1:{server.port}"


@pytest.fixture(scope="module")
def scene() -> Scene:
    return simulate("av2", frames=N_FRAMES, seed=1, column_scale=0.02)


def _causal_reference(scene: Scene, estimator: str) -> list:
    """Causal result t == undistort_frame on the scene truncated to frames [0..t]."""
    est = build_estimator(estimator)
    return [undistort_frame(Scene(frames=scene.frames[:t + 1], sensor_period_s=scene.sensor_period_s), t, est)
            for t in range(len(scene))]


def _centred_reference(scene: Scene, estimator: str) -> list:
    est = build_estimator(estimator)
    return [undistort_frame(scene, t, est) for t in range(len(scene))]


def _assert_equal(got, ref) -> None:
    assert got.key == ref.key
    for name in ("points_undistorted", "comp_dis", "flow_est"):
        np.testing.assert_allclose(getattr(got, name), getattr(ref, name), rtol=0, atol=1e-6, err_msg=name)
    np.testing.assert_array_equal(got.dynamic, ref.dynamic)


def _stub(target: str) -> himo_pb2_grpc.HimoStub:
    return himo_pb2_grpc.HimoStub(client.make_channel(target))


def _header(sid: str, mode=pb.MODE_CENTRED, estimator: str = "gt", **kw) -> pb.StreamRequest:
    kw.setdefault("last_acked_seq", -1)
    return pb.StreamRequest(header=pb.StreamHeader(session_id=sid, sensor_hz=10.0, sensor_period_s=0.1,
                                                   estimator=estimator, mode=mode, **kw))


def _chunks(seq: int, frame_msg: pb.Frame, chunk_bytes: int = 1 << 20) -> list[pb.StreamRequest]:
    return [pb.StreamRequest(chunk=c) for c in wire.chunk_frame(seq, frame_msg.SerializeToString(), chunk_bytes)]


def _raw_stream(target: str, requests, timeout: float = 20.0):
    """Send ``requests`` then half-close; returns (responses, RpcError or None)."""
    responses = []
    try:
        for r in _stub(target).StreamUndistort(iter(requests), timeout=timeout):
            responses.append(r)
    except grpc.RpcError as exc:
        return responses, exc
    return responses, None


# ----------------------------------------------------------------------------- stubs
def test_generated_stubs_match_proto(tmp_path):
    """The committed stubs are exactly what protoc makes of proto/himo/v1/himo.proto."""
    codegen.generate(tmp_path)
    for rel in codegen.GENERATED:
        new, old = (tmp_path / rel).read_text(), (codegen.GEN_DIR / rel).read_text()
        assert new == old, f"services/grpc/_gen/{rel} is stale: run python -m services.grpc.codegen"
    # the generated grpc module imports its messages relatively (no top-level 'himo' package)
    assert "from . import himo_pb2" in (codegen.GEN_DIR / "himo/v1/himo_pb2_grpc.py").read_text()
    assert pb.DESCRIPTOR.name == "himo/v1/himo.proto"


# ----------------------------------------------------------------------------- streaming parity
@pytest.mark.slow
@pytest.mark.parametrize("mode", ["centred", "causal"])
def test_stream_matches_library_rigid(target, scene, mode):
    items = list(client.stream_scene(scene, target, mode=mode, estimator="rigid", chunk_bytes=16 * 1024))
    assert [i.seq for i in items] == list(range(N_FRAMES))
    ref = _centred_reference(scene, "rigid") if mode == "centred" else _causal_reference(scene, "rigid")
    for it, r in zip(items, ref):
        _assert_equal(it.result, r)
        assert it.timestamp_ns == scene.frames[it.seq].timestamp_ns
    if mode == "centred":
        assert [(i.prev_seq, i.next_seq) for i in items[:2]] == [(-1, 1), (0, 2)]
        assert (items[-1].prev_seq, items[-1].next_seq) == (N_FRAMES - 2, -1)
    else:
        assert all(i.next_seq == -1 and i.prev_seq == i.seq - 1 for i in items)
    assert sum(int(i.result.dynamic.sum()) for i in items) > 0  # the rigid estimator found movers


@pytest.mark.parametrize("mode", ["centred", "causal"])
def test_stream_gt_chunked_realtime(target, scene, mode):
    """Tiny chunks with crc32, paced at 20x the sensor rate; the oracle is exact."""
    short = Scene(frames=scene.frames[:8], sensor_period_s=scene.sensor_period_s)
    items = list(client.stream_scene(short, target, mode=mode, estimator="gt", chunk_bytes=4096,
                                     realtime=True, speed=20.0))
    assert [i.seq for i in items] == list(range(8))
    ref = _centred_reference(short, "gt") if mode == "centred" else _causal_reference(short, "gt")
    for it, r in zip(items, ref):
        _assert_equal(it.result, r)
        assert it.latency_s >= 0 and it.compute_s > 0


# ----------------------------------------------------------------------------- resume
def test_resume_after_client_cancel(target, scene):
    sid = "resume-cancel-1"
    k = 7
    gen = client.stream_scene(scene, target, mode="centred", estimator="gt", session_id=sid)
    first = [next(gen) for _ in range(k)]
    gen.close()  # cancels the RPC mid-stream; the session stays on the server
    rest = list(client.stream_scene(scene, target, mode="centred", estimator="gt", session_id=sid,
                                    resume=True, last_acked_seq=first[-1].seq))
    seqs = [i.seq for i in first + rest]
    assert seqs == list(range(N_FRAMES))  # no gap, no duplicate
    for it, r in zip(first + rest, _centred_reference(scene, "gt")):
        _assert_equal(it.result, r)


class _CuttableProxy:
    """A TCP proxy whose open connections can be cut (like a cellular drop) while it keeps listening."""

    def __init__(self, upstream_port: int) -> None:
        self.upstream = ("127.0.0.1", upstream_port)
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.conns: list[socket.socket] = []
        self.lock = threading.Lock()
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while True:
            try:
                c, _ = self.sock.accept()
            except OSError:
                return
            u = socket.create_connection(self.upstream)
            with self.lock:
                self.conns += [c, u]
            for a, b in ((c, u), (u, c)):
                threading.Thread(target=self._pump, args=(a, b), daemon=True).start()

    @staticmethod
    def _pump(a: socket.socket, b: socket.socket) -> None:
        try:
            while data := a.recv(65536):
                b.sendall(data)
        except OSError:
            pass
        for s in (a, b):
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass

    def cut(self) -> None:
        with self.lock:
            conns, self.conns = self.conns, []
        for s in conns:
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            s.close()

    def close(self) -> None:
        self.cut()
        self.sock.close()


@pytest.mark.parametrize("mode", ["centred", "causal"])
def test_automatic_resume_after_connection_cut(server, scene, mode):
    proxy = _CuttableProxy(server.port)
    try:
        items = []
        for it in client.stream_scene(scene, f"127.0.0.1:{proxy.port}", mode=mode, estimator="gt",
                                      reconnect_delay_s=0.05):
            items.append(it)
            if it.seq in (5, 12):
                proxy.cut()
    finally:
        proxy.close()
    assert [i.seq for i in items] == list(range(N_FRAMES))
    assert max(i.attempt for i in items) == 2  # two reconnects, each resumed the same session
    ref = _centred_reference(scene, "gt") if mode == "centred" else _causal_reference(scene, "gt")
    for it, r in zip(items, ref):
        _assert_equal(it.result, r)


def test_resume_errors(target, scene):
    _, err = _raw_stream(target, [_header("never-opened", resume=True)])
    assert err.code() == grpc.StatusCode.NOT_FOUND and "session" in err.details()
    f0 = wire.frame_to_proto(scene.frames[0])
    _, err = _raw_stream(target, [_header("dup-1"), *_chunks(0, f0)])
    assert err is None
    _, err = _raw_stream(target, [_header("dup-1")])
    assert err.code() == grpc.StatusCode.ALREADY_EXISTS
    _, err = _raw_stream(target, [_header("dup-1", mode=pb.MODE_CAUSAL, resume=True)])
    assert err.code() == grpc.StatusCode.FAILED_PRECONDITION and "mode" in err.details()
    _, err = _raw_stream(target, [_header("dup-1", resume=True, last_acked_seq=5)])
    assert err.code() == grpc.StatusCode.OUT_OF_RANGE and "last_acked_seq" in err.details()


# ----------------------------------------------------------------------------- bad input
def _bad_frame_cases(scene: Scene, sid: str):
    f0, f1 = (wire.frame_to_proto(f) for f in scene.frames[:2])
    short_dt = pb.Frame()
    short_dt.CopyFrom(f1)
    short_dt.lidar_dt = f1.lidar_dt[:-4]
    nan_pts = pb.Frame()
    nan_pts.CopyFrom(f1)
    pts = np.frombuffer(f1.points, "<f4").copy()
    pts[30] = np.nan
    nan_pts.points = pts.tobytes()
    back_in_time = pb.Frame()
    back_in_time.CopyFrom(f1)
    back_in_time.timestamp_ns = f0.timestamp_ns - 1
    h = _header(sid)
    return {
        "length_mismatch": ([h, *_chunks(0, f0), *_chunks(1, short_dt)],
                            grpc.StatusCode.INVALID_ARGUMENT, "frame[seq=1].lidar_dt"),
        "nan": ([h, *_chunks(0, f0), *_chunks(1, nan_pts)], grpc.StatusCode.INVALID_ARGUMENT,
                "frame[seq=1].points"),
        "non_monotonic_time": ([h, *_chunks(0, f0), *_chunks(1, back_in_time)],
                               grpc.StatusCode.INVALID_ARGUMENT, "frame[seq=1].timestamp_ns"),
        "duplicate_seq": ([h, *_chunks(0, f0), *_chunks(0, f1)], grpc.StatusCode.INVALID_ARGUMENT,
                          "chunk.seq: 0 is a duplicate"),
        "seq_gap": ([h, *_chunks(0, f0), *_chunks(2, f1)], grpc.StatusCode.INVALID_ARGUMENT,
                    "chunk.seq: 2 skips ahead"),
        "frame_before_header": ([*_chunks(0, f0)], grpc.StatusCode.FAILED_PRECONDITION, "header"),
        "bad_estimator": ([_header(sid, estimator="nope")], grpc.StatusCode.INVALID_ARGUMENT,
                          "header.estimator"),
        "truncated_chunks": ([h, *_chunks(0, f0, 4096)[:-1], *_chunks(1, f1, 4096)],
                             grpc.StatusCode.INVALID_ARGUMENT, "chunk"),
    }


@pytest.mark.parametrize("case", ["length_mismatch", "nan", "non_monotonic_time", "duplicate_seq",
                                  "seq_gap", "frame_before_header", "bad_estimator", "truncated_chunks"])
def test_bad_stream_input_is_rejected_and_server_stays_up(target, scene, case):
    requests, code, needle = _bad_frame_cases(scene, f"bad-{case}")[case]
    _, err = _raw_stream(target, requests)
    assert err is not None and err.code() == code, (err.code(), err.details())
    assert needle in err.details(), err.details()
    # the next stream is served normally
    short = Scene(frames=scene.frames[:3], sensor_period_s=scene.sensor_period_s)
    assert [i.seq for i in client.stream_scene(short, target, estimator="none")] == [0, 1, 2]


def test_client_ignoring_credit_gets_resource_exhausted(target, scene):
    msgs = [_header("greedy")]
    for seq in range(8):
        msgs += _chunks(seq, wire.frame_to_proto(scene.frames[seq]))
    responses, err = _raw_stream(target, msgs)
    assert err is not None and err.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    assert "credit" in err.details() and "seq=4" in err.details()
    credit = responses[0].credit
    assert credit.credit_until_seq == 3 and credit.credit_window == 4 and credit.next_expected_seq == 0


def test_stream_admission_limit(loop_thread, scene):
    handle = loop_thread.run(start_grpc_server(0, host="127.0.0.1", max_streams=1, max_sessions=4))
    tgt = f"127.0.0.1:{handle.port}"
    try:
        gate = threading.Event()

        def holding():
            yield _header("holder")
            gate.wait(10)

        call = _stub(tgt).StreamUndistort(holding(), timeout=20)
        first = next(call)  # the holder is admitted and got its credit
        assert first.WhichOneof("msg") == "credit"
        _, err = _raw_stream(tgt, [_header("second")])
        assert err.code() == grpc.StatusCode.RESOURCE_EXHAUSTED and "streams" in err.details()
        gate.set()
        list(call)
    finally:
        loop_thread.run(handle.stop(1.0))


# ----------------------------------------------------------------------------- health, reflection
def _health(target: str, service: str) -> int:
    stub = health_pb2_grpc.HealthStub(client.make_channel(target))
    return stub.Check(health_pb2.HealthCheckRequest(service=service), timeout=5).status


def _wait_health(target: str, want: int, timeout: float = 3.0) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if all(_health(target, s) == want for s in ("", "himo.v1.Himo")):
            return
        time.sleep(0.05)
    raise AssertionError(f"health did not become {want}")


def test_health_follows_readiness(target, ready_flag):
    serving, not_serving = health_pb2.HealthCheckResponse.SERVING, health_pb2.HealthCheckResponse.NOT_SERVING
    _wait_health(target, serving)
    ready_flag["ready"] = False
    try:
        _wait_health(target, not_serving)
    finally:
        ready_flag["ready"] = True
    _wait_health(target, serving)


def test_reflection_lists_services(target):
    stub = reflection_pb2_grpc.ServerReflectionStub(client.make_channel(target))
    resp = next(stub.ServerReflectionInfo(iter([reflection_pb2.ServerReflectionRequest(list_services="")]),
                                          timeout=5))
    names = {s.name for s in resp.list_services_response.service}
    assert {"himo.v1.Himo", "grpc.health.v1.Health"} <= names
    resp = next(stub.ServerReflectionInfo(iter([reflection_pb2.ServerReflectionRequest(
        file_containing_symbol="himo.v1.Himo")]), timeout=5))
    assert resp.file_descriptor_response.file_descriptor_proto


# ----------------------------------------------------------------------------- unary
@pytest.mark.slow
def test_unary_equals_undistort_scene_and_short_deadline(target, scene):
    short = Scene(frames=scene.frames[:6], sensor_period_s=scene.sensor_period_s, scene_id="short")
    got = client.undistort(short, target, estimator="rigid", timeout=60)
    ref = undistort_scene(short, "rigid")
    assert got.estimator == "rigid" and len(got.frames) == len(ref.frames)
    for a, b in zip(got.frames, ref.frames):
        _assert_equal(a, b)
    # the server now knows rigid's speed: 20 frames cannot be done in 0.3 s and are refused
    t0 = time.monotonic()
    with pytest.raises(grpc.RpcError) as ei:
        client.undistort(scene, target, estimator="rigid", timeout=0.3)
    assert ei.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
    assert time.monotonic() - t0 < 2.0
    # and it is not left busy: a quick call right after is served
    assert len(client.undistort(short, target, estimator="none", timeout=10).frames) == 6


def test_unary_bad_input(target, scene):
    with pytest.raises(grpc.RpcError) as ei:
        client.undistort(scene, target, estimator="no-such-estimator")
    assert ei.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "no-such-estimator" in ei.value.details()
    one = Scene(frames=scene.frames[:1], sensor_period_s=scene.sensor_period_s)
    with pytest.raises(grpc.RpcError) as ei:
        client.undistort(one, target, estimator="none")
    assert ei.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "frames" in ei.value.details()
    req = pb.UndistortRequest(frames=[wire.frame_to_proto(f) for f in scene.frames[:2]], sensor_hz=10)
    req.frames[1].lidar_id = b"\x01\x02"
    with pytest.raises(grpc.RpcError) as ei:
        _stub(target).Undistort(req, timeout=10)
    assert ei.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "frames[1].lidar_id" in ei.value.details()


# ----------------------------------------------------------------------------- CLI
def test_stream_cli_writes_result(tmp_path, target, scene):
    from click.testing import CliRunner

    from himo_lib.io.h5 import read_result_arrays, write_scene
    from services.grpc.stream_cli import stream

    short = Scene(frames=scene.frames[:4], sensor_period_s=scene.sensor_period_s, scene_id="cli")
    src = write_scene(short, tmp_path / "in.h5")
    out = tmp_path / "out.h5"
    r = CliRunner().invoke(stream, [str(src), "-o", str(out), "--target", target, "--mode", "causal",
                                    "--estimator", "gt"])
    assert r.exit_code == 0, r.output
    assert "streamed 4 frames" in r.output and "p50" in r.output
    got = read_result_arrays(out, "lidar_undistorted")
    for ref in _causal_reference(short, "gt"):
        np.testing.assert_array_equal(got[ref.key], ref.points_undistorted)
    for args in ([str(tmp_path / "missing.h5"), "-o", str(out), "--target", target],
                 [str(src), "-o", str(out), "--target", _free_port_target(), "--connect-timeout", "0.2",
                  "--reconnects", "0"]):
        r = CliRunner().invoke(stream, args)
        assert r.exit_code == 2 and r.output.startswith("error:"), r.output
        assert len(r.output.strip().splitlines()) == 1, r.output


def _free_port_target() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"127.0.0.1:{s.getsockname()[1]}"


# ----------------------------------------------------------------------------- standalone + SIGTERM
def test_standalone_server_sigterm_exits_cleanly(scene):
    grace = 3.0
    proc = subprocess.Popen([sys.executable, "-m", "services.grpc.server", "--port", "0", "--host", "127.0.0.1",
                             "--estimator", "gt", "--grace", str(grace)], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert "listening on port" in line, line + proc.stderr.read()
        tgt = f"127.0.0.1:{int(line.split()[-1])}"
        _wait_health(tgt, health_pb2.HealthCheckResponse.SERVING, timeout=5)
        # an open stream (header sent, waiting) is told to reconnect when the server drains
        gate = threading.Event()

        def holding():
            yield _header("vehicle-1")
            gate.wait(15)

        call = _stub(tgt).StreamUndistort(holding(), timeout=20)
        assert next(call).WhichOneof("msg") == "credit"
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        with pytest.raises(grpc.RpcError) as ei:
            list(call)
        assert ei.value.code() == grpc.StatusCode.UNAVAILABLE and "draining" in ei.value.details()
        rc = proc.wait(timeout=grace + 5)
        elapsed = time.monotonic() - t0
        gate.set()
        assert rc == 0, proc.stderr.read()
        assert elapsed < grace + 2.0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
