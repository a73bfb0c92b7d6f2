"""The job record: pipelines, stages, the Redis hash's field names and typed views over them.

A job is one Redis hash (:mod:`services.store`, ``himo:job:{id}``; the in-memory store mirrors it),
each field a JSON value. This module is the only place the field names are spelled
(:class:`Fields`); the engine (:mod:`services.jobs.stages`), the store, the REST API and the
public view (:func:`job_view`) read them through it. Nothing here imports Celery, Redis or the
store.

Record fields: ``id, kind (sync|batch), state (queued|running|succeeded|failed|cancelled), stage,
params, items [{name, source, digest, frames, points}], created_at, started_at, finished_at,
error {code, field, problem, fix}, fingerprint, worker``; counters ``items_done``,
``items_failed``; per item i (:class:`Fields`): progress, size, result, report, done, error,
autolabel info; per item and stage: timing, attempts, stage done, lease token.
"""

from __future__ import annotations

import hashlib
import json
import time
import uuid
from dataclasses import dataclass
from typing import Any, Mapping, Optional, TypedDict

from himo_lib import __version__ as LIB_VERSION
from himo_lib.errors import ConfigError, InputError

from ..config import QUEUE_AUTOLABEL, QUEUE_CPU, QUEUE_FLOW

TASK_UNDISTORT, TASK_AUTOLABEL = "undistort", "autolabel"
#: how a job was submitted (its public ``kind``): POST /v1/undistort (answered in the request when
#: it finishes in time), one uploaded scene to POST /v1/jobs, or server-side paths (``source``)
KIND_SYNC, KIND_UPLOAD, KIND_BATCH = "sync", "upload", "batch"
KINDS = (KIND_SYNC, KIND_UPLOAD, KIND_BATCH)
TASKS = (TASK_UNDISTORT, TASK_AUTOLABEL)
STAGES = ("ground", "flow", "compensate", "metrics")  # the undistort pipeline
TASK_STAGES = {TASK_UNDISTORT: STAGES, TASK_AUTOLABEL: ("autolabel",)}
ALL_STAGES = STAGES + TASK_STAGES[TASK_AUTOLABEL]
STAGE_QUEUE = {"ground": QUEUE_CPU, "flow": QUEUE_FLOW, "compensate": QUEUE_CPU, "metrics": QUEUE_CPU,
               "autolabel": QUEUE_AUTOLABEL}
NEXT_STAGE = {"ground": "flow", "flow": "compensate", "compensate": "metrics", "metrics": None,
              "autolabel": None}
CODE_VERSION = f"himo-{LIB_VERSION}"


class Fields:
    """The job hash's field names (the only place they are spelled)."""

    ITEMS_DONE = "items_done"
    ITEMS_FAILED = "items_failed"

    @staticmethod
    def progress(i: int) -> str:
        """{stage, frames_done, frames_total} of the stage running on item i."""
        return f"item_progress:{i}"

    @staticmethod
    def size(i: int) -> str:
        """{frames, points} of a server-side input, once read."""
        return f"item_size:{i}"

    @staticmethod
    def result(i: int) -> str:
        """{key, content_type, bytes} of the item's result blob."""
        return f"item_result:{i}"

    @staticmethod
    def report(i: int) -> str:
        """{before, after} CDE/MPE reports (scenes with ground truth)."""
        return f"item_report:{i}"

    @staticmethod
    def done(i: int) -> str:
        """Completion time (set once: HSETNX)."""
        return f"item_done:{i}"

    @staticmethod
    def error(i: int) -> str:
        return f"item_error:{i}"

    @staticmethod
    def autolabel(i: int) -> str:
        """{preset, label_fn, timings_s} of an autolabel item."""
        return f"item_autolabel:{i}"

    @staticmethod
    def timing(i: int, stage: str) -> str:
        return f"item_timing:{i}:{stage}"

    @staticmethod
    def attempts(i: int, stage: str) -> str:
        """Executions of the stage (the lease counts them; dead-letter after max_attempts)."""
        return f"attempts:{i}:{stage}"

    @staticmethod
    def stage_done(i: int, stage: str) -> str:
        return f"stage_done:{i}:{stage}"

    @staticmethod
    def lease_token(i: int, stage: str) -> str:
        """The in-memory store's lease (Redis keeps leases in their own keys)."""
        return f"lease_token:{i}:{stage}"


class StageContext(TypedDict, total=False):
    """What one stage hands the next (a Celery task argument: JSON). Blob keys, never arrays."""

    job_id: str
    item: int
    ground: str  #: key of the ground masks
    flow: str  #: key of the flow arrays
    compensate: str  #: key of the compensated points
    result: str  #: key of the encoded result
    reuse: bool  #: the result exists (the same request before): later stages look it up only
    flow_per_frame_s: list  #: seconds per frame of the flow stage


@dataclass(frozen=True)
class ItemView:
    """Typed read access to item ``i`` of a job record (a dict as the store returns it)."""

    job: Mapping[str, Any]
    i: int

    def _get(self, name: str) -> Any:
        return self.job.get(name)

    @property
    def spec(self) -> dict:
        return self.job["items"][self.i]

    @property
    def progress(self) -> dict:
        return self._get(Fields.progress(self.i)) or {}

    @property
    def size(self) -> Optional[dict]:
        return self._get(Fields.size(self.i))

    @property
    def result(self) -> Optional[dict]:
        return self._get(Fields.result(self.i))

    @property
    def report(self) -> Optional[dict]:
        return self._get(Fields.report(self.i))

    @property
    def done(self) -> bool:
        return bool(self._get(Fields.done(self.i)))

    @property
    def error(self) -> Optional[dict]:
        return self._get(Fields.error(self.i))

    @property
    def autolabel(self) -> Optional[dict]:
        return self._get(Fields.autolabel(self.i))

    def timings(self) -> dict[str, float]:
        return {s: self.job[Fields.timing(self.i, s)] for s in ALL_STAGES if Fields.timing(self.i, s) in self.job}

    def attempts(self) -> dict[str, int]:
        return {s: int(self.job[Fields.attempts(self.i, s)]) for s in ALL_STAGES
                if Fields.attempts(self.i, s) in self.job}

    def started(self, stage: str) -> bool:
        """Whether some execution of ``stage`` began (counted) or finished."""
        return Fields.attempts(self.i, stage) in self.job or Fields.stage_done(self.i, stage) in self.job


def task_of(job: dict) -> str:
    """The job's pipeline (``undistort`` for records without ``params.task``: jobs from before it)."""
    return (job.get("params") or {}).get("task") or TASK_UNDISTORT


def first_stage(job: dict) -> str:
    return TASK_STAGES[task_of(job)][0]


def digest(*parts: Any) -> str:
    h = hashlib.sha256()
    for p in parts:
        h.update(p if isinstance(p, (bytes, bytearray, memoryview)) else json.dumps(p, sort_keys=True).encode())
        h.update(b"\0")
    return h.hexdigest()


def new_job(*, kind: str, items: list[dict], params: dict, fingerprint: str) -> dict:
    now = time.time()
    return {"id": uuid.uuid4().hex, "kind": kind, "state": "queued", "stage": "queued", "params": params,
            "items": items, "created_at": now, "started_at": None, "finished_at": None, "error": None,
            "fingerprint": fingerprint, Fields.ITEMS_DONE: 0}


def error_of(exc: BaseException) -> dict:
    if isinstance(exc, InputError):
        return {"code": "invalid_input", "field": exc.field, "problem": exc.problem, "fix": exc.fix}
    if isinstance(exc, ConfigError):
        return {"code": "invalid_config", "field": "params", "problem": str(exc), "fix": ""}
    return {"code": "internal", "field": None, "problem": f"{type(exc).__name__}: {exc}", "fix": ""}


def job_view(job: dict, base_url: str = "") -> dict:
    """The public JSON of a job (GET /v1/jobs/{id})."""
    items = []
    frames_total = frames_done = 0
    for i, it in enumerate(job["items"]):
        iv = ItemView(job, i)
        prog, res, size = iv.progress, iv.result, iv.size or {}
        n = int(it.get("frames") or size.get("frames") or prog.get("frames_total") or 0)
        done = n if iv.done else int(prog.get("frames_done") or 0)
        frames_total += n
        frames_done += done
        entry = {"index": i, "name": it["name"], "frames": n or None, "points": it.get("points") or size.get("points"),
                 "done": iv.done, "timings_s": iv.timings(), "attempts": iv.attempts(),
                 "result_url": (f"{base_url}/v1/jobs/{job['id']}/result?item={i}" if res else None)}
        if iv.error:
            entry["error"] = iv.error
        rep = iv.report
        if rep:
            entry["metrics"] = {"before": rep["before"]["reference"], "after": rep["after"]["reference"]}
        al = iv.autolabel
        if al:
            t = al.get("timings_s") or {}
            per_frame = [float(x) for x in t.get("per_frame") or []]
            entry["autolabel"] = {"preset": al.get("preset"), "label_fn": al.get("label_fn"), "timings_s": t,
                                  "per_frame_mean_s": (sum(per_frame) / len(per_frame)) if per_frame else None}
        items.append(entry)
    started, finished = job.get("started_at"), job.get("finished_at")
    timings = {"queued_s": (started - job["created_at"]) if started else None,
               "running_s": (finished - started) if (started and finished) else None}
    return {"id": job["id"], "kind": job["kind"], "task": task_of(job), "state": job["state"],
            "stage": job.get("stage"),
            "progress": {"items_done": int(job.get(Fields.ITEMS_DONE) or 0), "items_total": len(job["items"]),
                         "items_failed": int(job.get(Fields.ITEMS_FAILED) or 0),
                         "frames_done": frames_done, "frames_total": frames_total,
                         "fraction": (frames_done / frames_total) if frames_total else None},
            "params": job["params"], "timings": timings, "error": job.get("error"),
            "worker": job.get("worker"),
            "created_at": job["created_at"], "started_at": started, "finished_at": finished,
            "items": items, "url": f"{base_url}/v1/jobs/{job['id']}"}

