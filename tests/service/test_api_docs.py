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


@pytest.mark.skipif(CHROMIUM is None, reason="no headless Chromium on this machine (apt-get install chromium)")
def test_try_it_out_uploads_a_scene_and_shows_the_result_headers(tmp_path: Path):
    """Issue 14: on the offline /docs page (every request outside the server refused), "Try it out"
    on POST /v1/undistort with the documented JSON scene example, then "Execute": the page shows a
    200 with the result's headers (HDF5, estimator, job id), and that job exists on the server.
    ``HIMO_SCREENSHOT_DIR=docs/img`` also writes docs/img/api_try_it_out.png."""
    import json
    import os
    import shutil
    import socket
    import urllib.request

    import uvicorn

    from tests.cdp import Browser

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    app = create_app(Settings(estimator="rigid"), grpc_port=None)
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    t = threading.Thread(target=server.run, daemon=True)
    t.start()
    op = "#operations-undistort-undistort_v1_undistort_post"
    try:
        deadline = time.monotonic() + 60
        while not server.started and time.monotonic() < deadline:
            time.sleep(0.05)
        assert server.started
        with Browser(CHROMIUM, tmp_path / "profile", extra_args=(
                "--proxy-server=http://127.0.0.1:9", "--proxy-bypass-list=127.0.0.1")) as b:
            b.open(f"http://127.0.0.1:{port}/docs")
            b.wait_for(f"!!document.querySelector('{op}')")
            b.evaluate(f"(document.querySelector('{op} .opblock-summary-control') || "
                       f"document.querySelector('{op} .opblock-summary')).click(), true")
            b.wait_for(f"!!document.querySelector('{op} .try-out__btn')")
            b.evaluate(f"document.querySelector('{op} .try-out__btn').click(), true")
            b.wait_for(f"!!document.querySelector('{op} .opblock-section-request-body select')")
            # the request body's media type: the JSON scene (React reads the value through its setter)
            b.evaluate(f"""(() => {{
              const sel = document.querySelector('{op} .opblock-section-request-body select');
              Object.getOwnPropertyDescriptor(HTMLSelectElement.prototype, 'value').set.call(sel, 'application/json');
              sel.dispatchEvent(new Event('change', {{bubbles: true}}));
              return true; }})()""")
            body = b.wait_for(f"(document.querySelector('{op} textarea') || {{}}).value")
            assert json.loads(body)["frames"], body[:500]  # the documented example scene
            b.evaluate(f"document.querySelector('{op} .execute').click(), true")
            status = b.wait_for(f"(document.querySelector('{op} .live-responses-table tbody .response-col_status') "
                                "|| {}).innerText", timeout_s=180)
            shown = " ".join(b.evaluate(f"document.querySelector('{op} .live-responses-table').innerText").split())
            assert status.strip() == "200", shown[:2000]
            assert "content-type: application/x-hdf5" in shown and "x-himo-estimator: rigid" in shown, shown
            job_id = shown.split("x-himo-job-id:")[1].split()[0]
            shot = b.screenshot(tmp_path / "try.png", top=f"{op}", bottom=f"{op} .live-responses-table")
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/v1/jobs/{job_id}", timeout=60) as r:
            job = json.loads(r.read())
        assert job["state"] == "succeeded" and job["params"]["estimator"] == "rigid", job
        assert shot.stat().st_size > 10_000
        if os.environ.get("HIMO_SCREENSHOT_DIR"):
            shutil.copyfile(shot, Path(os.environ["HIMO_SCREENSHOT_DIR"]) / "api_try_it_out.png")
    finally:
        server.should_exit = True
        t.join(30)
