"""``POST /v1/undistort``: a scene in the body, the result in the response when the job finishes
within ``wait`` seconds (``200``), else ``202`` + ``Location`` of the job to poll.

The router is built per application (:func:`build_router`): the bound of ``wait`` in its schema
and validation is the server's ``HIMO_WAIT_MAX_S``.
"""

from __future__ import annotations

from typing import Optional

from fastapi import APIRouter, Depends, Query, Request
from fastapi.responses import Response
from starlette.concurrency import run_in_threadpool

from himo_lib.estimators import REGISTRY
from himo_lib.metrics import PRESETS

from ...config import Settings
from ...jobs.model import KIND_SYNC
from ...store import TERMINAL
from ..deps import Services, get_services, require_key
from ..problems import Problem
from ..schema import RESULT, V1, job_response, problems, scene_body
from ..sources import (OPTION_HELP, EstimatorName, PresetName, accept_upload, accepted, job_params, request_encoding,
                       response_encoding, result_response)

__all__ = ["build_router"]


async def _wait_done(svc: Services, job_id: str, wait: float) -> Optional[dict]:
    # woken by the job thread (embedded) or by the store's final-state message (Redis): a
    # poller that wakes every few ms slowed the job ~20 % on this 2-core machine (measured)
    await svc.dispatcher.wait_final(job_id, wait)
    return await run_in_threadpool(svc.store.get_job, job_id)


def build_router(settings: Settings) -> APIRouter:
    """The route, with ``wait`` bounded by ``settings.wait_max_s``."""
    router = APIRouter(dependencies=[Depends(require_key)])

    @router.post("/v1/undistort", tags=["undistort"], status_code=200,
                 summary="Undistort a scene; 200 with the result within `wait`, else 202 with the job URL",
                 response_class=Response, openapi_extra=scene_body(with_source=False),
                 responses={200: RESULT, 202: job_response("still running: poll the Location"),
                            **V1, **problems(409, 413, 415)})
    async def undistort(request: Request,
                        estimator: Optional[EstimatorName] = Query(None, description=f"one of {', '.join(REGISTRY)}"),
                        sensor_hz: Optional[float] = Query(None, ge=1, le=100, description="LiDAR rate (Hz); default from the scene"),
                        wait: float = Query(30.0, ge=0, le=settings.wait_max_s, description="seconds to wait for the result"),
                        eval_preset: Optional[PresetName] = Query(None, description=f"metrics preset: {', '.join(PRESETS)}"),
                        metrics: bool = Query(True, description="compute CDE/MPE when the scene has ground truth"),
                        name: Optional[str] = Query(None, max_length=200, description="scene name (result file name)"),
                        option: list[str] = Query([], max_length=200, description=OPTION_HELP),
                        svc: Services = Depends(get_services)):
        enc = request_encoding(request)
        if wait > svc.settings.wait_max_s:
            raise Problem(422, "Invalid parameter", f"wait must be ≤ {svc.settings.wait_max_s} s", field="wait")
        params = job_params(svc.settings, estimator, sensor_hz, eval_preset, response_encoding(request, enc), metrics,
                            options=option)
        body = await request.body()
        job, created = await accept_upload(request, svc, KIND_SYNC, params, body, enc)
        job = await _wait_done(svc, job["id"], wait)
        if job is not None and job["state"] in TERMINAL:
            return await result_response(svc, job, 0, source=body)  # the input in hand: no second read
        return accepted(request, job, True)

    return router
