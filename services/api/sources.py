"""What the routes share besides the routes themselves: reading a request into a job and a job back
into a response.

* parameters: the query-parameter types (:data:`EstimatorName`, ...), :func:`job_params` and
  :func:`autolabel_params` (422 naming the field), :func:`request_encoding` (415) and
  :func:`response_encoding` (``Accept``), :func:`idempotency_key`;
* admission: :func:`shed_if_full` (503 when the queue is full), :func:`require_consumers` (503 for
  autolabel without its workers), :func:`create_job` (per-tenant concurrency, idempotency,
  dispatch);
* sources: :func:`accept_upload` (a scene in the body: decoded in the sandbox, stored as a blob)
  and :func:`submit_path` / :func:`path_items` (JSON ``{"source": path}``: files or a directory of
  scenes under ``HIMO_DATA_ROOTS``, symbolic links resolved and kept inside them);
* responses: :func:`accepted` (202/200 + ``Location``) and :func:`result_response` (the result of
  one item, or the problem of a failed, cancelled or unfinished job);
* the ``Content-Disposition`` helpers :func:`content_disposition` and :func:`content_disposition_token`.
"""

from __future__ import annotations

import asyncio
import hashlib
import logging
import math
import os
import time
from pathlib import Path
from typing import Any, Literal, Optional

from fastapi import Request
from fastapi.responses import JSONResponse, Response
from starlette.concurrency import run_in_threadpool

from himo_lib.io import wire
from himo_lib.errors import ConfigError, HimoError, InputError
from himo_lib.estimators import REGISTRY
from himo_lib.estimators.options import parse_options
from himo_lib.metrics import PRESETS

from ..config import QUEUE_AUTOLABEL, Settings
from ..decode import DecodeFailure
from ..jobs.model import (KIND_BATCH, TASK_AUTOLABEL, TASK_UNDISTORT, TASKS, ItemView, digest, job_view, new_job,
                          task_of)
from ..store import TERMINAL, BlobBudgetExceeded, IdempotencyConflict
from .deps import ANONYMOUS, Dispatcher, Services, owner
from .metrics import ApiMetrics
from .problems import Problem
from .responses import BlobResponse
from .schema import AUTOLABEL_LABEL_FNS, AUTOLABEL_PRESET_NAMES

log = logging.getLogger("himo.api")

EstimatorName = Literal[tuple(REGISTRY)]  # type: ignore[valid-type]  # unknown names: 422 before any work
PresetName = Literal[tuple(PRESETS)]  # type: ignore[valid-type]
TaskName = Literal[tuple(TASKS)]  # type: ignore[valid-type]
AutoLabelPresetName = Literal[tuple(AUTOLABEL_PRESET_NAMES)]  # type: ignore[valid-type]
LabelFnName = Literal[tuple(AUTOLABEL_LABEL_FNS)]  # type: ignore[valid-type]


# ---------------------------------------------------------------------- headers
def content_disposition(filename: str) -> str:
    """``attachment`` with an ASCII-safe ``filename`` and the exact name as RFC 5987 ``filename*``:
    a quote, backslash, control or non-Latin-1 character in a scene name can neither break the
    header nor inject a second parameter."""
    from urllib.parse import quote

    safe = "".join(c if (c.isascii() and (c.isalnum() or c in "._-+")) else "_" for c in filename)[:150] or "result"
    return f"attachment; filename=\"{safe}\"; filename*=UTF-8''{quote(filename[:200], safe='')}"


def content_disposition_token(value: str) -> str:
    """A header-safe token (ASCII letters, digits and ``._-+``) of a short library-given name."""
    return "".join(c if (c.isascii() and (c.isalnum() or c in "._-+")) else "_" for c in value)[:64]


def base_url(request: Request) -> str:
    """The request's base URL without the trailing slash (for the job view's links)."""
    return str(request.base_url).rstrip("/")


# ---------------------------------------------------------------------- parameters
#: the ``option`` query parameter of the undistortion routes
OPTION_HELP = ("an estimator option KEY=VALUE, typed and checked against the estimator's configuration "
               "(repeatable, e.g. option=voxel_m=0.5&option=axis_sweep=false; `himo options ESTIMATOR` lists them)")


def job_params(settings: Settings, estimator: Optional[str], sensor_hz: Optional[float],
               eval_preset: Optional[str], response_encoding: str, metrics: bool = True,
               options: Any = None, options_field: str = "option") -> dict:
    """The parameters of an undistortion job; 422 naming the field for an unknown name.

    ``options``: the estimator's options, ``key=value`` texts (the ``option`` query parameter) or a
    JSON object (the ``options`` field of a path job), typed and checked against the estimator's
    configuration (:func:`himo_lib.estimators.options.parse_options`)."""
    for name, v in (("estimator", estimator), ("eval_preset", eval_preset)):
        if v is not None and not isinstance(v, str):
            raise Problem(422, "Invalid parameter", f"{name} must be a string, got {type(v).__name__}",
                          field=name, fix=f"send one name, e.g. \"{name}\": \"{settings.estimator if name == 'estimator' else 'av2'}\"",
                          code="invalid_parameter")
    est = estimator or settings.estimator
    if est not in REGISTRY:
        raise Problem(422, "Invalid parameter", f"unknown estimator '{est}'", field="estimator",
                      fix=f"use one of {', '.join(REGISTRY)}", code="invalid_parameter")
    if eval_preset is not None and eval_preset not in PRESETS:
        raise Problem(422, "Invalid parameter", f"unknown eval_preset '{eval_preset}'", field="eval_preset",
                      fix=f"use one of {', '.join(PRESETS)}", code="invalid_parameter")
    field = options_field
    if options is not None and not isinstance(options, (dict, list, tuple)):
        raise Problem(422, "Invalid parameter", f"options must be an object of estimator options, got "
                      f"{type(options).__name__}", field=field, fix='e.g. "options": {"voxel_m": 0.5}',
                      code="invalid_parameter")
    try:
        opts = parse_options(est, options)
    except ConfigError as exc:
        raise Problem(422, "Invalid parameter", str(exc), field=field,
                      fix=f"GET /v1/estimators lists the estimators; `himo options {est}` their options",
                      code="invalid_parameter") from None
    _check_request_options(settings, est, opts, field)
    opts = {**settings.default_options(est), **opts}  # the operator's defaults, the request's own win
    out = {"estimator": est, "sensor_period_s": (1.0 / sensor_hz) if sensor_hz else None,
           "eval_preset": eval_preset, "response_encoding": response_encoding, "metrics": bool(metrics)}
    if opts:  # only when given: the content-addressed keys of option-less jobs stay what they were
        out["estimator_options"] = opts
    return out


def _check_request_options(settings: Settings, est: str, opts: dict, field: str) -> None:
    """422 for options a client may not choose (:func:`services.models.check_request_options`);
    whether the scene is an HDF5 file (what ``file`` needs) is checked where the input is known
    (:func:`require_scene_file`)."""
    from ..models import OptionRefused, check_request_options

    try:
        check_request_options(settings, est, opts, scene_file=True)
    except OptionRefused as exc:
        raise Problem(422, "Invalid parameter", exc.problem, field=field if exc.key else "estimator",
                      fix=exc.fix, code="invalid_parameter") from None


def require_scene_file(params: dict, hdf5: bool) -> None:
    """422 for estimator ``file`` on an input that is not an HDF5 scene file (the flow datasets it
    reads live in that file: a JSON or arrays upload, an AV2 log or a raw recording has none)."""
    if params.get("estimator") == "file" and not hdf5:
        raise Problem(422, "Invalid parameter", "estimator 'file' reads each frame's flow dataset from the HDF5 "
                      "scene file, and this input is not one", field="estimator",
                      fix="send the scene as application/x-hdf5 (or a .h5 source) with the flow datasets in it",
                      code="invalid_parameter")


def autolabel_params(preset: Any, label_fn: Any, sensor_hz: Optional[float], unused: dict) -> dict:
    """The parameters of an autolabel job; 422 naming the field for an unknown preset or label
    function, or for an undistortion parameter sent with it (it would be silently ignored)."""
    for name, v in unused.items():
        if v is not None:
            raise Problem(422, "Invalid parameter", f"{name} does not apply to task=autolabel", field=name,
                          fix=f"leave {name} out: it is a parameter of task=undistort", code="invalid_parameter")
    for name, v, allowed in (("preset", preset, AUTOLABEL_PRESET_NAMES), ("label_fn", label_fn, AUTOLABEL_LABEL_FNS)):
        if v is not None and (not isinstance(v, str) or v not in allowed):
            raise Problem(422, "Invalid parameter", f"unknown {name} {v!r}", field=name,
                          fix=f"use one of {', '.join(allowed)}, or leave it out for the default",
                          code="invalid_parameter")
    return {"task": TASK_AUTOLABEL, "preset": preset, "label_fn": label_fn,
            "sensor_period_s": (1.0 / sensor_hz) if sensor_hz else None, "response_encoding": wire.HDF5}


def autolabel_only(**given: Any) -> None:
    """422 for an autolabel parameter on an undistortion job."""
    for name, v in given.items():
        if v is not None:
            raise Problem(422, "Invalid parameter", f"{name} applies to task=autolabel only", field=name,
                          fix="add task=autolabel, or leave it out", code="invalid_parameter")


def request_encoding(request: Request) -> str:
    """The scene encoding of the body (``Content-Type``); 415 for another media type."""
    try:
        return wire.encoding_for(request.headers.get("content-type"))
    except InputError as exc:
        raise Problem(415, "Unsupported media type", exc.problem, field="Content-Type", fix=exc.fix) from exc


def response_encoding(request: Request, default: str) -> str:
    """The first scene encoding the ``Accept`` header names, else ``default``."""
    for part in request.headers.get("accept", "").split(","):
        ct = part.split(";")[0].strip().lower()
        if ct in wire.CONTENT_TYPES:
            return ct
    return default


def idempotency_key(request: Request) -> Optional[str]:
    """The ``Idempotency-Key`` header (1-200 printable ASCII characters, else 422), or None."""
    idem = request.headers.get("idempotency-key")
    if idem is None:
        return None
    if not (1 <= len(idem) <= 200) or not all(33 <= ord(c) < 127 for c in idem):
        raise Problem(422, "Invalid parameter", "Idempotency-Key must be 1-200 printable ASCII characters",
                      field="Idempotency-Key", fix="use a UUID", code="invalid_parameter")
    return idem


# ---------------------------------------------------------------------- admission
def require_consumers(dispatcher: Dispatcher, metrics: ApiMetrics, task: str) -> None:
    """503 + Retry-After for an autolabel job while no worker consumes its queue (it would
    wait, queued, until one does); the undistort queues are covered by /readyz."""
    if task != TASK_AUTOLABEL:
        return
    if dispatcher.consumers(QUEUE_AUTOLABEL) == 0:
        metrics.shed.labels("no_workers").inc()
        raise Problem(503, "Service unavailable", f"no worker consumes the queue {QUEUE_AUTOLABEL}",
                      fix=f"retry later; operators: run a worker with --queues {QUEUE_AUTOLABEL} "
                          "(alone or with himo.cpu,himo.flow)", code="no_workers", headers={"Retry-After": "30"})


def shed_if_full(settings: Settings, dispatcher: Dispatcher, metrics: ApiMetrics) -> None:
    """503 + Retry-After while ``HIMO_MAX_QUEUED`` jobs are waiting."""
    depth = sum(dispatcher.queue_depth().values())
    if depth >= settings.max_queued:
        metrics.shed.labels("queue").inc()
        raise Problem(503, "Service unavailable", f"{depth} jobs are waiting (limit {settings.max_queued})",
                      fix="retry after the Retry-After delay", code="queue_full", headers={"Retry-After": "10"})


def _check_active(svc: Services, tenant: str) -> None:
    """Per-tenant concurrency: jobs queued or running (429 beyond ``max_active_per_key``)."""
    limit = svc.settings.max_active_per_key
    if limit <= 0:
        return
    mine = svc.active.setdefault(tenant, set())
    if len(mine) >= limit:
        for jid in list(mine):
            if svc.store.job_state(jid) in (None, *TERMINAL):
                mine.discard(jid)
    if len(mine) >= limit:
        svc.metrics.shed.labels("tenant_concurrency").inc()
        raise Problem(429, "Too many requests", f"this API key has {len(mine)} jobs queued or running "
                      f"(limit {limit})", field="X-API-Key", fix="wait for a job to finish, then retry",
                      code="too_many_jobs", headers={"Retry-After": "5"})


def create_job(svc: Services, kind: str, items: list[dict], params: dict, fingerprint: str, idem: Optional[str],
               tenant: str = ANONYMOUS) -> tuple[dict, bool]:
    """Record and dispatch a job (blocking: call it in the thread pool); ``(job, created)``, the
    earlier job for a replayed ``Idempotency-Key`` (409 for a different request)."""
    store, disp, settings = svc.store, svc.dispatcher, svc.settings
    _check_active(svc, tenant)
    job = new_job(kind=kind, items=items, params=params, fingerprint=fingerprint)
    job["owner"] = tenant
    try:  # idempotency keys are scoped by tenant: B reusing A's key gets its own job
        job, created = store.create_job(job, settings.result_ttl_s,
                                        (f"{tenant}:{idem}", fingerprint) if idem else None,
                                        blob_limit=settings.max_blob_bytes_per_job,
                                        blob_ttl_s=settings.blob_ttl_s)
    except IdempotencyConflict as exc:
        raise Problem(409, "Conflict", "this Idempotency-Key was already used for a different request",
                      field="Idempotency-Key", fix="use a new key for a new request") from exc
    except BlobBudgetExceeded as exc:
        raise Problem(413, "Payload too large", str(exc), field="body",
                      fix="send fewer frames per job (HIMO_MAX_BLOB_BYTES_PER_JOB)") from exc
    if created and settings.max_active_per_key > 0:
        svc.active.setdefault(tenant, set()).add(job["id"])
    if created or (job["state"] == "queued" and not job.get("dispatched")
                   and time.time() - float(job.get("created_at") or 0) > 2.0):
        # a replay of a request whose job was recorded but never dispatched (its first answer
        # was a 503) dispatches it now; a duplicate dispatch is harmless (stage leases, outputs
        # by key), a lost one is not
        try:
            disp.submit(job)
        except Exception:
            if created:
                try:
                    store.delete_job(job["id"])  # not accepted: the client gets 503 and retries
                except Exception:  # store down: the record stays undispatched; a retry dispatches it
                    log.warning("job %s recorded but not dispatched (store unreachable)", job["id"])
            raise
        try:
            store.update_job(job["id"], dispatched=True)
        except Exception:  # dispatched: the record's flag is only an optimisation for replays
            log.warning("job %s dispatched; could not mark it", job["id"])
    return job, created


# ---------------------------------------------------------------------- sources
async def _discard_staged(svc: Services, staged: "asyncio.Future[str]") -> None:
    """Drop a rejected upload's staged bytes (best effort: they expire anyway)."""
    try:
        token = await staged
        await run_in_threadpool(svc.store.discard_blob, token)
    except (Exception, asyncio.CancelledError):  # the store failed or the request was cancelled: the TTL removes them
        pass


def _sha256(body: bytes) -> str:
    return hashlib.sha256(body).hexdigest()


async def accept_upload(request: Request, svc: Services, kind: str, params: dict, body: bytes,
                        enc: str) -> tuple[dict, bool]:
    """A scene in the request body: size-checked, decoded in the sandbox (422 for bad input), stored
    as a blob and submitted as a one-item job; ``(job, created)``."""
    settings, m = svc.settings, svc.metrics
    require_scene_file(params, enc == wire.HDF5)
    route = request.scope.get("route")
    m.payload.labels(getattr(route, "path", "?"), enc).observe(len(body))
    if enc == wire.JSON and len(body) > settings.max_json_bytes:
        m.validation.labels("too_large").inc()
        raise Problem(413, "Payload too large", f"JSON bodies are limited to {settings.max_json_bytes} bytes",
                      field="body", fix=f"send {wire.ARRAYS} or {wire.HDF5} for large scenes")
    period = params["sensor_period_s"]
    # the content key is hashed on another thread while the sandbox decodes (hashlib lets go of the
    # GIL: ~35 ms of a 30 MB upload off the request's path, measured)
    hashed = asyncio.ensure_future(run_in_threadpool(_sha256, body))
    # the bytes go to the store while the sandbox decodes them (the store's durable write and the
    # child's decode overlap: ~0.15 s less for a 30 MB scene on Redis with appendfsync always,
    # measured), to a staging key that becomes the blob only once the upload is accepted; a
    # rejected one is discarded (a request cancelled meanwhile leaves it to its TTL, ≤ 15 min)
    staged = asyncio.ensure_future(run_in_threadpool(svc.store.stage_blob, body, min(settings.blob_ttl_s, 900)))
    accepted_blob = False
    try:
        try:
            located = getattr(svc.decoder, "decode_located", None)
            if located is not None:
                scene, layout = await run_in_threadpool(located, body, enc, sensor_period_s=period)
            else:
                scene, layout = await run_in_threadpool(svc.decoder.decode, body, enc, sensor_period_s=period), None
        except (HimoError, Problem):
            raise
        except Exception as exc:  # an unknown decoder failure is still the input's: 422, counted, logged
            log.exception("decoding a %s upload failed unexpectedly", enc)
            raise DecodeFailure("internal", f"the body could not be decoded as {enc} ({type(exc).__name__})",
                                "check the file; the server logged the details") from exc
        if params.get("task") == TASK_AUTOLABEL:
            scene.require_frames(2, "autolabelling (DUFOMap and NND compare sweeps)")
        else:
            scene.require_frames(2, "scene-flow-based undistortion")
        await run_in_threadpool(shed_if_full, settings, svc.dispatcher, m)
        await run_in_threadpool(require_consumers, svc.dispatcher, m, params.get("task") or TASK_UNDISTORT)
        key = await hashed
        name = str(request.query_params.get("name") or scene.scene_id)[:200]
        source = {"blob": key, "encoding": enc}
        if layout is not None:  # where the sandbox found the datasets: a worker rebuilds the scene without libhdf5
            source["layout"] = layout
        item = {"name": name, "source": source, "frames": len(scene),
                "points": int(sum(f.num_points for f in scene.frames)), "digest": digest(key, period, name)}
        token = await staged  # a store error (down, full) surfaces here, as the plain write's did
        await run_in_threadpool(svc.store.commit_blob, token, key, settings.blob_ttl_s)
        accepted_blob = True
    finally:
        if not accepted_blob:
            await _discard_staged(svc, staged)
    env = getattr(svc.dispatcher, "env", None)
    if env is not None:  # embedded: hand the validated scene to the in-process stages
        env.remember(item["digest"], scene)
    fingerprint = digest(key, params)
    return await run_in_threadpool(create_job, svc, kind, [item], params, fingerprint, idempotency_key(request),
                                   owner(request))


async def submit_path(request: Request, svc: Services, doc: dict) -> JSONResponse:
    """POST /v1/jobs with JSON ``{"source": path, ...}``: the fields checked (422 naming the one at
    fault), the scenes listed by :func:`path_items`, the job created; 202 (200 for a replay)."""
    allowed = {"source", "estimator", "sensor_hz", "eval_preset", "response_encoding", "task", "preset",
               "label_fn", "options", "poses", "meta"}
    extra = set(doc) - allowed
    if extra:
        raise Problem(422, "Invalid parameter", f"unknown field(s) {sorted(extra)}", field=sorted(extra)[0],
                      fix=f"allowed fields: {sorted(allowed)}")
    hz = doc.get("sensor_hz")
    if hz is not None and (not isinstance(hz, (int, float)) or isinstance(hz, bool) or not 1 <= hz <= 100):
        raise Problem(422, "Invalid parameter", f"sensor_hz must be a number in [1, 100], got {hz!r}",
                      field="sensor_hz", fix="give the LiDAR rate in Hz, e.g. 10")
    task = TASK_UNDISTORT if doc.get("task") is None else doc["task"]  # null = absent, as for every field
    if not isinstance(task, str) or task not in TASKS:
        raise Problem(422, "Invalid parameter", f"unknown task {task!r}", field="task",
                      fix=f"use one of {', '.join(TASKS)}")
    renc = doc.get("response_encoding") or wire.HDF5
    if not isinstance(renc, str) or renc not in wire.CONTENT_TYPES:
        raise Problem(422, "Invalid parameter", f"unknown response_encoding {renc!r}", field="response_encoding",
                      fix=f"use one of {', '.join(wire.CONTENT_TYPES)}")
    if task == TASK_AUTOLABEL:
        if renc != wire.HDF5:
            raise Problem(422, "Invalid parameter", "task=autolabel results are HDF5 only",
                          field="response_encoding", fix=f"leave it out, or send {wire.HDF5}")
        params = autolabel_params(doc.get("preset"), doc.get("label_fn"), hz,
                                  {"estimator": doc.get("estimator"), "eval_preset": doc.get("eval_preset"),
                                   "options": doc.get("options")})
    else:
        autolabel_only(preset=doc.get("preset"), label_fn=doc.get("label_fn"))
        params = job_params(svc.settings, doc.get("estimator"), hz, doc.get("eval_preset"), renc,
                            options=doc.get("options"), options_field="options")
    items = await run_in_threadpool(path_items, svc.settings, doc.get("source"), params["sensor_period_s"],
                                    doc.get("poses"), doc.get("meta"))
    require_scene_file(params, all(Path(it["source"]["path"]).suffix.lower() in (".h5", ".hdf5") for it in items))
    await run_in_threadpool(shed_if_full, svc.settings, svc.dispatcher, svc.metrics)
    await run_in_threadpool(require_consumers, svc.dispatcher, svc.metrics, task)
    fingerprint = digest([it["digest"] for it in items], params)
    job, created = await run_in_threadpool(create_job, svc, KIND_BATCH, items, params, fingerprint,
                                           idempotency_key(request), owner(request))
    return accepted(request, job, created)


def _plain_path(value: Any, field: str) -> Path:
    """A path or ``file://`` URI given in field ``field``, or 422 naming the field."""
    if not isinstance(value, str) or not value:
        raise Problem(422, "Invalid parameter", f"{field} must be a path or file:// URI", field=field,
                      fix=f'send one path as a string, e.g. "{field}": "/data/logs/x.h5"')
    if "\x00" in value or len(value) > 4096 or any(len(part) > 255 for part in value.split("/")):
        raise Problem(422, "Invalid parameter", f"{field} holds a NUL byte or is too long (4096 bytes, "
                      "255 per path component)", field=field, fix="send a plain path under the data roots")
    if "://" in value and not value.startswith("file://"):
        raise Problem(422, "Invalid parameter", f"unsupported URI scheme in {value!r}", field=field,
                      fix="use a path or file:// URI under the server's HIMO_DATA_ROOTS")
    return Path(value[7:] if value.startswith("file://") else value)


def path_items(settings: Settings, source: Any, period: Optional[float], poses: Any = None,
               meta: Any = None) -> list[dict]:
    """The job items of a server-side ``source`` (a path or ``file://`` URI of a scene, or of a
    directory of scenes): 403 outside ``HIMO_DATA_ROOTS`` (symbolic links resolved first) or
    without data roots, 422 for a malformed, missing or empty source.

    ``poses`` (KITTI / TUM / CSV) and ``meta`` (sensor JSON, .pcap only) are server-side files too,
    for a ``source`` that is one raw Ouster recording (what ``himo undistort --poses/--meta`` take);
    without them the files beside each recording are used (:func:`himo_lib.io.ouster_siblings`)."""
    path = _plain_path(source, "source")
    if not settings.data_roots:
        raise Problem(403, "Forbidden", "server-side paths are disabled on this server", field="source",
                      fix="upload the scene, or ask the operator to set HIMO_DATA_ROOTS")
    roots = [Path(os.path.realpath(r)) for r in settings.data_roots]

    def inside(p: Path, given: Path = path, field: str = "source") -> Path:
        real = Path(os.path.realpath(p))  # symlinks resolved, then checked: an escaping link is refused
        if not any(real == r or r in real.parents for r in roots):
            raise Problem(403, "Forbidden", f"{given if p == given else p} resolves outside the allowed "
                          "data roots", field=field, fix=f"use a path under {', '.join(settings.data_roots)} "
                          "(symbolic links must stay inside them)")
        return real

    real = inside(path)
    if not real.exists():
        raise Problem(422, "Invalid input", f"{source} does not exist", field="source")
    from himo_lib.io import scene_kind

    def is_scene(p: Path) -> bool:
        if p.is_dir():
            return (p / "sensors" / "lidar").is_dir()
        return p.suffix.lower() in (".h5", ".hdf5", ".pcap", ".osf")

    if real.is_dir() and not (real / "sensors" / "lidar").is_dir():
        paths = sorted(inside(p) for p in real.iterdir() if is_scene(p))
        if not paths:
            raise Problem(422, "Invalid input", f"{source} holds no scenes (.h5, AV2 logs, .pcap/.osf)",
                          field="source")
        if len(paths) > 10000:
            raise Problem(422, "Invalid input", f"{len(paths)} scenes in one job (limit 10000)", field="source",
                          fix="split the directory")
    else:
        scene_kind(real)
        paths = [real]
    extra = {}
    for field, value in (("poses", poses), ("meta", meta)):
        if value is None:
            continue
        if len(paths) != 1 or scene_kind(paths[0]) != "ouster":
            raise Problem(422, "Invalid parameter", f"{field} is for one raw Ouster recording (.pcap/.osf), "
                          f"and source is {'a directory' if len(paths) != 1 else 'a ' + scene_kind(paths[0]) + ' input'}",
                          field=field, fix=f"drop {field} (AV2 logs and h5 scenes carry their own poses), or name one "
                          "recording as source; in a directory, put <stem>_poses_kitti.txt and <stem>.json beside each")
        if field == "meta" and paths[0].suffix.lower() == ".osf":
            raise Problem(422, "Invalid parameter", "meta is for .pcap recordings: an .osf file carries its own "
                          "metadata", field="meta", fix="drop meta")
        given = _plain_path(value, field)
        p = inside(given, given, field)
        if not p.is_file():
            raise Problem(422, "Invalid input", f"{value} does not exist or is not a file", field=field)
        if field == "poses":
            from himo_lib.io.raw import read_poses

            try:
                read_poses(p)
            except (HimoError, ValueError, UnicodeDecodeError) as exc:
                raise Problem(422, "Invalid input", f"{value}: {exc}", field="poses",
                              fix="KITTI (12 numbers per line), TUM (t x y z qx qy qz qw) or CSV with "
                                  "timestamp_ns/timestamp_s, x, y, z, qx, qy, qz, qw") from None
        extra[field] = p
    items = []
    for p in paths:
        st = p.stat()
        src = {"path": str(p), **{k: str(v) for k, v in extra.items()}}
        stamp = [(str(v), v.stat().st_size, v.stat().st_mtime_ns) for v in extra.values()]
        items.append({"name": p.stem if p.is_file() else p.name, "source": src,
                      "frames": None, "points": None,
                      "digest": digest(str(p), st.st_size, st.st_mtime_ns, period, *stamp)})
    return items


# ---------------------------------------------------------------------- responses
def accepted(request: Request, job: dict, created: bool) -> JSONResponse:
    """The job view, 202 for a new job (200 for a replay), with ``Location`` and ``Retry-After``."""
    view = job_view(job, base_url(request))
    return JSONResponse(view, status_code=202 if created else 200,
                        headers={"Location": f"/v1/jobs/{job['id']}", "Retry-After": "1"})


async def result_response(svc: Services, job: dict, item: int, source: Optional[bytes] = None) -> Response:
    """The result of item ``item`` of ``job`` with its headers (estimator, CDE/MPE totals,
    ``Content-Disposition``); a problem for a failed (422/500), cancelled (409), unfinished (409 +
    Retry-After), missing (404) or expired (410) result. A result stored in another encoding than
    it is served in (an HDF5 result is stored in ``wire.STORED_RESULT`` form) is written now, with the input: ``source``
    when the caller holds it (the upload of this request), else the stored input."""
    if job["state"] == "failed":
        err = job.get("error") or {}
        status = 500 if err.get("code") == "internal" else 422
        raise Problem(status, "Job failed", err.get("problem", "the job failed"), field=err.get("field"),
                      fix=err.get("fix", ""), code=err.get("code", "job_failed"))
    if job["state"] == "cancelled":
        raise Problem(409, "Job cancelled", "the job was cancelled; it has no result", code="cancelled")
    iv = ItemView(job, item)
    if job["state"] != "succeeded" and not iv.result:
        raise Problem(409, "Not ready", f"the job is {job['state']} (stage {job.get('stage')})",
                      fix=f"poll GET /v1/jobs/{job['id']} until state is succeeded", code="not_ready",
                      headers={"Retry-After": "1"})
    res, err = iv.result, iv.error
    if not res and err:  # one bad scene of a batch
        raise Problem(500 if err.get("code") == "internal" else 422, "Scene failed", err.get("problem", ""),
                      field=err.get("field"), fix=err.get("fix", ""), code=err.get("code", "item_failed"))
    if not res:
        raise Problem(404, "Not found", f"item {item} has no result", field="item")
    data = await run_in_threadpool(svc.store.get_blob, res["key"])
    if data is None:
        raise Problem(410, "Gone", "the result expired", fix=f"results are kept {svc.settings.result_ttl_s} s")
    stored = res.get("stored") or res["content_type"]
    if stored != res["content_type"]:
        if source is None:
            src = job["items"][item].get("source") or {}
            source = await run_in_threadpool(svc.store.get_blob, src["blob"]) if "blob" in src else None
        if source is None:
            raise Problem(410, "Gone", "the result's input expired",
                          fix=f"results are kept {svc.settings.result_ttl_s} s; submit the scene again")
        data = await run_in_threadpool(wire.transcode_result, data, stored, res["content_type"], source=source)
    name = job["items"][item]["name"]
    if task_of(job) == TASK_AUTOLABEL:  # the labelled scene, as `himo autolabel` writes it
        al = iv.autolabel or {}
        headers = {"X-Himo-Job-Id": job["id"], "X-Himo-Task": TASK_AUTOLABEL,
                   "Content-Disposition": content_disposition(f"{name}.autolabel.h5")}
        preset = al.get("preset") or job["params"].get("preset")
        if isinstance(preset, str):
            headers["X-Himo-Autolabel-Preset"] = content_disposition_token(preset)
        return BlobResponse(data, media_type=res["content_type"], headers=headers)
    headers = {"X-Himo-Job-Id": job["id"], "X-Himo-Estimator": job["params"]["estimator"]}
    rep = iv.report
    if rep:
        tot = rep["after"]["reference"].get("Total") or {}
        for k in ("cde", "mpe"):
            if tot.get(k) is not None and math.isfinite(tot[k]):
                headers[f"X-Himo-{k.upper()}-Total"] = f"{tot[k]:.6f}"
    ext = {wire.HDF5: "h5", wire.ARRAYS: "himo", wire.JSON: "json"}[res["content_type"]]
    headers["Content-Disposition"] = content_disposition(f"{name}.result.{ext}")
    return BlobResponse(data, media_type=res["content_type"], headers=headers)
