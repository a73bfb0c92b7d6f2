from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Mode(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    MODE_UNSPECIFIED: _ClassVar[Mode]
    MODE_CENTRED: _ClassVar[Mode]
    MODE_CAUSAL: _ClassVar[Mode]

class Encoding(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    ENCODING_UNSPECIFIED: _ClassVar[Encoding]
    ENCODING_RAW_LE: _ClassVar[Encoding]
MODE_UNSPECIFIED: Mode
MODE_CENTRED: Mode
MODE_CAUSAL: Mode
ENCODING_UNSPECIFIED: Encoding
ENCODING_RAW_LE: Encoding

class Frame(_message.Message):
    __slots__ = ("timestamp_ns", "key", "points", "lidar_dt", "lidar_id", "pose", "ego_motion", "intensity", "ground_mask", "gt_flow", "gt_flow_is_valid", "flow")
    TIMESTAMP_NS_FIELD_NUMBER: _ClassVar[int]
    KEY_FIELD_NUMBER: _ClassVar[int]
    POINTS_FIELD_NUMBER: _ClassVar[int]
    LIDAR_DT_FIELD_NUMBER: _ClassVar[int]
    LIDAR_ID_FIELD_NUMBER: _ClassVar[int]
    POSE_FIELD_NUMBER: _ClassVar[int]
    EGO_MOTION_FIELD_NUMBER: _ClassVar[int]
    INTENSITY_FIELD_NUMBER: _ClassVar[int]
    GROUND_MASK_FIELD_NUMBER: _ClassVar[int]
    GT_FLOW_FIELD_NUMBER: _ClassVar[int]
    GT_FLOW_IS_VALID_FIELD_NUMBER: _ClassVar[int]
    FLOW_FIELD_NUMBER: _ClassVar[int]
    timestamp_ns: int
    key: str
    points: bytes
    lidar_dt: bytes
    lidar_id: bytes
    pose: bytes
    ego_motion: bytes
    intensity: bytes
    ground_mask: bytes
    gt_flow: bytes
    gt_flow_is_valid: bytes
    flow: bytes
    def __init__(self, timestamp_ns: _Optional[int] = ..., key: _Optional[str] = ..., points: _Optional[bytes] = ..., lidar_dt: _Optional[bytes] = ..., lidar_id: _Optional[bytes] = ..., pose: _Optional[bytes] = ..., ego_motion: _Optional[bytes] = ..., intensity: _Optional[bytes] = ..., ground_mask: _Optional[bytes] = ..., gt_flow: _Optional[bytes] = ..., gt_flow_is_valid: _Optional[bytes] = ..., flow: _Optional[bytes] = ...) -> None: ...

class FrameOutput(_message.Message):
    __slots__ = ("key", "timestamp_ns", "num_points", "points_undistorted", "comp_dis", "flow_est", "dynamic", "compute_s")
    KEY_FIELD_NUMBER: _ClassVar[int]
    TIMESTAMP_NS_FIELD_NUMBER: _ClassVar[int]
    NUM_POINTS_FIELD_NUMBER: _ClassVar[int]
    POINTS_UNDISTORTED_FIELD_NUMBER: _ClassVar[int]
    COMP_DIS_FIELD_NUMBER: _ClassVar[int]
    FLOW_EST_FIELD_NUMBER: _ClassVar[int]
    DYNAMIC_FIELD_NUMBER: _ClassVar[int]
    COMPUTE_S_FIELD_NUMBER: _ClassVar[int]
    key: str
    timestamp_ns: int
    num_points: int
    points_undistorted: bytes
    comp_dis: bytes
    flow_est: bytes
    dynamic: bytes
    compute_s: float
    def __init__(self, key: _Optional[str] = ..., timestamp_ns: _Optional[int] = ..., num_points: _Optional[int] = ..., points_undistorted: _Optional[bytes] = ..., comp_dis: _Optional[bytes] = ..., flow_est: _Optional[bytes] = ..., dynamic: _Optional[bytes] = ..., compute_s: _Optional[float] = ...) -> None: ...

class UndistortRequest(_message.Message):
    __slots__ = ("frames", "estimator", "sensor_hz", "sensor_period_s", "scene_id", "options")
    class OptionsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: str
        def __init__(self, key: _Optional[str] = ..., value: _Optional[str] = ...) -> None: ...
    FRAMES_FIELD_NUMBER: _ClassVar[int]
    ESTIMATOR_FIELD_NUMBER: _ClassVar[int]
    SENSOR_HZ_FIELD_NUMBER: _ClassVar[int]
    SENSOR_PERIOD_S_FIELD_NUMBER: _ClassVar[int]
    SCENE_ID_FIELD_NUMBER: _ClassVar[int]
    OPTIONS_FIELD_NUMBER: _ClassVar[int]
    frames: _containers.RepeatedCompositeFieldContainer[Frame]
    estimator: str
    sensor_hz: float
    sensor_period_s: float
    scene_id: str
    options: _containers.ScalarMap[str, str]
    def __init__(self, frames: _Optional[_Iterable[_Union[Frame, _Mapping]]] = ..., estimator: _Optional[str] = ..., sensor_hz: _Optional[float] = ..., sensor_period_s: _Optional[float] = ..., scene_id: _Optional[str] = ..., options: _Optional[_Mapping[str, str]] = ...) -> None: ...

class UndistortResponse(_message.Message):
    __slots__ = ("scene_id", "estimator", "sensor_period_s", "frames", "compute_s")
    SCENE_ID_FIELD_NUMBER: _ClassVar[int]
    ESTIMATOR_FIELD_NUMBER: _ClassVar[int]
    SENSOR_PERIOD_S_FIELD_NUMBER: _ClassVar[int]
    FRAMES_FIELD_NUMBER: _ClassVar[int]
    COMPUTE_S_FIELD_NUMBER: _ClassVar[int]
    scene_id: str
    estimator: str
    sensor_period_s: float
    frames: _containers.RepeatedCompositeFieldContainer[FrameOutput]
    compute_s: float
    def __init__(self, scene_id: _Optional[str] = ..., estimator: _Optional[str] = ..., sensor_period_s: _Optional[float] = ..., frames: _Optional[_Iterable[_Union[FrameOutput, _Mapping]]] = ..., compute_s: _Optional[float] = ...) -> None: ...

class StreamHeader(_message.Message):
    __slots__ = ("session_id", "rig", "sensor_hz", "sensor_period_s", "estimator", "encoding", "mode", "resume", "last_acked_seq", "options")
    class OptionsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: str
        def __init__(self, key: _Optional[str] = ..., value: _Optional[str] = ...) -> None: ...
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    RIG_FIELD_NUMBER: _ClassVar[int]
    SENSOR_HZ_FIELD_NUMBER: _ClassVar[int]
    SENSOR_PERIOD_S_FIELD_NUMBER: _ClassVar[int]
    ESTIMATOR_FIELD_NUMBER: _ClassVar[int]
    ENCODING_FIELD_NUMBER: _ClassVar[int]
    MODE_FIELD_NUMBER: _ClassVar[int]
    RESUME_FIELD_NUMBER: _ClassVar[int]
    LAST_ACKED_SEQ_FIELD_NUMBER: _ClassVar[int]
    OPTIONS_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    rig: str
    sensor_hz: float
    sensor_period_s: float
    estimator: str
    encoding: Encoding
    mode: Mode
    resume: bool
    last_acked_seq: int
    options: _containers.ScalarMap[str, str]
    def __init__(self, session_id: _Optional[str] = ..., rig: _Optional[str] = ..., sensor_hz: _Optional[float] = ..., sensor_period_s: _Optional[float] = ..., estimator: _Optional[str] = ..., encoding: _Optional[_Union[Encoding, str]] = ..., mode: _Optional[_Union[Mode, str]] = ..., resume: _Optional[bool] = ..., last_acked_seq: _Optional[int] = ..., options: _Optional[_Mapping[str, str]] = ...) -> None: ...

class FrameChunk(_message.Message):
    __slots__ = ("seq", "chunk_index", "chunk_count", "total_bytes", "data", "has_crc32", "crc32")
    SEQ_FIELD_NUMBER: _ClassVar[int]
    CHUNK_INDEX_FIELD_NUMBER: _ClassVar[int]
    CHUNK_COUNT_FIELD_NUMBER: _ClassVar[int]
    TOTAL_BYTES_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    HAS_CRC32_FIELD_NUMBER: _ClassVar[int]
    CRC32_FIELD_NUMBER: _ClassVar[int]
    seq: int
    chunk_index: int
    chunk_count: int
    total_bytes: int
    data: bytes
    has_crc32: bool
    crc32: int
    def __init__(self, seq: _Optional[int] = ..., chunk_index: _Optional[int] = ..., chunk_count: _Optional[int] = ..., total_bytes: _Optional[int] = ..., data: _Optional[bytes] = ..., has_crc32: _Optional[bool] = ..., crc32: _Optional[int] = ...) -> None: ...

class ResultAck(_message.Message):
    __slots__ = ("seq",)
    SEQ_FIELD_NUMBER: _ClassVar[int]
    seq: int
    def __init__(self, seq: _Optional[int] = ...) -> None: ...

class EndOfInput(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class StreamRequest(_message.Message):
    __slots__ = ("header", "chunk", "ack", "end")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    CHUNK_FIELD_NUMBER: _ClassVar[int]
    ACK_FIELD_NUMBER: _ClassVar[int]
    END_FIELD_NUMBER: _ClassVar[int]
    header: StreamHeader
    chunk: FrameChunk
    ack: ResultAck
    end: EndOfInput
    def __init__(self, header: _Optional[_Union[StreamHeader, _Mapping]] = ..., chunk: _Optional[_Union[FrameChunk, _Mapping]] = ..., ack: _Optional[_Union[ResultAck, _Mapping]] = ..., end: _Optional[_Union[EndOfInput, _Mapping]] = ...) -> None: ...

class Credit(_message.Message):
    __slots__ = ("session_id", "highest_received_seq", "next_expected_seq", "acked_result_seq", "credit_until_seq", "credit_window", "resumed", "estimator")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    HIGHEST_RECEIVED_SEQ_FIELD_NUMBER: _ClassVar[int]
    NEXT_EXPECTED_SEQ_FIELD_NUMBER: _ClassVar[int]
    ACKED_RESULT_SEQ_FIELD_NUMBER: _ClassVar[int]
    CREDIT_UNTIL_SEQ_FIELD_NUMBER: _ClassVar[int]
    CREDIT_WINDOW_FIELD_NUMBER: _ClassVar[int]
    RESUMED_FIELD_NUMBER: _ClassVar[int]
    ESTIMATOR_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    highest_received_seq: int
    next_expected_seq: int
    acked_result_seq: int
    credit_until_seq: int
    credit_window: int
    resumed: bool
    estimator: str
    def __init__(self, session_id: _Optional[str] = ..., highest_received_seq: _Optional[int] = ..., next_expected_seq: _Optional[int] = ..., acked_result_seq: _Optional[int] = ..., credit_until_seq: _Optional[int] = ..., credit_window: _Optional[int] = ..., resumed: _Optional[bool] = ..., estimator: _Optional[str] = ...) -> None: ...

class Timings(_message.Message):
    __slots__ = ("queue_s", "compute_s", "server_s")
    QUEUE_S_FIELD_NUMBER: _ClassVar[int]
    COMPUTE_S_FIELD_NUMBER: _ClassVar[int]
    SERVER_S_FIELD_NUMBER: _ClassVar[int]
    queue_s: float
    compute_s: float
    server_s: float
    def __init__(self, queue_s: _Optional[float] = ..., compute_s: _Optional[float] = ..., server_s: _Optional[float] = ...) -> None: ...

class StreamResult(_message.Message):
    __slots__ = ("seq", "mode", "frame", "prev_seq", "next_seq", "timings")
    SEQ_FIELD_NUMBER: _ClassVar[int]
    MODE_FIELD_NUMBER: _ClassVar[int]
    FRAME_FIELD_NUMBER: _ClassVar[int]
    PREV_SEQ_FIELD_NUMBER: _ClassVar[int]
    NEXT_SEQ_FIELD_NUMBER: _ClassVar[int]
    TIMINGS_FIELD_NUMBER: _ClassVar[int]
    seq: int
    mode: Mode
    frame: FrameOutput
    prev_seq: int
    next_seq: int
    timings: Timings
    def __init__(self, seq: _Optional[int] = ..., mode: _Optional[_Union[Mode, str]] = ..., frame: _Optional[_Union[FrameOutput, _Mapping]] = ..., prev_seq: _Optional[int] = ..., next_seq: _Optional[int] = ..., timings: _Optional[_Union[Timings, _Mapping]] = ...) -> None: ...

class EndOfStream(_message.Message):
    __slots__ = ("session_id", "last_seq", "frames", "results")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    LAST_SEQ_FIELD_NUMBER: _ClassVar[int]
    FRAMES_FIELD_NUMBER: _ClassVar[int]
    RESULTS_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    last_seq: int
    frames: int
    results: int
    def __init__(self, session_id: _Optional[str] = ..., last_seq: _Optional[int] = ..., frames: _Optional[int] = ..., results: _Optional[int] = ...) -> None: ...

class StreamResponse(_message.Message):
    __slots__ = ("credit", "result", "end")
    CREDIT_FIELD_NUMBER: _ClassVar[int]
    RESULT_FIELD_NUMBER: _ClassVar[int]
    END_FIELD_NUMBER: _ClassVar[int]
    credit: Credit
    result: StreamResult
    end: EndOfStream
    def __init__(self, credit: _Optional[_Union[Credit, _Mapping]] = ..., result: _Optional[_Union[StreamResult, _Mapping]] = ..., end: _Optional[_Union[EndOfStream, _Mapping]] = ...) -> None: ...
