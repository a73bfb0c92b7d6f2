"""OpenAPI fragments of the REST API: request bodies, result media types and every error status.

FastAPI documents what a route's signature says; HiMo's routes read their bodies themselves (a
scene in one of three encodings), so the bodies, the result encodings and the RFC 9457 problem
responses are declared here. ``tests/service/test_schema_fuzz.py`` runs schemathesis (all phases)
against the server to keep the schema and the server in agreement.
"""

from __future__ import annotations

from himo_lib.io import wire
from himo_lib.autolabel import AUTOLABEL_PRESETS, LABEL_FUNCTIONS
from himo_lib.estimators import REGISTRY
from himo_lib.metrics import PRESETS

from ..jobs.model import TASKS

#: ``preset`` and ``label_fn`` of an autolabel job (POST /v1/jobs, ``task=autolabel``)
AUTOLABEL_PRESET_NAMES = tuple(AUTOLABEL_PRESETS)
AUTOLABEL_LABEL_FNS = tuple(LABEL_FUNCTIONS)
TASK_NAMES = TASKS

PROBLEM_MEDIA = "application/problem+json"

PROBLEM = {
    "type": "object",
    "required": ["type", "title", "status", "detail", "code"],
    "properties": {
        "type": {"type": "string"}, "title": {"type": "string"}, "status": {"type": "integer"},
        "detail": {"type": "string"}, "code": {"type": "string"},
        "field": {"type": ["string", "null"], "description": "the input field at fault"},
        "fix": {"type": ["string", "null"], "description": "what to change"},
    },
}

_WHY = {
    400: "malformed HTTP request",
    401: "an API key is required (X-API-Key or Authorization: Bearer)",
    403: "the API key is not valid, or a server-side path outside the data roots",
    404: "no such job for this API key (unknown, expired or another tenant's)",
    409: "conflict: Idempotency-Key reused for another request, job not finished, cancelled, or already final",
    410: "the result expired",
    413: "the body is over the limit",
    415: "Content-Type is not a scene encoding",
    422: "invalid input or parameter: `field` names it and `fix` says what to change",
    429: "rate or concurrency limit of this API key (Retry-After)",
    500: "a server defect (never for bad input)",
    503: "store down or full, queue full, or shutting down (Retry-After)",
}


def problems(*codes: int) -> dict:
    """``responses=`` entries for the given error statuses (problem+json)."""
    return {c: {"description": _WHY[c], "content": {PROBLEM_MEDIA: {"schema": PROBLEM}}} for c in codes}


#: the problems of every ``/v1`` route: keys, limits, parameters, store
V1 = problems(401, 403, 422, 429, 500, 503)


_NUM_ARRAY = {"type": "array", "items": {"type": "number"}}
_ROWS3 = {"type": "array", "items": {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 4}}
_MAT4 = {"type": "array", "minItems": 4, "maxItems": 4,
         "items": {"type": "array", "items": {"type": "number"}, "minItems": 4, "maxItems": 4}}

JSON_FRAME = {
    "type": "object",
    "required": ["timestamp_ns", "lidar", "lidar_dt", "pose"],
    "properties": {
        "timestamp_ns": {"type": "integer", "minimum": 0, "maximum": 2 ** 63 - 1},
        "key": {"type": ["string", "integer"], "maxLength": 128},
        "lidar": {**_ROWS3, "description": "N x 3 points in metres (ego frame), 4th column = intensity"},
        "lidar_dt": {**_NUM_ARRAY, "description": "N seconds after the sweep start"},
        "intensity": _NUM_ARRAY,
        "lidar_id": {"type": "array", "items": {"type": "integer", "minimum": 0, "maximum": 255}},
        "pose": {**_MAT4, "description": "4 x 4 ego-to-world"},
        "ground_mask": {"type": "array", "items": {"type": "boolean"}},
        "ego_motion": _MAT4,
        "flow": _ROWS3,
        "flow_is_valid": {"type": "array", "items": {"type": "boolean"}},
        "flow_category_indices": {"type": "array", "items": {"type": "integer", "minimum": 0, "maximum": 255}},
        "flow_instance_id": {"type": "array", "items": {"type": "integer"}},
    },
}

_EXAMPLE_FRAME = {"lidar": [[10.0, 0.0, 1.0], [10.5, 0.2, 1.1], [-8.0, 3.0, 0.5], [0.0, 12.0, 2.0]],
                  "lidar_dt": [0.0, 0.05, 0.02, 0.09], "pose": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}
SCENE_EXAMPLE = {"sensor_hz": 10, "scene_id": "example",
                 "frames": [{"timestamp_ns": 0, **_EXAMPLE_FRAME}, {"timestamp_ns": 100_000_000, **_EXAMPLE_FRAME}]}

def _nullable_optional(obj: dict) -> dict:
    """The JSON decoder treats ``null`` as absent for every optional field: say so."""
    req = set(obj.get("required", ()))
    props = {k: (v if k in req else {"anyOf": [v, {"type": "null"}]}) for k, v in obj["properties"].items()}
    return {**obj, "properties": props}


JSON_FRAME = _nullable_optional(JSON_FRAME)

JSON_SCENE = {
    "type": "object",
    "required": ["frames"],
    "example": SCENE_EXAMPLE,
    "description": "a small scene as JSON (bodies up to HIMO_MAX_JSON_BYTES); large scenes: HDF5 or arrays",
    "properties": {
        "sensor_hz": {"type": "number", "minimum": 1, "maximum": 100},
        "sensor_period_s": {"type": "number", "minimum": 0.01, "maximum": 1.0},
        "scene_id": {"type": ["string", "integer"], "maxLength": 256},
        "frames": {"type": "array", "minItems": 2, "items": JSON_FRAME},
    },
}
JSON_SCENE = _nullable_optional(JSON_SCENE)

SOURCE_JOB = {
    "type": "object",
    "required": ["source"],
    "additionalProperties": False,
    "description": "server-side scenes under HIMO_DATA_ROOTS: a file or a directory of scenes",
    "properties": {
        "source": {"type": "string", "minLength": 1, "maxLength": 4096, "example": "/data/logs/x.h5"},
        "estimator": {"type": "string", "enum": list(REGISTRY)},
        "sensor_hz": {"type": "number", "minimum": 1, "maximum": 100},
        "eval_preset": {"type": "string", "enum": list(PRESETS)},
        "response_encoding": {"type": "string", "enum": list(wire.CONTENT_TYPES),
                              "description": "task=autolabel: HDF5 only"},
        "task": {"type": "string", "enum": list(TASK_NAMES), "default": "undistort",
                 "description": "undistort, or autolabel (DUFOMap + cluster + NND labels; result: the "
                                "labelled scene as HDF5). estimator and eval_preset are for undistort"},
        "preset": {"type": "string", "enum": list(AUTOLABEL_PRESET_NAMES),
                   "description": "task=autolabel: dataset preset (default: chosen for the scene)"},
        "label_fn": {"type": "string", "enum": list(AUTOLABEL_LABEL_FNS),
                     "description": "task=autolabel: label function (default: the preset's)"},
        "options": {"type": "object", "description": "estimator options, e.g. {\"voxel_m\": 0.5} "
                                                     "(GET /v1/estimators; `himo options NAME`)"},
        "poses": {"type": "string", "minLength": 1, "maxLength": 4096, "example": "/data/ouster/run_poses.txt",
                  "description": "a raw Ouster source (.pcap/.osf): its poses, KITTI / TUM / CSV, under "
                                 "HIMO_DATA_ROOTS (default: <stem>_poses_kitti.txt beside it; none: the "
                                 "sensor is taken as static and the result says so)"},
        "meta": {"type": "string", "minLength": 1, "maxLength": 4096, "example": "/data/ouster/run.json",
                 "description": "a .pcap source: its sensor metadata JSON, under HIMO_DATA_ROOTS "
                                "(default: <stem>.json beside it)"},
    },
}

_BINARY = {"schema": {"type": "string", "format": "binary"}}


def scene_body(with_source: bool) -> dict:
    json_schema = {"oneOf": [JSON_SCENE, SOURCE_JOB]} if with_source else JSON_SCENE
    return {"requestBody": {"required": True, "description": "a scene (see himo_lib.io.wire for the encodings)",
                            "content": {wire.HDF5: _BINARY, wire.ARRAYS: _BINARY,
                                        wire.JSON: {"schema": json_schema}}}}


RESULT = {"description": "the result, in the Accept encoding (default: the request's); for task=autolabel "
                         "the labelled scene (HDF5: the scene plus per-frame dufo, cluster, dufocluster, nnd "
                         "and label datasets)",
          "content": {wire.HDF5: _BINARY, wire.ARRAYS: _BINARY, wire.JSON: {"schema": {"type": "object"}}}}

JOB = {"type": "object", "required": ["id", "state"],
       "properties": {"id": {"type": "string"}, "task": {"type": "string", "enum": list(TASK_NAMES)},
                      "state": {"type": "string",
                                                           "enum": ["queued", "running", "succeeded", "failed",
                                                                    "cancelled"]}}}


def job_response(description: str, links: bool = False) -> dict:
    out = {"description": description, "content": {"application/json": {"schema": JOB}}}
    if links:  # for clients (and the stateful fuzzer): what to call with the returned id
        out["links"] = {op: {"operationId": op_id, "parameters": {"job_id": "$response.body#/id"}}
                        for op, op_id in (("GetJob", "get_job"), ("GetResult", "get_result"),
                                          ("CancelJob", "cancel_job"))}
    return out
