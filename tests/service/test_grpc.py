"""gRPC front end (services/grpc): a real grpc.aio server on loopback and real clients, no mocks.

The module's server runs on its own asyncio loop in a background thread (as the REST app would
embed it); the standalone process is tested for SIGTERM. Scenes are tiny simulations
(column_scale=0.02, ~1.8k points per frame) so the rigid estimator takes ~0.2 s per frame.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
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
from himo_lib.errors import ConfigError
from services.grpc.server import ApiKeyInterceptor, start_grpc_server
from services.grpc.wire import pb

REPO = Path(__file__).resolve().parents[2]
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


def _raw_stream(target: str, requests, timeout: float = 20.0, metadata=None, channel=None):
    """Send ``requests`` then half-close; returns (responses, RpcError or None)."""
    responses = []
    stub = _stub(target) if channel is None else himo_pb2_grpc.HimoStub(channel)
    try:
        for r in stub.StreamUndistort(iter(requests), timeout=timeout, metadata=metadata):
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
def test_a_20_hz_stream_compares_frames_two_apart_as_the_library_does(target, mode):
    """At 20 Hz rigid compares t with t±2 (min_baseline_s): a centred result waits for t+2, and
    every result equals the library's on the whole (centred) or truncated (causal) scene."""
    scene = simulate("av2", frames=7, seed=1, sensor_hz=20.0, column_scale=0.02)
    assert build_estimator("rigid").neighbour_stride(scene.sensor_period_s) == 2
    items = list(client.stream_scene(scene, target, mode=mode, estimator="rigid", chunk_bytes=64 * 1024))
    assert [i.seq for i in items] == list(range(7))
    ref = _centred_reference(scene, "rigid") if mode == "centred" else _causal_reference(scene, "rigid")
    for it, r in zip(items, ref):
        _assert_equal(it.result, r)
    if mode == "centred":
        assert [(i.prev_seq, i.next_seq) for i in items] == [(-1, 2), (0, 3), (0, 4), (1, 5), (2, 6), (3, 6), (4, -1)]
    else:
        assert [(i.prev_seq, i.next_seq) for i in items] == [(-1, -1), (0, -1)] + [(t - 2, -1) for t in range(2, 7)]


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
        "bad_option": ([_header(sid, estimator="rigid", options={"voxel_m": "big"})],
                       grpc.StatusCode.INVALID_ARGUMENT, "header.options"),
        "unknown_option": ([_header(sid, estimator="rigid", options={"nope": "1"})],
                           grpc.StatusCode.INVALID_ARGUMENT, "header.options"),
        "file_estimator": ([_header(sid, estimator="file", options={"path": "/etc/passwd"})],
                           grpc.StatusCode.INVALID_ARGUMENT, "never from a file it names"),
        "file_without_h5": ([_header(sid, estimator="file", options={"flow_key": "seflowpp_best"})],
                            grpc.StatusCode.INVALID_ARGUMENT, "HDF5 scene file"),
        "threads_option": ([_header(sid, estimator="rigid", options={"threads": "16"})],
                           grpc.StatusCode.INVALID_ARGUMENT, "server decides"),
        "truncated_chunks": ([h, *_chunks(0, f0, 4096)[:-1], *_chunks(1, f1, 4096)],
                             grpc.StatusCode.INVALID_ARGUMENT, "chunk"),
    }


@pytest.mark.parametrize("case", ["length_mismatch", "nan", "non_monotonic_time", "duplicate_seq",
                                  "seq_gap", "frame_before_header", "bad_estimator", "bad_option",
                                  "unknown_option", "file_estimator", "file_without_h5", "threads_option",
                                  "truncated_chunks"])
def test_bad_stream_input_is_rejected_and_server_stays_up(target, scene, case):
    requests, code, needle = _bad_frame_cases(scene, f"bad-{case}")[case]
    _, err = _raw_stream(target, requests)
    assert err is not None and err.code() == code, (err.code(), err.details())
    assert needle in err.details(), err.details()
    # the next stream is served normally
    short = Scene(frames=scene.frames[:3], sensor_period_s=scene.sensor_period_s)
    assert [i.seq for i in client.stream_scene(short, target, estimator="none")] == [0, 1, 2]


def test_estimator_options_reach_the_estimator_in_streams_and_unary_calls(target, scene):
    """The header's options build the session's estimator: rigid with another voxel size gives the
    library's result with that option, and differs from the default's."""
    short = Scene(frames=scene.frames[:3], sensor_period_s=scene.sensor_period_s, scene_id="opts")
    opts = {"max_speed_mps": 4.0, "axis_sweep": False}  # the scene's movers are faster: left static
    ref = undistort_scene(short, build_estimator("rigid", **opts))
    default = undistort_scene(short, "rigid")
    assert any(not np.array_equal(a.comp_dis, b.comp_dis) for a, b in zip(ref.frames, default.frames)), \
        "pick options that change this scene's result, or the test cannot see them ignored"
    got = client.undistort(short, target, estimator="rigid", options=opts, timeout=120)
    for a, b in zip(got.frames, ref.frames):
        _assert_equal(a, b)
    items = list(client.stream_scene(short, target, mode="centred", estimator="rigid", options=opts))
    for it, b in zip(items, ref.frames):
        _assert_equal(it.result, b)
    assert items[0].estimator == "rigid"
    with pytest.raises(grpc.RpcError) as ei:
        client.undistort(short, target, estimator="rigid", options={"voxel_m": "-1"}, timeout=60)
    assert ei.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "options" in ei.value.details()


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


def _wait_health(target: str, want: int, timeout: float = 30.0) -> None:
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


def _list_services(target: str) -> set[str]:
    stub = reflection_pb2_grpc.ServerReflectionStub(client.make_channel(target))
    resp = next(stub.ServerReflectionInfo(iter([reflection_pb2.ServerReflectionRequest(list_services="")]),
                                          timeout=15))
    return {s.name for s in resp.list_services_response.service}


def test_reflection_off_by_default(target):
    with pytest.raises(grpc.RpcError) as ei:
        _list_services(target)
    assert ei.value.code() == grpc.StatusCode.UNIMPLEMENTED


def test_reflection_lists_services(keyed_server):
    """reflection=True serves it, and (like health) without an API key."""
    target = f"127.0.0.1:{keyed_server.port}"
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
    from himo_lib.estimators import REGISTRY
    from himo_lib.io.h5 import result_estimator

    assert result_estimator(out) == "gt"
    # no --estimator: the result names the estimator the server ran (its default), not a placeholder
    out2 = tmp_path / "out2.h5"
    r = CliRunner().invoke(stream, [str(src), "-o", str(out2), "--target", target, "--mode", "causal"])
    assert r.exit_code == 0, r.output
    assert result_estimator(out2) in REGISTRY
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
    env = {**_clean_env(), "HIMO_API_KEYS": "standalone-key"}
    proc = subprocess.Popen([sys.executable, "-m", "services.grpc.server", "--port", "0", "--host", "127.0.0.1",
                             "--estimator", "gt", "--grace", str(grace)], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert "listening on port" in line, line + proc.stderr.read()
        tgt = f"127.0.0.1:{int(line.split()[-1])}"
        _wait_health(tgt, health_pb2.HealthCheckResponse.SERVING)
        # HIMO_API_KEYS from the environment is enforced by the standalone server
        with pytest.raises(grpc.RpcError) as ei:
            _stub(tgt).Undistort(pb.UndistortRequest(), timeout=15)
        assert ei.value.code() == grpc.StatusCode.UNAUTHENTICATED
        # an open stream (header sent, waiting) is told to reconnect when the server drains
        gate = threading.Event()

        def holding():
            yield _header("vehicle-1")
            gate.wait(15)

        call = _stub(tgt).StreamUndistort(holding(), timeout=30, metadata=[("x-api-key", "standalone-key")])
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


def _clean_env() -> dict:
    """os.environ without HIMO_* settings that would change a standalone server."""
    return {k: v for k, v in os.environ.items() if not k.startswith("HIMO_")}


def test_standalone_server_reports_tls_config_error():
    env = {**_clean_env(), "HIMO_GRPC_TLS_CERT": "/nonexistent/cert.pem"}
    proc = subprocess.run([sys.executable, "-m", "services.grpc.server", "--port", "0", "--host", "127.0.0.1"],
                          cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert "HIMO_GRPC_TLS_KEY" in proc.stderr and "error:" in proc.stderr


# ----------------------------------------------------------------------------- API keys
KEYS = ("key-alpha-7f3a", "key-beta-91c2")


@contextlib.contextmanager
def _running(loop_thread, **kw):
    """A server with these start_grpc_server keywords, stopped afterwards."""
    kw.setdefault("compute_workers", 2)
    handle = loop_thread.run(start_grpc_server(0, host="127.0.0.1", readiness_poll_s=0.1, **kw), timeout=60)
    try:
        yield handle
    finally:
        loop_thread.run(handle.stop(1.0), timeout=60)


@pytest.fixture(scope="module")
def keyed_server(loop_thread):
    with _running(loop_thread, api_keys=KEYS, reflection=True) as handle:
        yield handle


def _wait_until(cond, timeout: float = 30.0, what: str = "condition") -> None:
    t0 = time.monotonic()
    while not cond():
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


def _unary_request(scene: Scene, n: int = 2) -> pb.UndistortRequest:
    return pb.UndistortRequest(frames=[wire.frame_to_proto(f) for f in scene.frames[:n]], sensor_hz=10,
                               estimator="none")


def test_api_key_required_for_himo_rpcs(keyed_server, scene, caplog):
    caplog.set_level(logging.DEBUG)
    tgt = f"127.0.0.1:{keyed_server.port}"
    req = _unary_request(scene)
    stream_msgs = [_header("auth-1", estimator="none"), *_chunks(0, wire.frame_to_proto(scene.frames[0]))]
    for md, needle in ((None, "missing API key"), ([("x-api-key", "wrong-key")], "invalid API key"),
                       ([("authorization", "Bearer wrong-key")], "invalid API key"),
                       ([("authorization", "Basic " + KEYS[0])], "missing API key")):
        with pytest.raises(grpc.RpcError) as ei:
            _stub(tgt).Undistort(req, timeout=30, metadata=md)
        assert ei.value.code() == grpc.StatusCode.UNAUTHENTICATED, (md, ei.value.details())
        assert needle in ei.value.details() and "x-api-key" in ei.value.details()
        responses, err = _raw_stream(tgt, stream_msgs, timeout=30, metadata=md)
        assert err is not None and err.code() == grpc.StatusCode.UNAUTHENTICATED and not responses
    assert "auth-1" not in keyed_server.servicer.store.sessions  # refused before the handler ran
    # the right key, either metadata form, either key
    for md in ([("x-api-key", KEYS[0])], [("authorization", f"Bearer {KEYS[1]}")],
               [("authorization", f"bearer {KEYS[0]}")]):
        resp = _stub(tgt).Undistort(req, timeout=60, metadata=md)
        assert len(resp.frames) == 2
    responses, err = _raw_stream(tgt, [_header("auth-2", estimator="none"),
                                       *_chunks(0, wire.frame_to_proto(scene.frames[0])),
                                       *_chunks(1, wire.frame_to_proto(scene.frames[1])),
                                       pb.StreamRequest(end=pb.EndOfInput())],
                                 timeout=60, metadata=[("authorization", f"Bearer {KEYS[1]}")])
    assert err is None and [r.result.seq for r in responses if r.WhichOneof("msg") == "result"] == [0, 1]
    # the client library: api_key= on both calls
    short = Scene(frames=scene.frames[:3], sensor_period_s=scene.sensor_period_s)
    assert [i.seq for i in client.stream_scene(short, tgt, estimator="none", api_key=KEYS[1])] == [0, 1, 2]
    assert len(client.undistort(short, tgt, estimator="none", api_key=KEYS[0], timeout=60).frames) == 3
    with pytest.raises(grpc.RpcError) as ei:
        list(client.stream_scene(short, tgt, estimator="none"))
    assert ei.value.code() == grpc.StatusCode.UNAUTHENTICATED
    # health needs no key (load balancer / kubelet probes)
    _wait_health(tgt, health_pb2.HealthCheckResponse.SERVING)
    assert keyed_server.servicer.buffered_bytes == 0
    logged = caplog.text
    assert all(k not in logged for k in (*KEYS, "wrong-key")), "an API key was logged"


@pytest.mark.parametrize("metadata, ok", [
    ((("x-api-key", KEYS[0]),), True),
    ((("x-api-key", f" {KEYS[1]} "),), True),
    ((("authorization", f"Bearer {KEYS[0]}"),), True),
    ((("authorization", f"BEARER   {KEYS[0]}"),), True),
    ((("x-api-key", KEYS[0] + "x"),), False),
    ((("x-api-key", ""),), False),
    ((("authorization", KEYS[0]),), False),
    ((("x-api-key-bin", KEYS[0].encode()),), False),
    ((), False),
])
def test_api_key_check_forms(metadata, ok):
    check = ApiKeyInterceptor(KEYS)
    assert (check.check(metadata) is None) is ok


# ----------------------------------------------------------------------------- TLS
def _openssl(*args: str, cwd: Path) -> None:
    r = subprocess.run(["openssl", *args], cwd=cwd, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr


def _make_ca(d: Path, name: str) -> None:
    _openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
             "-keyout", f"{name}.key", "-out", f"{name}.pem", "-subj", f"/CN={name}", "-days", "2",
             "-addext", "basicConstraints=critical,CA:TRUE",
             "-addext", "keyUsage=critical,keyCertSign,cRLSign", cwd=d)


def _make_leaf(d: Path, name: str, ca: str, ext: str) -> None:
    (d / f"{name}.ext").write_text(ext)
    _openssl("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
             "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN={name}", cwd=d)
    _openssl("x509", "-req", "-in", f"{name}.csr", "-CA", f"{ca}.pem", "-CAkey", f"{ca}.key",
             "-set_serial", str(abs(hash(name)) % 10**12 + 1), "-out", f"{name}.pem", "-days", "2",
             "-extfile", f"{name}.ext", cwd=d)


@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> dict:
    """A test CA with a server certificate for localhost/127.0.0.1 and a client certificate,
    and a second, untrusted CA with its own client certificate (made with the openssl CLI)."""
    d = tmp_path_factory.mktemp("pki")
    _make_ca(d, "ca")
    _make_ca(d, "rogue-ca")
    _make_leaf(d, "server", "ca", "subjectAltName=DNS:localhost,IP:127.0.0.1\nextendedKeyUsage=serverAuth\n")
    _make_leaf(d, "client", "ca", "extendedKeyUsage=clientAuth\n")
    _make_leaf(d, "rogue-client", "rogue-ca", "extendedKeyUsage=clientAuth\n")
    return {n: str(d / n) for n in ("ca.pem", "rogue-ca.pem", "server.pem", "server.key", "client.pem",
                                    "client.key", "rogue-client.pem", "rogue-client.key")}


def _health_check(channel: grpc.Channel) -> int:
    return health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(service=""), timeout=30).status


def _refused(channel: grpc.Channel) -> grpc.StatusCode:
    """The status of a health check that must fail (the handshake or the plaintext preface)."""
    with pytest.raises(grpc.RpcError) as ei:
        _health_check(channel)
    return ei.value.code()


def test_tls_server(loop_thread, pki, scene):
    with _running(loop_thread, tls_cert=pki["server.pem"], tls_key=pki["server.key"],
                  api_keys=KEYS) as handle:
        tgt = f"localhost:{handle.port}"
        creds = client.tls_credentials(pki["ca.pem"])
        ch = client.make_channel(tgt, credentials=creds)
        _health_check(ch)  # TLS client: served
        resp = himo_pb2_grpc.HimoStub(ch).Undistort(_unary_request(scene), timeout=60,
                                                    metadata=[("x-api-key", KEYS[0])])
        assert len(resp.frames) == 2
        short = Scene(frames=scene.frames[:3], sensor_period_s=scene.sensor_period_s)
        items = client.stream_scene(short, tgt, estimator="none", api_key=KEYS[0], credentials=creds)
        assert [i.seq for i in items] == [0, 1, 2]
        # by IP address: the certificate names 127.0.0.1 too; or check it against a name
        ip = client.make_channel(f"127.0.0.1:{handle.port}", credentials=creds, tls_server_name="localhost")
        _health_check(ip)
        # a plaintext client, and a client that does not trust the server's CA, are refused
        assert _refused(client.make_channel(f"127.0.0.1:{handle.port}")) == grpc.StatusCode.UNAVAILABLE
        untrusting = client.make_channel(tgt, credentials=client.tls_credentials(pki["rogue-ca.pem"]))
        assert _refused(untrusting) == grpc.StatusCode.UNAVAILABLE
        for c in (ch, ip, untrusting):
            c.close()


def test_mutual_tls_requires_client_certificate(loop_thread, pki):
    with _running(loop_thread, tls_cert=pki["server.pem"], tls_key=pki["server.key"],
                  tls_client_ca=pki["ca.pem"]) as handle:
        tgt = f"localhost:{handle.port}"
        with_cert = client.make_channel(tgt, credentials=client.tls_credentials(
            pki["ca.pem"], pki["client.pem"], pki["client.key"]))
        assert _health_check(with_cert) in (health_pb2.HealthCheckResponse.SERVING,
                                            health_pb2.HealthCheckResponse.NOT_SERVING)
        no_cert = client.make_channel(tgt, credentials=client.tls_credentials(pki["ca.pem"]))
        assert _refused(no_cert) == grpc.StatusCode.UNAVAILABLE
        rogue = client.make_channel(tgt, credentials=client.tls_credentials(
            pki["ca.pem"], pki["rogue-client.pem"], pki["rogue-client.key"]))
        assert _refused(rogue) == grpc.StatusCode.UNAVAILABLE
        assert _refused(client.make_channel(f"127.0.0.1:{handle.port}")) == grpc.StatusCode.UNAVAILABLE
        _health_check(with_cert)  # still served after the refusals
        for c in (with_cert, no_cert, rogue):
            c.close()


def test_server_logs_its_transport(loop_thread, pki, caplog):
    caplog.set_level(logging.INFO, logger="himo.grpc")
    tls = dict(tls_cert=pki["server.pem"], tls_key=pki["server.key"])
    for kw, needle in ((dict(api_keys=KEYS), "plaintext but API keys are required"),
                       (tls, "(TLS, API keys off"), ({**tls, "tls_client_ca": pki["ca.pem"]}, "(mutual TLS,")):
        caplog.clear()
        with _running(loop_thread, **kw):
            pass
        assert needle in caplog.text, caplog.text
    assert all(k not in caplog.text for k in KEYS)


def test_tls_config_errors(loop_thread, pki, tmp_path):
    not_pem = tmp_path / "not.pem"
    not_pem.write_text("hello")
    cases = [
        (dict(tls_cert=pki["server.pem"]), "HIMO_GRPC_TLS_KEY"),
        (dict(tls_key=pki["server.key"]), "HIMO_GRPC_TLS_CERT"),
        (dict(tls_client_ca=pki["ca.pem"]), "HIMO_GRPC_TLS_CLIENT_CA"),
        (dict(tls_cert=str(tmp_path / "missing.pem"), tls_key=pki["server.key"]), "HIMO_GRPC_TLS_CERT"),
        (dict(tls_cert=pki["server.pem"], tls_key=str(not_pem)), "HIMO_GRPC_TLS_KEY"),
        (dict(tls_cert=pki["server.pem"], tls_key=pki["server.key"], tls_client_ca=str(tmp_path)),
         "HIMO_GRPC_TLS_CLIENT_CA"),
    ]
    for kw, setting in cases:
        with pytest.raises(ConfigError) as ei:
            loop_thread.run(start_grpc_server(0, host="127.0.0.1", **kw), timeout=60)
        assert setting in str(ei.value), (kw, str(ei.value))


def test_stream_cli_with_api_key_and_tls(loop_thread, pki, tmp_path, scene):
    from click.testing import CliRunner

    from himo_lib.io.h5 import write_scene
    from services.grpc.stream_cli import stream

    short = Scene(frames=scene.frames[:3], sensor_period_s=scene.sensor_period_s, scene_id="cli-tls")
    src = write_scene(short, tmp_path / "in.h5")
    out = tmp_path / "out.h5"
    with _running(loop_thread, tls_cert=pki["server.pem"], tls_key=pki["server.key"],
                  tls_client_ca=pki["ca.pem"], api_keys=KEYS) as handle:
        args = [str(src), "-o", str(out), "--target", f"localhost:{handle.port}", "--estimator", "none",
                "--tls-ca", pki["ca.pem"], "--tls-cert", pki["client.pem"], "--tls-key", pki["client.key"],
                "--connect-timeout", "60"]
        r = CliRunner().invoke(stream, args, env={"HIMO_API_KEY": KEYS[1]})
        assert r.exit_code == 0, r.output
        assert "streamed 3 frames" in r.output
        r = CliRunner().invoke(stream, [*args, "--api-key", KEYS[0]])
        assert r.exit_code == 0, r.output
        r = CliRunner().invoke(stream, args, env={"HIMO_API_KEY": ""})
        assert r.exit_code == 2 and "UNAUTHENTICATED" in r.output and "x-api-key" in r.output, r.output


# ----------------------------------------------------------------------------- buffer budget
def _partial_frame(seq: int, chunks: int, chunk_bytes: int, count: int = 10) -> list[pb.StreamRequest]:
    """The first ``chunks`` chunks of a frame announced as ``count`` chunks (never completed)."""
    return [pb.StreamRequest(chunk=pb.FrameChunk(seq=seq, chunk_index=i, chunk_count=count,
                                                 total_bytes=count * chunk_bytes, data=bytes(chunk_bytes)))
            for i in range(chunks)]


def test_partial_frames_share_a_server_wide_buffer_budget(loop_thread, scene):
    chunk = 60_000
    with _running(loop_thread, max_buffered_bytes=200_000) as handle:
        tgt = f"127.0.0.1:{handle.port}"
        sv = handle.servicer
        gate = threading.Event()

        def holding():
            yield _header("budget-holder", estimator="none")
            yield from _partial_frame(0, 2, chunk)
            gate.wait(60)

        call = _stub(tgt).StreamUndistort(holding(), timeout=120)
        try:
            assert next(call).WhichOneof("msg") == "credit"
            _wait_until(lambda: sv.buffered_bytes == 2 * chunk, what="the holder's 2 chunks")
            # a second stream's partial frame would take the total over 200 000 bytes
            _, err = _raw_stream(tgt, [_header("budget-second", estimator="none"), *_partial_frame(0, 2, chunk)],
                                 timeout=60)
            assert err is not None and err.code() == grpc.StatusCode.RESOURCE_EXHAUSTED, err
            assert "buffer budget" in err.details() and "max_buffered_bytes" in err.details(), err.details()
            _wait_until(lambda: sv.buffered_bytes == 2 * chunk, what="the refused stream's bytes released")
        finally:
            call.cancel()
            gate.set()
        _wait_until(lambda: sv.buffered_bytes == 0, what="the cancelled stream's bytes released")
        # one frame bigger than the whole budget is refused too, and released
        _, err = _raw_stream(tgt, [_header("budget-big", estimator="none"), *_partial_frame(0, 4, chunk)],
                             timeout=60)
        assert err is not None and err.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        _wait_until(lambda: sv.buffered_bytes == 0, what="the big frame's bytes released")
        # complete frames (here ~40 kB each, one or several chunks) release their bytes: later streams work
        short = Scene(frames=scene.frames[:4], sensor_period_s=scene.sensor_period_s)
        assert [i.seq for i in client.stream_scene(short, tgt, estimator="none")] == [0, 1, 2, 3]
        assert [i.seq for i in client.stream_scene(short, tgt, estimator="none", chunk_bytes=16_384)] == [0, 1, 2, 3]
        _wait_until(lambda: sv.buffered_bytes == 0, what="no bytes left after complete frames")


def test_bring_your_own_flow_in_frames_unary_and_streamed(target, scene):
    """Estimator ``file`` over gRPC: each Frame carries another model's full flow (``Frame.flow``;
    here the GT flow) and the result equals the GT oracle's, unary and streamed (centred and
    causal); a frame without it gets pose flow only; ``flow_key`` is refused (no file here)."""
    short = Scene(frames=scene.frames[:4], sensor_period_s=scene.sensor_period_s, scene_id="byof")
    ref = undistort_scene(short, "gt")
    assert max(np.abs(f.comp_dis).max() for f in ref.frames) > 0.1
    flows = {f.key: f.gt.flow for f in short.frames}
    got = client.undistort(short, target, estimator="file", flows=flows, send_gt=False, timeout=120)
    assert got.estimator == "file"
    for a, b in zip(got.frames, ref.frames):
        _assert_equal(a, b)
    for mode in ("centred", "causal"):
        want = ref.frames if mode == "centred" else _causal_reference(short, "gt")
        items = list(client.stream_scene(short, target, mode=mode, estimator="file", flows=flows, send_gt=False))
        assert [i.seq for i in items] == [0, 1, 2, 3]
        for it, w in zip(items, want):
            _assert_equal(it.result, w)
    partial = {k: v for k, v in flows.items() if k != short.frames[1].key}
    got = client.undistort(short, target, estimator="file", flows=partial, send_gt=False, timeout=120)
    assert not np.any(got.frames[1].comp_dis) and np.any(got.frames[0].comp_dis)
    with pytest.raises(grpc.RpcError) as ei:
        client.undistort(short, target, estimator="file", options={"flow_key": "seflowpp_best"}, flows=flows,
                         timeout=60)
    assert ei.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "Frame.flow" in ei.value.details()


def test_himo_serve_no_rest_is_grpc_only(scene):
    """``himo serve --no-rest``: the gRPC server alone (streams scaled apart from the REST API): it
    serves the library's result, binds no HTTP port, and exits 0 on SIGTERM."""
    http = _free_port_target()
    proc = subprocess.Popen([sys.executable, "-m", "services.entry", "serve", "--no-rest", "--grpc-port", "0",
                             "--host", "127.0.0.1", "--port", http.split(":")[1], "--estimator", "rigid",
                             "--grace", "3"], cwd=REPO, env=_clean_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert "listening on port" in line, line + proc.stderr.read()
        tgt = f"127.0.0.1:{int(line.split()[-1])}"
        _wait_health(tgt, health_pb2.HealthCheckResponse.SERVING)
        short = Scene(frames=scene.frames[:2], sensor_period_s=scene.sensor_period_s, scene_id="norest")
        got = client.undistort(short, tgt, timeout=120)
        assert got.estimator == "rigid"
        for a, b in zip(got.frames, undistort_scene(short, "rigid").frames):
            _assert_equal(a, b)
        with socket.socket() as s:  # nothing listens on the HTTP port
            assert s.connect_ex(("127.0.0.1", int(http.split(":")[1]))) != 0
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=60)
        assert rc == 0, proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    bad = subprocess.run([sys.executable, "-m", "services.entry", "serve", "--no-rest", "--grpc-port", "-1"],
                         cwd=REPO, env=_clean_env(), capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "--no-rest" in bad.stderr, bad.stderr
