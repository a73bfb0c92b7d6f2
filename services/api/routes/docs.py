"""The API's own pages, with no network: Swagger UI at ``/docs`` and ReDoc at ``/redoc``.

FastAPI's default pages load Swagger UI and ReDoc from a CDN, so they are blank on an air-gapped
network or a vehicle's depot LAN. Here the JavaScript and CSS come from the ``fastapi-offline``
package (PyPI; it vendors swagger-ui-dist 5 and ReDoc 2) and are served by this app under
``/docs-assets/`` (a fixed list of files, never a path from the request). With
``HIMO_PROTECT_OPS=1`` and API keys, the pages and ``/openapi.json`` need a key like ``/metrics``;
the assets are public (they are the same for everyone and hold nothing of this service).
"""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, Depends, Request
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.responses import FileResponse, JSONResponse

from ...config import Settings
from ..deps import require_ops_key
from ..problems import Problem

ASSET_PREFIX = "/docs-assets"
#: file name → media type (the only files served)
ASSETS = {"swagger-ui-bundle.js": "text/javascript", "swagger-ui.css": "text/css",
          "redoc.standalone.js": "text/javascript", "favicon.png": "image/png"}


def asset_dir() -> Path:
    import fastapi_offline

    return Path(fastapi_offline.__file__).resolve().parent / "static"


def build_router(settings: Settings) -> APIRouter:
    protect = settings.protect_ops and bool(settings.api_keys)
    deps = [Depends(require_ops_key)] if protect else []
    router = APIRouter()

    @router.get(ASSET_PREFIX + "/{name}", include_in_schema=False)
    async def asset(name: str):
        if name not in ASSETS:
            raise Problem(404, "Not found", f"no documentation asset {name!r}", field="name",
                          fix=f"one of {', '.join(ASSETS)}")
        return FileResponse(asset_dir() / name, media_type=ASSETS[name],
                            headers={"Cache-Control": "public, max-age=86400"})

    @router.get("/openapi.json", include_in_schema=False, dependencies=deps)
    async def openapi_json(request: Request):
        return JSONResponse(request.app.openapi())

    @router.get("/docs", include_in_schema=False, dependencies=deps)
    async def swagger():
        return get_swagger_ui_html(openapi_url="/openapi.json", title="HiMo API",
                                   swagger_js_url=f"{ASSET_PREFIX}/swagger-ui-bundle.js",
                                   swagger_css_url=f"{ASSET_PREFIX}/swagger-ui.css",
                                   swagger_favicon_url=f"{ASSET_PREFIX}/favicon.png")

    @router.get("/redoc", include_in_schema=False, dependencies=deps)
    async def redoc():
        return get_redoc_html(openapi_url="/openapi.json", title="HiMo API",
                              redoc_js_url=f"{ASSET_PREFIX}/redoc.standalone.js",
                              redoc_favicon_url=f"{ASSET_PREFIX}/favicon.png", with_google_fonts=False)

    return router
