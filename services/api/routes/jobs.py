"""The job routes: ``POST /v1/jobs`` (a scene upload, or JSON ``{"source": path}`` of server-side
scenes; ``task=autolabel`` labels instead of undistorting), ``GET /v1/jobs/{id}`` (state, stage,
progress, timings, error), ``GET /v1/jobs/{id}/result[?item=i]``, ``DELETE /v1/jobs/{id}``
(cancel) and ``GET /v1/estimators``.

A job is visible to the API key that created it only: another tenant's job answers 404, as an
unknown one does.
"""

from __future__ import annotations

import json
import re
import time
from typing import Optional

from fastapi import APIRouter, Depends, Query, Request
from fastapi.responses import Response
from starlette.concurrency import run_in_threadpool

from himo_lib.io import wire
from himo_lib.estimators import DESCRIPTIONS, REGISTRY

from ...config import Settings
from ...jobs.model import KIND_UPLOAD, TASK_AUTOLABEL, TASK_UNDISTORT, job_view
from ...store import Store
from ..deps import ANONYMOUS, Services, get_services, get_settings, get_store, owner, require_key
from ..problems import Problem
from ..schema import AUTOLABEL_LABEL_FNS, AUTOLABEL_PRESET_NAMES, RESULT, V1, job_response, problems, scene_body
from ..sources import (OPTION_HELP, AutoLabelPresetName, EstimatorName, LabelFnName, PresetName, TaskName, accept_upload,
                       accepted, autolabel_only, autolabel_params, base_url, job_params, request_encoding,
                       response_encoding, result_response, submit_path)

__all__ = ["router"]

_JOB_ID = re.compile(r"^[0-9a-f]{32}$")

router = APIRouter(dependencies=[Depends(require_key)])


async def _own_job(request: Request, store: Store, job_id: str) -> dict:
    """The job if this tenant created it; another key's job is indistinguishable from none (404)."""
    job = None
    if _JOB_ID.match(job_id):
        job = await run_in_threadpool(store.get_job, job_id)
    if job is None or job.get("owner", ANONYMOUS) != owner(request):
        raise Problem(404, "Not found", f"no job {job_id[:64]} (unknown or expired)", field="job_id",
                      fix="use the id returned when the job was submitted, with the same API key")
    return job


@router.get("/v1/estimators", tags=["jobs"], summary="Available estimators", responses={**V1})
async def estimators(settings: Settings = Depends(get_settings)):
    return {"default": settings.estimator, "estimators": {k: DESCRIPTIONS.get(k, "") for k in REGISTRY}}


@router.post("/v1/jobs", tags=["jobs"], status_code=202,
             summary="Submit a job: a scene upload, or JSON {source: path} of a file or directory of scenes",
             openapi_extra=scene_body(with_source=True),
             responses={200: job_response("the job an earlier request with this Idempotency-Key created", True),
                        202: job_response("accepted: poll the Location", True), **V1, **problems(409, 413, 415)})
async def submit_job(request: Request,
                     estimator: Optional[EstimatorName] = Query(None),
                     sensor_hz: Optional[float] = Query(None, ge=1, le=100),
                     eval_preset: Optional[PresetName] = Query(None),
                     metrics: bool = Query(True),
                     name: Optional[str] = Query(None, max_length=200, description="scene name (result file name)"),
                     task: TaskName = Query(TASK_UNDISTORT, description="undistort (default), or autolabel: "
                                            "DUFOMap + cluster + NND labels; the result is the labelled scene (HDF5)"),
                     preset: Optional[AutoLabelPresetName] = Query(
                         None, description="task=autolabel: the dataset preset "
                                           f"({', '.join(AUTOLABEL_PRESET_NAMES)}); default: chosen for the scene"),
                     label_fn: Optional[LabelFnName] = Query(
                         None, description="task=autolabel: the label function "
                                           f"({', '.join(AUTOLABEL_LABEL_FNS)}); default: the preset's"),
                     option: list[str] = Query([], max_length=200, description=OPTION_HELP),
                     svc: Services = Depends(get_services)):
    enc = request_encoding(request)
    body = await request.body()
    if enc == wire.JSON:
        try:
            doc = json.loads(body) if body else None
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise Problem(422, "Invalid input", f"body is not valid JSON ({exc})", field="body") from exc
        if isinstance(doc, dict) and "source" in doc:
            return await submit_path(request, svc, doc)
    if task == TASK_AUTOLABEL:
        params = autolabel_params(preset, label_fn, sensor_hz, {"estimator": estimator, "eval_preset": eval_preset,
                                                                "option": option or None})
    else:
        autolabel_only(preset=preset, label_fn=label_fn)
        params = job_params(svc.settings, estimator, sensor_hz, eval_preset, response_encoding(request, enc), metrics,
                            options=option)
    job, created = await accept_upload(request, svc, KIND_UPLOAD, params, body, enc)
    return accepted(request, job, created)


@router.get("/v1/jobs/{job_id}", tags=["jobs"], operation_id="get_job",
            summary="Job state, stage, progress, timings, error",
            responses={200: job_response("the job"), **V1, **problems(404)})
async def get_job(request: Request, job_id: str, store: Store = Depends(get_store)):
    return job_view(await _own_job(request, store, job_id), base_url(request))


@router.get("/v1/jobs/{job_id}/result", tags=["jobs"], operation_id="get_result",
            summary="The result of a finished job",
            response_class=Response, responses={200: RESULT, **V1, **problems(404, 409, 410)})
async def get_result(request: Request, job_id: str, item: Optional[int] = Query(None, ge=0),
                     svc: Services = Depends(get_services)):
    job = await _own_job(request, svc.store, job_id)
    n = len(job["items"])
    if item is None:
        if n > 1:
            raise Problem(422, "Invalid parameter", f"the job has {n} scenes", field="item",
                          fix=f"ask for one with ?item=0..{n - 1} (GET the job for their names)")
        item = 0
    if item >= n:
        raise Problem(404, "Not found", f"the job has no item {item} (items 0..{n - 1})", field="item",
                      fix=f"ask for ?item=0..{n - 1}")
    return await result_response(svc, job, item)


@router.delete("/v1/jobs/{job_id}", tags=["jobs"], operation_id="cancel_job", summary="Cancel a job",
               responses={200: job_response("the cancelled job"), **V1, **problems(404, 409)})
async def cancel_job(request: Request, job_id: str, svc: Services = Depends(get_services)):
    store = svc.store
    job = await _own_job(request, store, job_id)
    ok = await run_in_threadpool(lambda: store.set_state(job_id, "cancelled", finished_at=time.time()))
    if not ok:
        raise Problem(409, "Conflict", f"the job is already {job['state']}", code="already_final")
    notify = getattr(svc.dispatcher, "notify", None)
    if notify is not None:
        notify(job_id)  # a request waiting on it answers now
    return job_view(await run_in_threadpool(store.get_job, job_id), base_url(request))
