"""The REST API's routes, one :class:`fastapi.APIRouter` per concern:

* :mod:`.health`: ``/healthz``, ``/readyz``, ``/metrics``;
* :mod:`.docs`: ``/docs`` (Swagger UI), ``/redoc``, ``/openapi.json``, with their assets served locally;
* :mod:`.jobs`: ``POST /v1/jobs``, ``GET``/``DELETE /v1/jobs/{id}``, ``GET /v1/jobs/{id}/result``,
  ``GET /v1/estimators``;
* :mod:`.models`: ``GET /v1/models`` (the trained models the deployment serves);
* :mod:`.undistort`: ``POST /v1/undistort``.

:func:`routers` gives them in the order the app includes them (that order is the order of the
OpenAPI document's tags: health, jobs, undistort).
"""

from __future__ import annotations

from fastapi import APIRouter

from ...config import Settings
from . import docs, health, jobs, models, undistort

__all__ = ["routers"]


def routers(settings: Settings) -> list[APIRouter]:
    """The routers of an app with ``settings`` (the health and undistort routes depend on them)."""
    return [health.build_router(settings), docs.build_router(settings), jobs.router, models.router,
            undistort.build_router(settings)]
