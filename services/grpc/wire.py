"""The wire format of ``himo.v1`` shared by server and client: limits, channel settings, and the
conversion between :mod:`himo_lib.types` objects and the packed little-endian protobuf fields.

Decoding is strict: every byte length is checked against the point count implied by ``points``
and every float array against NaN/Inf *before* the frame reaches the library, and errors are
:class:`~himo_lib.errors.InputError` naming the wire field (``frame[seq=5].lidar_dt: ...``).
"""

from __future__ import annotations

import zlib
from typing import Iterator, Optional

import numpy as np

from himo_lib.errors import InputError
from himo_lib.types import Frame, FrameGT, FrameResult

from ._gen.himo.v1 import himo_pb2 as pb

__all__ = [
    "pb", "MAX_MESSAGE_BYTES", "DEFAULT_CHUNK_BYTES", "MAX_FRAME_BYTES", "MAX_POINTS",
    "DEFAULT_CREDIT_WINDOW", "SERVICE_NAME", "client_channel_options", "frame_to_proto",
    "frame_from_proto", "flow_from_proto", "output_to_proto", "output_from_proto", "chunk_frame", "period_from",
    "MODE_NAMES",
]

#: Fully-qualified service name (health checks, reflection).
SERVICE_NAME = "himo.v1.Himo"
#: grpc.max_receive_message_length / max_send_message_length on server **and** client. One unary
#: request holds a whole scene; stream frames are chunked well below this.
MAX_MESSAGE_BYTES = 64 * 1024 * 1024
#: The client splits a serialized frame into chunks of at most this many bytes.
DEFAULT_CHUNK_BYTES = 1024 * 1024
#: Largest serialized frame a stream accepts (sum of its chunks).
MAX_FRAME_BYTES = 256 * 1024 * 1024
#: Largest point count per frame.
MAX_POINTS = 4_000_000
#: Frames a stream may have outstanding (sent, result not yet acknowledged).
DEFAULT_CREDIT_WINDOW = 4

# Keepalive (grpc/grpc doc/keepalive.md). The client pings every 20 s, also without calls, so NAT
# and load-balancer idle timers never close a vehicle's connection; the server accepts pings
# every >= 10 s without data (below the client's interval, so no GOAWAY "too_many_pings").
CLIENT_KEEPALIVE_TIME_MS = 20_000
CLIENT_KEEPALIVE_TIMEOUT_MS = 10_000
SERVER_KEEPALIVE_TIME_MS = 30_000
SERVER_KEEPALIVE_TIMEOUT_MS = 10_000
SERVER_MIN_RECV_PING_INTERVAL_MS = 10_000
SERVER_MAX_PING_STRIKES = 2
#: Connections are recycled after this age (+ grace) so long-lived vehicles rebalance over
#: replicas; an open stream then sees UNAVAILABLE and the client resumes.
MAX_CONNECTION_AGE_MS = 30 * 60 * 1000
MAX_CONNECTION_AGE_GRACE_MS = 60 * 1000

MODE_NAMES = {pb.MODE_UNSPECIFIED: "centred", pb.MODE_CENTRED: "centred", pb.MODE_CAUSAL: "causal"}


def client_channel_options(max_message_bytes: int = MAX_MESSAGE_BYTES) -> list[tuple[str, int]]:
    """Channel options every HiMo client should use (message sizes and keepalive as the server)."""
    return [
        ("grpc.max_receive_message_length", int(max_message_bytes)),
        ("grpc.max_send_message_length", int(max_message_bytes)),
        ("grpc.keepalive_time_ms", CLIENT_KEEPALIVE_TIME_MS),
        ("grpc.keepalive_timeout_ms", CLIENT_KEEPALIVE_TIMEOUT_MS),
        ("grpc.keepalive_permit_without_calls", 1),
        ("grpc.http2.max_pings_without_data", 0),
        ("grpc.initial_reconnect_backoff_ms", 200),
        ("grpc.max_reconnect_backoff_ms", 5_000),
    ]


def period_from(sensor_hz: float, sensor_period_s: float, field: str = "") -> float:
    """T from the request: ``sensor_period_s`` when > 0, else ``1 / sensor_hz``; InputError otherwise."""
    p = f"{field}." if field else ""
    if sensor_period_s and sensor_period_s > 0:
        period = float(sensor_period_s)
        name = f"{p}sensor_period_s"
    elif sensor_hz and sensor_hz > 0:
        period = 1.0 / float(sensor_hz)
        name = f"{p}sensor_hz"
    else:
        raise InputError(f"{p}sensor_hz", "is missing or <= 0",
                         "give the LiDAR rotation rate, e.g. sensor_hz=10")
    if not np.isfinite(period) or not (1e-3 <= period <= 10.0):
        raise InputError(name, f"gives a sensor period of {period!r} s, outside 0.001..10 s")
    return period


# ------------------------------------------------------------------------------------ encode
def _le(arr: np.ndarray, dtype: str) -> bytes:
    return np.ascontiguousarray(arr, dtype=np.dtype(dtype).newbyteorder("<")).tobytes()


def frame_to_proto(frame: Frame, *, with_gt: bool = True, flow: "np.ndarray | None" = None) -> "pb.Frame":
    """Pack a library frame (every field the estimators may use); ``flow``: another model's (N, 3)
    flow for estimator ``file`` (``Frame.flow``)."""
    msg = pb.Frame(timestamp_ns=int(frame.timestamp_ns), key=frame.key,
                   points=_le(frame.points, "f4"), lidar_dt=_le(frame.lidar_dt_s, "f4"),
                   lidar_id=_le(frame.lidar_id, "u1"), pose=_le(frame.world_T_ego, "f8"))
    if frame.ego_next_T_ego is not None:
        msg.ego_motion = _le(frame.ego_next_T_ego, "f8")
    if frame.intensity is not None:
        msg.intensity = _le(frame.intensity, "f4")
    if frame.ground_mask is not None:
        msg.ground_mask = _le(frame.ground_mask, "u1")
    if with_gt and frame.gt is not None and frame.gt.flow is not None:
        msg.gt_flow = _le(frame.gt.flow, "f4")
        msg.gt_flow_is_valid = _le(frame.gt.flow_is_valid, "u1")
    if flow is not None:
        msg.flow = _le(np.asarray(flow, np.float32), "f4")
    return msg


def output_to_proto(result: FrameResult, timestamp_ns: int, compute_s: float) -> "pb.FrameOutput":
    n = int(result.points_undistorted.shape[0])
    return pb.FrameOutput(
        key=result.key, timestamp_ns=int(timestamp_ns), num_points=n,
        points_undistorted=_le(result.points_undistorted, "f4"), comp_dis=_le(result.comp_dis, "f4"),
        flow_est=_le(result.flow_est, "f4"),
        dynamic=b"" if result.dynamic is None else _le(result.dynamic, "u1"),
        compute_s=float(compute_s))


# ------------------------------------------------------------------------------------ decode
def _array(field: str, data: bytes, dtype: str, per_row: int, n: Optional[int],
           what: str, finite: bool = False) -> np.ndarray:
    itemsize = np.dtype(dtype).itemsize * per_row
    if n is None:
        if len(data) % itemsize:
            raise InputError(field, f"has {len(data)} bytes, not a multiple of {itemsize} ({what})",
                             "pack the array as little-endian row-major bytes")
        n = len(data) // itemsize
    elif len(data) != n * itemsize:
        raise InputError(field, f"has {len(data)} bytes for {n} points; expected {n * itemsize} ({what})",
                         "every per-point array must have one row per point of 'points'")
    arr = np.frombuffer(data, dtype=np.dtype(dtype).newbyteorder("<"))
    arr = arr.astype(np.dtype(dtype).newbyteorder("="), copy=True)
    if per_row > 1:
        arr = arr.reshape(n, per_row)
    if finite:
        bad = ~np.isfinite(arr)
        if bad.any():
            rows = np.unique(np.nonzero(bad)[0])
            raise InputError(field, f"has {rows.size} rows with NaN/Inf (first at row {int(rows[0])})",
                             "drop invalid returns before sending the sweep")
    return arr


def _matrix(field: str, data: bytes, required: bool) -> Optional[np.ndarray]:
    if not data:
        if required:
            raise InputError(field, "is missing", "every frame needs its 4x4 ego-to-world pose (16 float64)")
        return None
    if len(data) != 128:
        raise InputError(field, f"has {len(data)} bytes; expected 128 (16 float64, row-major 4x4)")
    return _array(field, data, "f8", 16, 1, "16 float64", finite=True).reshape(4, 4)


def frame_from_proto(msg: "pb.Frame", prefix: str = "") -> Frame:
    """Unpack and validate a frame; raises InputError naming ``{prefix}{wire field}``."""
    p = prefix
    if not msg.points:
        raise InputError(f"{p}points", "is empty", "every frame needs its (N, 3) float32 points")
    pts = _array(f"{p}points", msg.points, "f4", 3, None, "N*3 float32", finite=True)
    n = pts.shape[0]
    if n > MAX_POINTS:
        raise InputError(f"{p}points", f"has {n} points, over the limit of {MAX_POINTS}")
    if not msg.lidar_dt:
        raise InputError(f"{p}lidar_dt", "is missing",
                         "HiMo needs each point's firing time in seconds after the sweep start")
    dt = _array(f"{p}lidar_dt", msg.lidar_dt, "f4", 1, n, "N float32 seconds", finite=True)
    lid = _array(f"{p}lidar_id", msg.lidar_id, "u1", 1, n, "N uint8") if msg.lidar_id else None
    pose = _matrix(f"{p}pose", msg.pose, required=True)
    ego = _matrix(f"{p}ego_motion", msg.ego_motion, required=False)
    intensity = _array(f"{p}intensity", msg.intensity, "f4", 1, n, "N float32") if msg.intensity else None
    ground = None
    if msg.ground_mask:
        ground = _array(f"{p}ground_mask", msg.ground_mask, "u1", 1, n, "N uint8") != 0
    gt = None
    if msg.gt_flow:
        flow = _array(f"{p}gt_flow", msg.gt_flow, "f4", 3, n, "N*3 float32", finite=True)
        valid = (_array(f"{p}gt_flow_is_valid", msg.gt_flow_is_valid, "u1", 1, n, "N uint8") != 0
                 if msg.gt_flow_is_valid else np.ones(n, bool))
        gt = FrameGT(flow=flow, flow_is_valid=valid, instance_id=np.zeros(n, np.int32),
                     category=np.zeros(n, np.uint8))
    return Frame.build(prefix=p, timestamp_ns=int(msg.timestamp_ns), key=msg.key or None, points=pts,
                       lidar_dt_s=dt, lidar_id=lid, world_T_ego=pose, intensity=intensity,
                       ground_mask=ground, ego_next_T_ego=ego, gt=gt)


def flow_from_proto(msg: "pb.Frame", n: int, prefix: str = "") -> "np.ndarray | None":
    """The frame's ``flow`` field (estimator ``file``): (N, 3) float32, finite; None when absent."""
    if not msg.flow:
        return None
    return _array(f"{prefix}flow", msg.flow, "f4", 3, n, "N*3 float32", finite=True)


def output_from_proto(msg: "pb.FrameOutput") -> FrameResult:
    """Unpack a result (trusted: it comes from the server)."""
    n = int(msg.num_points)

    def arr3(b: bytes) -> np.ndarray:
        return np.frombuffer(b, dtype="<f4").astype(np.float32).reshape(n, 3)

    dyn = np.frombuffer(msg.dynamic, dtype=np.uint8).astype(bool) if msg.dynamic else None
    return FrameResult(key=msg.key, points_undistorted=arr3(msg.points_undistorted),
                       comp_dis=arr3(msg.comp_dis), flow_est=arr3(msg.flow_est), dynamic=dyn)


# ------------------------------------------------------------------------------------ chunks
def chunk_frame(seq: int, payload: bytes, chunk_bytes: int = DEFAULT_CHUNK_BYTES, *,
                crc: bool = True) -> Iterator["pb.FrameChunk"]:
    """Split a serialized :class:`pb.Frame` into :class:`pb.FrameChunk` messages."""
    if chunk_bytes < 1:
        raise ValueError("chunk_bytes must be >= 1")
    total = len(payload)
    count = max(1, -(-total // chunk_bytes))
    checksum = zlib.crc32(payload) & 0xFFFFFFFF if crc else 0
    view = memoryview(payload)
    for i in range(count):
        yield pb.FrameChunk(seq=seq, chunk_index=i, chunk_count=count, total_bytes=total,
                            data=bytes(view[i * chunk_bytes:(i + 1) * chunk_bytes]),
                            has_crc32=crc, crc32=checksum)
