"""The API's own pages work with no network: Swagger UI and ReDoc load their assets from the app."""

from __future__ import annotations

import re
import shutil
import subprocess
import threading
import time
from pathlib import Path

import pytest

pytest.importorskip("fastapi")
from fastapi.testclient import TestClient  # noqa: E402

from services.api.app import create_app  # noqa: E402
from services.api.routes.docs import ASSETS  # noqa: E402
from services.config import Settings  # noqa: E402


@pytest.fixture(scope="module")
def client():
    with TestClient(create_app(Settings(estimator="none"), grpc_port=None)) as c:
        yield c


@pytest.mark.parametrize("page", ["/docs", "/redoc"])
def test_pages_reference_only_this_server(client, page):
    r = client.get(page)
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    urls = re.findall(r'(?:src|href|url)\s*[:=]\s*[\'"]([^\'"]+)[\'"]', r.text)
    assert urls, r.text[:500]
    assert not [u for u in urls if u.startswith(("http://", "https://", "//"))], urls  # no CDN
    for u in urls:
        got = client.get(u)
        assert got.status_code == 200, u
        assert len(got.content) > 1000 or u.endswith(".json")


def test_assets_are_a_fixed_list(client):
    for name, media in ASSETS.items():
        r = client.get(f"/docs-assets/{name}")
        assert r.status_code == 200 and r.headers["content-type"].startswith(media)
    for bad in ("../../config.py", "..%2F..%2Fapp.py", "nope.js", "%2Fetc%2Fpasswd"):
        r = client.get(f"/docs-assets/{bad}")
        assert r.status_code == 404, bad


def test_keyed_pages_under_protect_ops():
    app = create_app(Settings(estimator="none", api_keys=("k1",), protect_ops=True), grpc_port=None)
    with TestClient(app) as c:
        for page in ("/docs", "/redoc", "/openapi.json"):
            assert c.get(page).status_code == 401
            assert c.get(page, headers={"X-API-Key": "k1"}).status_code == 200
        assert c.get("/docs-assets/swagger-ui-bundle.js").status_code == 200  # static, public


CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")


@pytest.mark.skipif(CHROMIUM is None, reason="no headless Chromium on this machine (apt-get install chromium)")
def test_swagger_ui_renders_in_a_browser_with_no_network(tmp_path: Path):
    """The page, rendered by headless Chromium with every request outside the server refused,
    shows the API's operations (the DOM after scripts ran)."""
    import socket

    import uvicorn

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    app = create_app(Settings(estimator="none"), grpc_port=None)
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    t = threading.Thread(target=server.run, daemon=True)
    t.start()
    try:
        deadline = time.monotonic() + 60
        while not server.started and time.monotonic() < deadline:
            time.sleep(0.05)
        assert server.started
        out = subprocess.run(
            [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", f"--user-data-dir={tmp_path / 'prof'}",
             "--proxy-server=http://127.0.0.1:9", "--proxy-bypass-list=127.0.0.1",  # nothing else reachable
             "--virtual-time-budget=15000", "--dump-dom", f"http://127.0.0.1:{port}/docs"],
            capture_output=True, text=True, timeout=180)
        dom = out.stdout
        assert "swagger-ui" in dom, out.stderr[-2000:]
        assert "/v1/undistort" in dom and "/v1/jobs" in dom, dom[-2000:]  # the spec was loaded and drawn
    finally:
        server.should_exit = True
        t.join(30)


def test_the_api_key_scheme_is_documented_on_the_v1_routes(client):
    doc = client.get("/openapi.json").json()
    scheme = doc["components"]["securitySchemes"]["ApiKey"]
    assert scheme == {**scheme, "type": "apiKey", "in": "header", "name": "X-API-Key"}
    for path, ops in doc["paths"].items():
        for method, op in ops.items():
            if path.startswith("/v1/"):
                assert {"ApiKey": []} in op.get("security", []), f"{method.upper()} {path}"
