"""``GET /v1/models``: the trained models this deployment serves (issue 12).

One entry per served model file (``HIMO_MODEL``, else the shipped compact model when present;
:mod:`services.models`): the estimator that runs it, its name, version (the sha256 of the file),
preset, parameter count, what it was trained on, the backend and device it runs on here, and the
file's basename — never the server's full path. An empty list when the deployment serves none.
In Celery mode this is the API process's own load of the file; each worker's heartbeat names the
version it loaded, and ``/readyz`` checks that a flow worker serves the same one.
"""

from __future__ import annotations

from typing import Any, Optional

from fastapi import APIRouter, Depends
from pydantic import BaseModel, Field

from ..deps import Dispatcher, get_dispatcher, require_key
from ..schema import V1

__all__ = ["router", "ServedModelView", "ModelsView"]

router = APIRouter(dependencies=[Depends(require_key)])


class ServedModelView(BaseModel):
    """One served model (``services.models.ServedModel.public``)."""

    estimator: str = Field(description="the estimator that runs it (POST /v1/undistort?estimator=...)")
    name: str = Field(description="the model's name")
    version: str = Field(description="sha256 of the model file")
    preset: Optional[str] = Field(None, description="network preset (full, compact)")
    parameters: Optional[int] = Field(None, description="trainable parameter count")
    trained_on: Optional[Any] = Field(None, description="what the model was trained on, as recorded in the file")
    backend: str = Field(description="onnx (ONNX Runtime) or torch")
    device: Optional[str] = Field(None, description="the device it runs on here")
    file: Optional[str] = Field(None, description="the model file's basename (no server path)")


class ModelsView(BaseModel):
    models: list[ServedModelView]


@router.get("/v1/models", tags=["jobs"], summary="The trained models this deployment serves",
            response_model=ModelsView, responses={**V1})
async def models(disp: Dispatcher = Depends(get_dispatcher)) -> ModelsView:
    served = getattr(disp, "model", None)
    return ModelsView(models=[ServedModelView(**served.public())] if served is not None else [])
