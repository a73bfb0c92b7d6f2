"""Pipeline stages: the code that both the Celery tasks and the embedded runner execute.

A job holds one or more *items* (scenes). Each item runs four stages, passing blob keys, never
arrays (claim-check):

    ground      the input decoded and checked (the estimators fit the ground where a frame has no
                mask, as in the library: ``rigid`` uses its own fit's heights, so a mask made
                here and handed to it would change its result)
    flow        residual flow per frame with the job's estimator (t−1, t, t+1 windows)
    compensate  D = V·ΔT per point, rotation-aware where the estimator reports object motions
                (:func:`himo_lib.compensation.compensate_points`)
    metrics     CDE/MPE when the scene has ground truth, then the result in the requested encoding

Every stage output is stored under a content-addressed key (sha256 of its inputs, the parameters
and the code version), so a redelivered task finds its output and returns: execution is
at-least-once, the effect exactly-once. Item completion is recorded with HSETNX, so an item is
counted once however often its last stage runs.

The composition is the library's: for the same scene and estimator the points equal
``himo_lib.pipeline.undistort_scene`` (tests/test_service.py checks it).

A job's ``params.task`` picks its pipeline: ``undistort`` (the default; the four stages above) or
``autolabel``, one stage on its own queue (``himo.autolabel``)::

    autolabel   DUFOMap + clustering + NND labels (:func:`himo_lib.autolabel.autolabel_scene`), and
                the labelled scene as HDF5 (:func:`himo_lib.autolabel.write_labeled_scene`): the
                same file as ``himo autolabel SCENE -o OUT.h5`` (tests/service/test_service_autolabel.py)

It runs under the same lease, attempt counting and content-addressed result as the other stages,
so a redelivered or duplicate autolabel task completes the job once.

The job record and its field names: :mod:`services.jobs.model`. This module imports nothing of
Celery: the Celery tasks (:mod:`services.worker.tasks`) call :func:`run_stage`.
"""

from __future__ import annotations

import json
import logging
import os
import tempfile
import threading
import time
import uuid
from pathlib import Path
from typing import Any, Optional

import numpy as np

from himo_lib.io import wire
from himo_lib.errors import HimoError
from himo_lib.estimators.base import FlowEstimate, ObjectMotions
from himo_lib.pipeline import ROTATION_AWARE, FrameFlow, compensate_frame, estimate_flows
from himo_lib.types import FrameResult, Scene, SceneResult

from ..config import Settings
from ..store import TERMINAL, BlobBudgetExceeded, JobFinished, Store
from .model import (CODE_VERSION, NEXT_STAGE, TASK_STAGES, Fields, ItemView, digest, error_of, task_of)
from .runtime import WorkerEnv

log = logging.getLogger("himo.jobs")

#: a stage execution holds ``himo:lease:{job}:{item}:{stage}`` for this long, renewed every quarter
#: of it while it runs: a duplicate delivery (visibility-timeout restore of a task still running)
#: is not executed while the lease lives; a SIGKILLed worker's lease lapses within this time
LEASE_TTL_MS = int(float(os.environ.get("HIMO_LEASE_TTL_S") or 10) * 1000)



class Stop(Exception):
    """The job was cancelled, failed or dead-lettered: later stages must not run."""


class Expired(Exception):
    """An intermediate blob is gone (TTL shorter than the queue): fail clearly rather than loop."""


class StageBusy(Exception):
    """Another live execution holds this stage's lease (this delivery is a duplicate): re-check
    after ``retry_in_s`` instead of running it twice."""

    def __init__(self, retry_in_s: float) -> None:
        super().__init__(f"stage is running elsewhere; re-check in {retry_in_s:.1f} s")
        self.retry_in_s = retry_in_s


def _put(env: WorkerEnv, job: dict, i: int, key: str, data: bytes, kind: str = "t") -> None:
    """Store a stage output held by the job (counted against its blob budget; intermediates are
    deleted when the item ends, results kept for ``result_ttl_s``)."""
    ttl = env.settings.result_ttl_s if kind == "k" else env.settings.blob_ttl_s
    try:
        env.store.put_job_blob(job["id"], i, key, data, ttl, env.settings.max_blob_bytes_per_job, kind=kind)
    except JobFinished as exc:
        raise Stop("job finished") from exc


def _have(env: WorkerEnv, job: dict, i: int, key: str, kind: str = "t") -> bool:
    """Whether output ``key`` exists; if so the job holds it from now on (it outlives other jobs)."""
    ttl = env.settings.result_ttl_s if kind == "k" else 0
    return env.store.claim_blob(job["id"], i, key, env.settings.max_blob_bytes_per_job, kind=kind, ttl_s=ttl)


def stage_keys(job: dict, i: int) -> dict[str, str]:
    """The content-addressed output keys of item ``i``'s stages (what each stage computes)."""
    params = job["params"]
    g = digest(job["items"][i]["digest"], "ground", CODE_VERSION)
    f = _flow_key(g, params)
    c = digest(f, "compensate", CODE_VERSION)
    return {"ground": g, "flow": f, "compensate": c, "result": _result_key(job, i, c)}


def stored_encoding(job: dict, i: int) -> str:
    """The encoding item ``i``'s result is stored in. An HDF5 result of an uploaded scene is the
    input file with the results added: stored in the compact form ``wire.STORED_RESULT`` (0.34 MB
    against ~52 MB for the file and ~21 MB for the plain arrays, 5 frames of 117k points: the input
    is not copied into the store, ``lidar_undistorted`` is recomputed from it, the rest is
    LZ4-compressed; every stored byte is an fsync'd write on Redis with ``appendfsync always``) and
    written as HDF5 with the input when downloaded (``wire.transcode_result``); the input is kept
    as long as the result. A binary-arrays result of a binary-arrays upload is stored the same way
    and its response written from both (21 MB of arrays served, 0.34 MB written durably). Other
    results are stored as they are served."""
    enc = job["params"]["response_encoding"]
    src = job["items"][i].get("source") or {}
    if enc in (wire.HDF5, wire.ARRAYS) and "blob" in src and src.get("encoding") == enc:
        return wire.STORED_RESULT  # binary arrays in and out: the same, the response written from both
    return enc


def _result_key(job: dict, i: int, compensate_key: str) -> str:
    params = job["params"]
    parts = [compensate_key, "result", params["response_encoding"], params.get("eval_preset"),
             params.get("metrics", True), CODE_VERSION]
    stored = stored_encoding(job, i)
    if stored != params["response_encoding"]:
        parts.append(("stored", stored))  # another blob than the one served as it is
    return digest(*parts)


#: context key of the stage arrays handed to the next stage in this process, not stored:
#: {output key: per-frame arrays}. Never published (see :func:`_handover`).
LOCAL = "_local_arrays"


def _arrays_blob(env: WorkerEnv, job: dict, i: int, key: str, scene: Scene, per_frame: list[dict],
                 ctx: dict) -> dict:
    """A stage's per-frame arrays for the stages after it: in the context when the next stage
    runs in this process (``ctx["_local_next"]``: no pack, no Redis round trip), else stored
    (claim-check). Returns the context to go on with."""
    if ctx.get("_local_next"):
        return {**ctx, LOCAL: {**(ctx.get(LOCAL) or {}), key: per_frame}}
    _store_arrays(env, job, i, key, scene, per_frame)
    return ctx


def _store_arrays(env: WorkerEnv, job: dict, i: int, key: str, scene: Scene, per_frame: list[dict]) -> None:
    header = {"kind": "arrays", "frames": [{"key": f.key} for f in scene.frames]}
    _put(env, job, i, key, wire.pack_arrays(header, per_frame))
    env.cached(key, per_frame)


def _handover(env: WorkerEnv, job: dict, i: int, stage: str, out: Optional[dict], local_next: bool) -> Optional[dict]:
    """The context a stage hands on: kept as it is for a next stage in this process; for one that
    may run elsewhere (published), the arrays still held only here are stored first and dropped
    from the context (which must then be plain JSON). After the last stage nothing is kept."""
    if out is None or local_next:
        return out
    held = out.get(LOCAL) or {}
    out = {k: v for k, v in out.items() if k not in (LOCAL, "_local_next")}
    if held and NEXT_STAGE[stage] is not None:
        scene = env.scene(job, i)
        for key, per_frame in held.items():
            _store_arrays(env, job, i, key, scene, per_frame)
    return out


def _load_arrays(env: WorkerEnv, key: str, ctx: Optional[dict] = None) -> list[dict]:
    held = (ctx or {}).get(LOCAL) or {}
    if key in held:
        return held[key]
    hit = env.cached(key)
    if hit is not None:
        return hit
    data = env.store.get_blob(key)
    if data is None:
        raise Expired(key)
    return env.cached(key, wire.unpack_arrays(data)[1])


def _check_live(env: WorkerEnv, job_id: str) -> None:
    """Stop unless the job is still queued or running (one field read: cheap between frames)."""
    state = env.store.job_state(job_id)
    if state is None:
        raise Stop("job record expired")
    if state in TERMINAL:
        raise Stop(state)


def _stage_ground(env: WorkerEnv, job: dict, i: int, ctx: dict) -> dict:
    keys = stage_keys(job, i)
    key = keys["ground"]
    if _have(env, job, i, keys["result"], kind="k"):  # the same request before: no stage recomputes
        return {**ctx, "ground": key, "reuse": True}
    env.scene(job, i)  # decoded and checked once (InputError naming the field), then cached
    return {**ctx, "ground": key}


def _flow_key(ground_key: str, params: dict) -> str:
    """The flow output's key: the ground output, the estimator and its options (when any: jobs
    without options keep the keys they always had), the code version."""
    opts = params.get("estimator_options")
    if opts:
        return digest(ground_key, "flow", params["estimator"], opts, CODE_VERSION)
    return digest(ground_key, "flow", params["estimator"], CODE_VERSION)


def _stage_flow(env: WorkerEnv, job: dict, i: int, ctx: dict) -> dict:
    est_name = job["params"]["estimator"]
    key = _flow_key(ctx["ground"], job["params"])
    if not ctx.get("reuse") and not _have(env, job, i, key):
        scene = env.scene(job, i)  # as the input gave it: the library's composition
        out: list[dict] = []

        def on_frame(ff: FrameFlow) -> None:  # the library's frame loop (himo_lib.pipeline)
            fe = ff.estimate
            arrays = {"flow_est": np.asarray(fe.residual_flow, np.float32),
                      "dynamic_est": np.asarray(fe.dynamic, bool)}
            if fe.motion is not None:  # the objects' rigid motions, for rotation-aware compensation
                arrays["motion_cluster"] = np.asarray(fe.motion.cluster, np.int32)
                arrays["motion_transforms"] = np.asarray(fe.motion.transforms, np.float64).reshape(-1, 4, 4)
            out.append(arrays)
            env.store.update_job(job["id"], **{Fields.progress(i): {
                "stage": "flow", "frames_done": ff.index + 1, "frames_total": len(scene)}})
            if ff.index + 1 < len(scene):
                _check_live(env, job["id"])  # cancellation is honoured between frames

        if est_name == "file":  # another model's flow: the datasets of this item's own HDF5 scene
            from himo_lib.estimators.fileflow import FileFlowEstimator

            src = job["items"][i]["source"]
            opts = job["params"].get("estimator_options") or {}
            est = FileFlowEstimator(src["path"] if "path" in src else env.input_bytes(job["items"][i]),
                                    opts["flow_key"], opts.get("flow_kind", "full"))
        else:
            est = env.estimator(est_name, job["params"].get("estimator_options"))
        per_frame = [ff.seconds for ff in estimate_flows(scene, est, on_frame=on_frame)]
        ctx = _arrays_blob(env, job, i, key, scene, out, ctx)
        ctx = {**ctx, "flow_per_frame_s": per_frame}
    return {**ctx, "flow": key}


def _stage_compensate(env: WorkerEnv, job: dict, i: int, ctx: dict) -> dict:
    key = digest(ctx["flow"], "compensate", CODE_VERSION)
    if not ctx.get("reuse") and not _have(env, job, i, key):
        scene = env.scene(job, i)
        flows = _load_arrays(env, ctx["flow"], ctx)
        out = []
        for f, fl in zip(scene.frames, flows):
            motion = (ObjectMotions(fl["motion_cluster"], fl["motion_transforms"])
                      if "motion_cluster" in fl else None)
            res = compensate_frame(f, FlowEstimate(fl["flow_est"], fl["dynamic_est"], motion),
                                   scene.sensor_period_s, rotation_aware=ROTATION_AWARE)
            out.append({"lidar_undistorted": res.points_undistorted, "comp_dis": res.comp_dis})
        ctx = _arrays_blob(env, job, i, key, scene, out, ctx)
    return {**ctx, "compensate": key}


def _stage_metrics(env: WorkerEnv, job: dict, i: int, ctx: dict) -> dict:
    params = job["params"]
    enc = params["response_encoding"]
    stored = stored_encoding(job, i)
    key = _result_key(job, i, ctx["compensate"])
    report_key = key + ".report"
    report, nbytes = None, None
    if _have(env, job, i, key, kind="k"):  # a redelivery, or the same request before: reuse both
        raw = env.store.get_blob(report_key) if _have(env, job, i, report_key, kind="k") else None
        report = json.loads(raw) if raw else None
    else:
        scene = env.scene(job, i)
        flows = _load_arrays(env, ctx["flow"], ctx)
        comps = _load_arrays(env, ctx["compensate"], ctx)
        if params.get("metrics", True) and any(f.gt is not None and f.gt.flow is not None for f in scene.frames):
            from himo_lib.metrics import evaluate_scene, get_preset

            cfg = get_preset(params.get("eval_preset"), scene)
            rep = evaluate_scene(scene, {f.key: c["comp_dis"] for f, c in zip(scene.frames, comps)},
                                 {f.key: fl["flow_est"] for f, fl in zip(scene.frames, flows)}, cfg=cfg,
                                 label=params["estimator"])
            base = evaluate_scene(scene, None, None, cfg=cfg, label="ego-motion only")
            report = {"after": rep.to_json(), "before": base.to_json()}
            _put(env, job, i, report_key, json.dumps(report).encode(), kind="k")
        frames = tuple(FrameResult(key=f.key, points_undistorted=c["lidar_undistorted"], comp_dis=c["comp_dis"],
                                   flow_est=fl["flow_est"], dynamic=fl["dynamic_est"])
                       for f, c, fl in zip(scene.frames, comps, flows))
        per_frame = ctx.get("flow_per_frame_s") or []
        result = SceneResult(scene_id=scene.scene_id, estimator=params["estimator"],
                             sensor_period_s=scene.sensor_period_s, frames=frames,
                             timings_s={"flow_per_frame": per_frame, "flow_total": float(sum(per_frame))})
        if stored == wire.STORED_RESULT:
            data = wire.encode_stored_result(result, report=report, scene=scene)
        else:
            src = env.input_bytes(job["items"][i]) if stored == wire.HDF5 else None
            data = wire.encode_result(result, stored, source=src, scene=scene, report=report)
        _put(env, job, i, key, data, kind="k")
        nbytes = len(data)
    if stored != enc:  # the download writes the input into the result: it lives as long
        src = job["items"][i]["source"]
        if not env.store.keep_blob(job["id"], src["blob"], env.settings.result_ttl_s):
            raise Expired(src["blob"])
    fields = {Fields.result(i): {"key": key, "content_type": enc, "stored": stored, "bytes": nbytes}}
    if report is not None:
        fields[Fields.report(i)] = report
    env.store.update_job(job["id"], **fields)
    _finish_item(env.store, env.settings, job, i)
    return {**ctx, "result": key}


def autolabel_key(job: dict, i: int) -> str:
    """The content-addressed key of item ``i``'s labelled scene (input, preset, label function, code)."""
    p = job["params"]
    return digest(job["items"][i]["digest"], "autolabel", p.get("preset"), p.get("label_fn"), CODE_VERSION)


def _autolabel_config(params: dict, scene: Scene):
    """The library's configuration for the job's ``preset`` (None: chosen for the scene, as
    ``himo autolabel`` does) with its ``label_fn`` override; an unknown name is a ConfigError
    (the API validated both)."""
    from himo_lib.autolabel import get_autolabel_preset

    return get_autolabel_preset(params.get("preset"), scene).with_(label_fn=params.get("label_fn"))


def _stage_autolabel(env: WorkerEnv, job: dict, i: int, ctx: dict) -> dict:
    """Label the scene (DUFOMap, clusters, NND and the combined label per point) and store the
    labelled HDF5 as the item's result: the bytes ``himo autolabel`` writes for the same scene.

    Progress is recorded per labelled frame, and cancellation honoured there. The library's
    timings (per frame, per phase) are kept beside the result (``.info``), so a redelivery or an
    identical later request that finds the result still reports what the labelling cost.
    """
    from himo_lib.autolabel import autolabel_scene, write_labeled_scene

    t_stage = time.perf_counter()
    key = autolabel_key(job, i)
    info_key = key + ".info"
    nbytes = None
    if _have(env, job, i, key, kind="k"):  # a redelivery, or the same request before: reuse both
        raw = env.store.get_blob(info_key) if _have(env, job, i, info_key, kind="k") else None
        info = json.loads(raw) if raw else None
    else:
        scene = env.scene(job, i)
        cfg = _autolabel_config(job["params"], scene)

        def on_frame(frames_done: int, frames_total: int) -> None:  # each frame whose labels are complete
            _check_live(env, job["id"])  # cancellation is honoured between frames
            env.store.update_job(job["id"], **{Fields.progress(i): {
                "stage": "autolabel", "frames_done": int(frames_done), "frames_total": int(frames_total)}})

        labels = autolabel_scene(scene, cfg, on_frame=on_frame)
        with tempfile.TemporaryDirectory(prefix="himo-autolabel-") as d:
            path = write_labeled_scene(scene, labels, Path(d) / f"{i}.h5")
            data = Path(path).read_bytes()
        info = {"preset": labels.config.name, "label_fn": labels.config.label_fn,
                "timings_s": _jsonable(labels.timings_s)}
        _put(env, job, i, info_key, json.dumps(info).encode(), kind="k")  # before the result: found with it
        _put(env, job, i, key, data, kind="k")
        nbytes = len(data)
    fields: dict[str, Any] = {Fields.result(i): {"key": key, "content_type": wire.HDF5, "bytes": nbytes},
                              # with the result, before the job is final (a client that sees it
                              # succeeded sees the cost); run_stage refines it right after
                              Fields.timing(i, "autolabel"): time.perf_counter() - t_stage}
    if info is not None:
        fields[Fields.autolabel(i)] = info
    env.store.update_job(job["id"], **fields)
    _finish_item(env.store, env.settings, job, i)
    return {**ctx, "result": key}


def _jsonable(x: Any) -> Any:
    """Library timings as plain JSON (floats, lists, dicts; numpy scalars converted)."""
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple, np.ndarray)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.integer, np.floating)):
        return x.item()
    return x


def _finish_item(store: Store, settings: Settings, job: dict, i: int, error: Optional[dict] = None) -> None:
    """Record item ``i`` as done (once, however often this runs) and close the job after the last.

    A job of one scene fails with that scene's error. In a batch, a bad scene fails only its item:
    the others go on, and the job succeeds unless every item failed (``items_failed`` counts them).
    """
    if error is not None:
        store.update_job(job["id"], **{Fields.error(i): error})
    if not store.setnx_field(job["id"], Fields.done(i), time.time()):
        return
    store.release_blobs(job["id"], i)  # its input and intermediates; the result stays
    failed = store.incr(job["id"], Fields.ITEMS_FAILED, 1 if error is not None else 0)
    done = store.incr(job["id"], Fields.ITEMS_DONE)
    n = len(job["items"])
    if error is not None and n == 1:
        store.set_state(job["id"], "failed", stage=job.get("stage"), finished_at=time.time(), error=error)
    elif done >= n:
        if failed >= n:
            store.set_state(job["id"], "failed", stage="done", finished_at=time.time(), error={
                **error, "problem": f"all {n} scenes failed; the last: {error['problem']}"} if error else None)
        else:
            store.set_state(job["id"], "succeeded", stage="done", finished_at=time.time())
    else:
        return
    store.expire_job(job["id"], settings.result_ttl_s)


_STAGE_FNS = {"ground": _stage_ground, "flow": _stage_flow, "compensate": _stage_compensate,
              "metrics": _stage_metrics, "autolabel": _stage_autolabel}


class _Lease:
    """Renews a stage lease from a daemon thread while the stage runs (a quarter of its TTL)."""

    def __init__(self, store: Store, job_id: str, i: int, stage: str, token: str) -> None:
        self.args = (job_id, i, stage, token, LEASE_TTL_MS)
        self.store = store
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, name="himo-lease", daemon=True)

    def _run(self) -> None:
        while not self._stop.wait(LEASE_TTL_MS / 4000):
            try:
                if not self.store.renew_stage(*self.args):
                    log.warning("lease of %s lost (expired): a duplicate may run", self.args[:3])
            except Exception as exc:  # store down: the lease lapses, a redelivery may take over
                log.warning("lease renewal failed: %s", exc)

    def __enter__(self) -> "_Lease":
        self._t.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()


def run_stage(stage: str, ctx: Optional[dict], env: WorkerEnv, token: Optional[str] = None, *,
              follow: bool = False, local_next: bool = False) -> Optional[dict]:
    """Run one stage of one item. Returns the context for the next stage, or None to stop the chain.

    At most one execution of a (job, item, stage) runs at a time: it holds a lease with a
    heartbeat. A delivery that finds a live lease raises :class:`StageBusy` (the caller re-checks
    later, it is not counted); one that finds the stage done is a duplicate and is dropped when
    the next stage has started (else it continues the chain, uncounted; with ``follow`` — the
    caller runs the next stages itself, see ``services.worker.tasks`` — it always continues, so a
    redelivered message resumes a chain whose worker died in a later stage). ``token`` identifies the
    delivery: a retry of the same delivery (transient store error) is not a new attempt.

    ``local_next``: the caller runs the next stage itself, in this process (embedded mode, a fused
    Celery chain): the stage hands its arrays over in the returned context instead of storing
    them (a redelivery after a crash recomputes them: the outputs are deterministic).

    Input and configuration errors fail the job (never retried); transient store errors propagate
    so the caller retries; after ``max_attempts`` executions of the same stage (e.g. an input that
    kills its worker) the job is failed and dead-lettered.
    """
    if ctx is None:  # an earlier stage stopped the chain
        return None
    job_id, i = ctx["job_id"], ctx["item"]
    store = env.store
    job = store.get_job(job_id)
    if job is None or job["state"] in TERMINAL or ItemView(job, i).done:
        return None
    token = token or f"{env.worker_id}:{uuid.uuid4().hex[:12]}"
    status, n = store.acquire_stage(job_id, i, stage, token, LEASE_TTL_MS)
    if status == "gone":
        return None
    if status == "busy":
        raise StageBusy(max(0.5, min(n / 1000, LEASE_TTL_MS / 1000)))
    if status == "done":
        nxt = NEXT_STAGE[stage]
        if nxt is None or (ItemView(job, i).started(nxt) and not follow):
            return None  # a duplicate delivery: the chain went on from the first one
        # the first execution may have died between finishing and sending the next stage: go on
        # (uncounted; the outputs exist, so this only looks them up)
        try:
            return _handover(env, job, i, stage, _STAGE_FNS[stage](env, job, i, {**ctx, "_local_next": local_next}),
                             local_next)
        except (Stop, HimoError, Expired, BlobBudgetExceeded):
            return None
    attempts = n
    if attempts > 1:
        store.inc_stat("task_redeliveries_total", 1, stage=stage)
    if attempts > env.settings.max_attempts:
        reason = (f"stage '{stage}' was started {attempts - 1} times without finishing (its worker "
                  f"died or timed out each time); the input is quarantined")
        store.dead_letter({"job": job_id, "item": i, "stage": stage, "reason": reason, "ts": time.time()})
        _finish_item(store, env.settings, {**job, "stage": stage}, i,
                     {"code": "dead_letter", "field": f"items[{i}]", "problem": reason, "item": i,
                      "fix": "inspect the input; it may be too large for a worker"})
        store.end_stage(job_id, i, stage, token, False)
        return None
    if job["state"] == "queued":
        store.set_state(job_id, "running", stage=stage, started_at=time.time(), worker=env.worker_id)
    else:
        store.update_job(job_id, stage=stage, worker=env.worker_id)
    t0 = time.perf_counter()
    done, release = False, True
    try:
        with _Lease(store, job_id, i, stage, token):
            out = _handover(env, job, i, stage, _STAGE_FNS[stage](env, job, i, {**ctx, "_local_next": local_next}),
                            local_next)
        done = True
    except Stop:
        return None
    except HimoError as exc:
        _finish_item(store, env.settings, {**job, "stage": stage}, i, {**error_of(exc), "item": i})
        return None
    except Expired as exc:
        _finish_item(store, env.settings, {**job, "stage": stage}, i, {
            "code": "expired", "field": None, "problem": f"intermediate result {exc} expired", "item": i,
            "fix": "resubmit; raise HIMO_BLOB_TTL_S for long queues"})
        return None
    except BlobBudgetExceeded as exc:
        _finish_item(store, env.settings, {**job, "stage": stage}, i, {
            "code": "too_large", "field": f"items[{i}]", "problem": str(exc), "item": i,
            "fix": "split the scene into shorter logs, or raise HIMO_MAX_BLOB_BYTES_PER_JOB"})
        return None
    except Exception as exc:
        from redis.exceptions import RedisError

        release = not isinstance(exc, RedisError)  # transient: the same delivery retries, lease kept
        raise
    finally:
        if release:
            try:
                store.end_stage(job_id, i, stage, token, done)
            except Exception as exc:  # store down: the lease lapses by itself
                log.warning("could not end the lease of %s/%d/%s: %s", job_id, i, stage, exc)
    dt = time.perf_counter() - t0
    frames, points = _size(env, job, i)
    store.observe_stage(stage, dt, frames, points)
    store.update_job(job_id, **{Fields.timing(i, stage): dt})
    return out


def _size(env: WorkerEnv, job: dict, i: int) -> tuple[int, int]:
    """Frames and points of item ``i``: known at upload; for server-side files from the scene."""
    item = job["items"][i]
    if item.get("frames"):
        return int(item["frames"]), int(item["points"])
    size = ItemView(job, i).size
    if size is None:
        scene = env.scene(job, i)
        size = {"frames": len(scene), "points": int(sum(f.num_points for f in scene.frames))}
        env.store.update_job(job["id"], **{Fields.size(i): size})
        job[Fields.size(i)] = size
    return int(size["frames"]), int(size["points"])


def run_item(env: WorkerEnv, job_id: str, i: int) -> None:
    """All stages of one item in this process (embedded mode; the Celery chain does the same)."""
    job = env.store.get_job(job_id)
    if job is None:
        return
    ctx: Optional[dict] = {"job_id": job_id, "item": i}
    stages = TASK_STAGES[task_of(job)]
    for k, stage in enumerate(stages):
        ctx = run_stage(stage, ctx, env, local_next=k + 1 < len(stages))  # arrays stay in memory
        if ctx is None:
            return


def fail_unexpected(env: WorkerEnv, job_id: str, i: int, exc: BaseException | str,
                    code: str = "internal") -> None:
    """A stage crashed or ran out of time: fail its item visibly (the job, when it is the only one)."""
    err = error_of(exc) if isinstance(exc, BaseException) else {
        "code": code, "field": None, "problem": str(exc), "fix": ""}
    job = env.store.get_job(job_id)
    if job is None or job["state"] in TERMINAL:
        return
    log.error("job %s item %d failed: %s", job_id, i, err["problem"])
    _finish_item(env.store, env.settings, job, i, {**err, "item": i})
