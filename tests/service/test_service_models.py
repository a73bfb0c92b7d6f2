"""Serving the ``seflowpp`` model (issue 12): GET /v1/models, readiness, the model metric, the
estimator over REST and gRPC, the refused ``model`` option, start-up checks of a missing or corrupt
HIMO_MODEL (one line, exit status 2), and a real Redis + Celery worker whose result equals
``himo undistort --estimator seflowpp`` with the same model file.

The model is a real network with seeded random weights (tests/service/test_seflowpp_estimator.py's
:func:`make_model_files`), not a mock. The two tests on a real Redis + Celery worker are marked
``slow`` (a redis-server, ``himo serve`` and a worker start: ~40 s on a busy 2-core machine), like
tests/e2e/test_service_cluster.py."""

from __future__ import annotations

import hashlib
import os
import re
import subprocess
import sys
from pathlib import Path

import httpx
import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("onnxruntime")

from fastapi.testclient import TestClient  # noqa: E402

from himo_lib.io import wire  # noqa: E402
from himo_lib.errors import ConfigError  # noqa: E402
from himo_lib.estimators import build_estimator  # noqa: E402
from himo_lib.pipeline import undistort_frame, undistort_scene  # noqa: E402
from himo_lib.sim import simulate  # noqa: E402
from services.api.app import create_app  # noqa: E402
from services.config import Settings, env_help  # noqa: E402
from services.devcluster import HIMO, REDIS, Cluster, until  # noqa: E402

from .test_seflowpp_estimator import session_model_files  # noqa: E402

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def model_files(tmp_path_factory):
    return session_model_files(tmp_path_factory)


@pytest.fixture(scope="module")
def corrupt(tmp_path_factory):
    p = tmp_path_factory.mktemp("corrupt") / "broken.onnx"
    p.write_bytes(b"\x08\x07not an onnx model" * 50)
    return p


@pytest.fixture(scope="module")
def scene():
    return simulate("av2", frames=3, seed=21, column_scale=0.05)


@pytest.fixture(scope="module")
def client(model_files):
    _, onnx = model_files
    app = create_app(Settings(estimator="rigid", model=str(onnx), model_backend="onnx"), grpc_port=None)
    with TestClient(app) as c:
        yield c


def _sha256(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def test_models_lists_the_served_model_without_server_paths(client, model_files):
    _, onnx = model_files
    r = client.get("/v1/models")
    assert r.status_code == 200, r.text
    (m,) = r.json()["models"]
    assert m["estimator"] == "seflowpp" and m["backend"] == "onnx"
    assert m["version"] == _sha256(onnx) and m["file"] == onnx.name
    assert m["preset"] == "custom" and m["parameters"] > 1000 and m["trained_on"].startswith("random")
    assert str(onnx.parent) not in r.text  # never the server's path
    assert "/v1/models" in client.get("/openapi.json").json()["paths"]


def test_readyz_and_metrics_name_the_model(client, model_files):
    _, onnx = model_files
    r = client.get("/readyz")
    assert r.status_code == 200, r.text
    assert r.json()["checks"]["model"]["ok"] and onnx.name in r.json()["checks"]["model"]["detail"]
    text = client.get("/metrics").text
    line = re.search(r"^himo_model_info\{(.*)\} 1\.0$", text, re.M)
    assert line, text[-2000:]
    labels = dict(re.findall(r'(\w+)="([^"]*)"', line.group(1)))
    assert labels == {"name": onnx.stem, "version": _sha256(onnx), "backend": "onnx", "preset": "custom"}


def test_undistort_with_seflowpp_uses_the_model_loaded_at_start(client, model_files, scene):
    _, onnx = model_files
    disp = client.app.state.dispatcher
    served = disp.model.flow_model
    r = client.post("/v1/undistort", params={"estimator": "seflowpp", "wait": 120},
                    content=wire.encode_scene(scene, wire.ARRAYS), headers={"content-type": wire.ARRAYS})
    assert r.status_code == 200, r.text
    arrays, meta = wire.decode_result(r.content, wire.ARRAYS)
    assert meta["estimator"] == "seflowpp"
    lib = undistort_scene(scene, build_estimator("seflowpp", model=str(onnx), backend="onnx"))
    for fr in lib.frames:
        np.testing.assert_array_equal(arrays[fr.key]["flow_est"], fr.flow_est)
        np.testing.assert_array_equal(arrays[fr.key]["lidar_undistorted"], fr.points_undistorted)
    # the job ran on the network loaded when the API started, not a copy loaded for the request
    assert disp.env.estimator("seflowpp").flow_model is served


@pytest.mark.parametrize("option, words", [("model=/etc/passwd", "'model'"), ("backend=torch", "'backend'"),
                                           ("device=cuda", "'device'")])
def test_options_a_request_may_not_choose(client, scene, option, words):
    r = client.post("/v1/undistort", params={"estimator": "seflowpp", "option": option},
                    content=wire.encode_scene(scene, wire.ARRAYS), headers={"content-type": wire.ARRAYS})
    assert r.status_code == 422, r.text
    p = r.json()
    assert p["field"] == "option" and words in p["detail"] and p["fix"]
    assert "passwd" not in (p.get("fix") or "")


def test_a_deployment_without_a_model(monkeypatch, scene, tmp_path):
    import services.config as config

    monkeypatch.setattr(config, "SHIPPED_MODEL", tmp_path / "absent.onnx")
    with TestClient(create_app(Settings(estimator="rigid"), grpc_port=None)) as c:
        assert c.get("/v1/models").json() == {"models": []}
        assert "model" not in c.get("/readyz").json()["checks"]
        r = c.post("/v1/undistort", params={"estimator": "seflowpp"}, content=wire.encode_scene(scene, wire.ARRAYS),
                   headers={"content-type": wire.ARRAYS})
        assert r.status_code == 422 and "serves no seflowpp model" in r.json()["detail"], r.text


def test_readyz_is_503_with_the_reason_while_the_model_is_not_loaded(corrupt, scene):
    with TestClient(create_app(Settings(estimator="seflowpp", model=str(corrupt)), grpc_port=None)) as c:
        r = c.get("/readyz")
        assert r.status_code == 503
        chk = r.json()["checks"]["model"]
        assert not chk["ok"] and "broken.onnx" in chk["detail"] and "not a readable ONNX model" in chk["detail"]
        r = c.post("/v1/undistort", content=wire.encode_scene(scene, wire.ARRAYS), headers={"content-type": wire.ARRAYS})
        assert r.status_code == 422 and "did not load" in r.json()["detail"], r.text
        assert c.get("/v1/models").json() == {"models": []}


def test_settings_check_the_model(monkeypatch, model_files, tmp_path):
    import services.config as config

    for k in ("HIMO_MODEL", "HIMO_MODEL_BACKEND", "HIMO_ESTIMATOR"):
        monkeypatch.delenv(k, raising=False)
    assert "HIMO_MODEL " in env_help() and "HIMO_MODEL_BACKEND" in env_help()
    monkeypatch.setenv("HIMO_MODEL", str(tmp_path / "gone.onnx"))
    with pytest.raises(ConfigError, match=r"HIMO_MODEL=.*gone\.onnx.*no model file"):
        Settings.from_env()
    monkeypatch.setenv("HIMO_MODEL", str(model_files[1]))
    monkeypatch.setenv("HIMO_MODEL_BACKEND", "tensorrt")
    with pytest.raises(ConfigError, match="HIMO_MODEL_BACKEND"):
        Settings.from_env()
    monkeypatch.setenv("HIMO_MODEL_BACKEND", "ONNX")
    s = Settings.from_env()
    assert s.model_backend == "onnx" and s.model_path() == str(model_files[1]) and s.serves_model_strictly()
    monkeypatch.delenv("HIMO_MODEL")
    monkeypatch.setattr(config, "SHIPPED_MODEL", tmp_path / "absent.onnx")
    monkeypatch.setenv("HIMO_ESTIMATOR", "seflowpp")
    with pytest.raises(ConfigError, match="HIMO_ESTIMATOR=seflowpp: no model file at .*absent.onnx; set HIMO_MODEL"):
        Settings.from_env()


def _one_line_exit_2(argv: list[str], env: dict) -> str:
    out = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=180, cwd=REPO)
    err = out.stderr.strip()
    assert out.returncode == 2, (out.returncode, out.stdout[-2000:], err[-4000:])
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    return err


def test_worker_and_serve_refuse_to_start_on_a_corrupt_model(corrupt, tmp_path):
    env = {**os.environ, "HIMO_MODEL": str(corrupt), "HIMO_ESTIMATOR": "seflowpp", "PYTHONUNBUFFERED": "1"}
    env.pop("HIMO_REDIS_URL", None)
    url = "redis://127.0.0.1:6379/14"  # never reached: the check comes first
    # (python -m services.worker.celery_app, what devcluster runs: the slow test below)
    err = _one_line_exit_2([HIMO, "worker", "--redis-url", url], env)
    assert err.startswith("himo worker: configuration error: HIMO_MODEL=") and "broken.onnx" in err
    assert "not a readable ONNX model" in err
    err = _one_line_exit_2([HIMO, "serve", "--port", "0", "--grpc-port", "-1"],
                           {**env, "HIMO_MODEL": str(tmp_path / "missing.onnx")})
    assert err.startswith("himo serve: configuration error: HIMO_MODEL=") and "missing.onnx" in err


def test_grpc_stream_names_seflowpp(model_files, scene, monkeypatch):
    """A gRPC stream may name seflowpp (the process's model: HIMO_MODEL) like any estimator."""
    from tests.service.test_grpc import _LoopThread
    from services.grpc import client as grpc_client
    from services.grpc.server import start_grpc_server

    _, onnx = model_files
    monkeypatch.setenv("HIMO_MODEL", str(onnx))
    lt = _LoopThread()
    try:
        handle = lt.run(start_grpc_server(0, host="127.0.0.1", compute_workers=1), timeout=60)
        try:
            items = list(grpc_client.stream_scene(scene, f"127.0.0.1:{handle.port}", mode="centred",
                                                  estimator="seflowpp"))
        finally:
            lt.run(handle.stop(2.0))
    finally:
        lt.close()
    est = build_estimator("seflowpp", model=str(onnx))
    assert [i.seq for i in items] == list(range(len(scene)))
    for it in items:
        ref = undistort_frame(scene, it.seq, est)
        np.testing.assert_allclose(it.result.flow_est, ref.flow_est, rtol=0, atol=1e-6)
        np.testing.assert_allclose(it.result.points_undistorted, ref.points_undistorted, rtol=0, atol=1e-6)


# ----------------------------------------------------------------------------- real Redis + Celery
@pytest.fixture
def _dump_logs_on_failure(request):
    """Print the logs of every process a failed test started (redis-server, API, worker)."""
    before = len(Cluster.registry)
    failed = request.session.testsfailed
    yield
    if request.session.testsfailed > failed:
        for c in Cluster.registry[before:]:
            print(f"\n===== logs of the cluster in {c.tmp} =====\n{c.logs()}")


@pytest.mark.slow
@pytest.mark.skipif(REDIS is None, reason="redis-server not installed")
def test_celery_worker_result_equals_himo_undistort(model_files, scene, tmp_path, _dump_logs_on_failure):
    """`himo serve` + one `himo worker` on our own redis-server, HIMO_ESTIMATOR=seflowpp: the worker
    loads the model at start (readiness names its sha256), and the result equals the file
    `himo undistort --estimator seflowpp -O model=... -O backend=onnx` writes."""
    from himo_lib.io.h5 import read_result_arrays, write_scene

    _, onnx = model_files
    env = {"HIMO_ESTIMATOR": "seflowpp", "HIMO_MODEL": str(onnx), "HIMO_MODEL_BACKEND": "onnx",
           "HIMO_TASK_TIME_LIMIT_S": "300"}
    c = Cluster(tmp_path / "cluster", env=env)
    try:
        c.redis.start()
        c.start_api()
        c.start_worker("m")
        c.ready(1)
        checks = httpx.get(c.url + "/readyz", timeout=15).json()["checks"]
        assert checks["model"]["ok"] and _sha256(onnx)[:12] in checks["model"]["detail"], checks
        assert checks["estimator"]["ok"]
        ws = [w for w in c.redis.client().mget(c.redis.client().keys("himo:worker:*")) if w]
        assert ws and all(_sha256(onnx).encode() in w for w in ws)
        (m,) = httpx.get(c.url + "/v1/models", timeout=15).json()["models"]
        assert m["version"] == _sha256(onnx)
        src = tmp_path / "scene.h5"
        write_scene(scene, src)
        r = httpx.post(c.url + "/v1/undistort", params={"wait": 240}, content=src.read_bytes(),
                       headers={"content-type": wire.HDF5}, timeout=300)
        assert r.status_code == 200, r.text
        arrays, meta = wire.decode_result(r.content, wire.HDF5)
        assert meta["estimator"] == "seflowpp"
        refused = httpx.post(c.url + "/v1/undistort", params={"option": "model=/etc/hostname"},
                             content=src.read_bytes(), headers={"content-type": wire.HDF5}, timeout=60)
        assert refused.status_code == 422 and refused.json()["field"] == "option"
    finally:
        c.stop()
    out = tmp_path / "cli.h5"
    cli_env = {k: v for k, v in os.environ.items() if not k.startswith("HIMO_")}
    run = subprocess.run([HIMO, "undistort", str(src), "-o", str(out), "--estimator", "seflowpp",
                          "-O", f"model={onnx}", "-O", "backend=onnx"], env=cli_env, capture_output=True,
                         text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-4000:]
    flows, und = read_result_arrays(out, "flow_est"), read_result_arrays(out, "lidar_undistorted")
    assert set(flows) == {f.key for f in scene.frames}
    for key in flows:
        np.testing.assert_array_equal(arrays[key]["flow_est"], flows[key])
        np.testing.assert_array_equal(arrays[key]["lidar_undistorted"], und[key])


@pytest.mark.slow
@pytest.mark.skipif(REDIS is None, reason="redis-server not installed")
def test_celery_worker_with_a_corrupt_model_exits_2(corrupt, tmp_path, _dump_logs_on_failure):
    """A worker started against a running Redis with a corrupt HIMO_MODEL: status 2 and one line,
    no pool child and no crash loop."""
    c = Cluster(tmp_path / "cluster", env={"HIMO_ESTIMATOR": "seflowpp", "HIMO_MODEL": str(corrupt)})
    try:
        c.redis.start()
        p = c.start_worker("bad")
        until(lambda: p.poll() is not None, 120, "the worker to exit")
        assert p.returncode == 2
        log = (c.tmp / "worker-bad.log").read_text().strip()
        assert len(log.splitlines()) == 1 and "Traceback" not in log, log
        assert log.startswith("himo worker: configuration error: HIMO_MODEL=") and "broken.onnx" in log
        c.workers.pop("bad")
    finally:
        c.stop()
