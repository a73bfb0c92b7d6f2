"""The Python client: typed results against a real server (uvicorn), and a light import."""

from __future__ import annotations

import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("fastapi")
import uvicorn  # noqa: E402

from himo_lib.estimators import build_estimator  # noqa: E402
from himo_lib.io.h5 import write_scene  # noqa: E402
from himo_lib.pipeline import undistort_scene  # noqa: E402
from himo_lib.sim import simulate  # noqa: E402
from services.api.app import create_app  # noqa: E402
from services.client import HimoAPIError, HimoClient  # noqa: E402
from services.config import Settings  # noqa: E402


@pytest.fixture(scope="module")
def url():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    app = create_app(Settings(estimator="rigid"), grpc_port=None)
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    t = threading.Thread(target=server.run, daemon=True)
    t.start()
    deadline = time.monotonic() + 120
    while not server.started and time.monotonic() < deadline:
        time.sleep(0.05)
    assert server.started, "uvicorn did not start"
    yield f"http://127.0.0.1:{port}"
    server.should_exit = True
    t.join(30)


@pytest.fixture(scope="module")
def scene():
    return simulate("av2", frames=3, seed=6, column_scale=0.15)


def _same(a, b):
    assert [f.key for f in a.frames] == [f.key for f in b.frames]
    for x, y in zip(a.frames, b.frames):
        np.testing.assert_array_equal(x.comp_dis, y.comp_dis)
        np.testing.assert_array_equal(x.points_undistorted, y.points_undistorted)
        np.testing.assert_array_equal(x.flow_est, y.flow_est)


def test_undistort_scene_returns_the_library_s_scene_result(url, scene, tmp_path: Path):
    ref = undistort_scene(scene, "rigid")
    with HimoClient(url) as c:
        got = c.undistort_scene(scene)
        assert got.estimator == "rigid" and got.scene_id == scene.scene_id
        assert got.sensor_period_s == pytest.approx(scene.sensor_period_s)
        _same(got, ref)
        h5 = write_scene(scene, tmp_path / "s.h5").read_bytes()  # .h5 bytes in, typed result out
        _same(c.undistort_scene(h5), ref)
        opts = {"max_speed_mps": 4.0, "axis_sweep": False}
        _same(c.undistort_scene(scene, options=opts), undistort_scene(scene, build_estimator("rigid", **opts)))
        with pytest.raises(HimoAPIError) as ei:
            c.undistort_scene(scene, options={"voxel_m": -1})
        assert ei.value.status == 422 and "voxel_m" in str(ei.value)


def test_the_client_imports_no_server_or_science_package():
    """services.client and the gRPC client need numpy, urllib3 / grpcio and himo_lib's types and
    codec only: importing them with scipy, numba, FastAPI, Celery, torch, click … unavailable works."""
    code = """
import sys
BLOCK = {"scipy", "numba", "fastapi", "starlette", "celery", "kombu", "torch", "onnxruntime", "click",
         "matplotlib", "pyarrow", "hdbscan", "dufomap", "sklearn", "redis", "uvicorn"}
class Block:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCK:
            raise ImportError(f"blocked: {name}")
        return None
sys.meta_path.insert(0, Block())
import services.client, services.grpc.client
from himo_lib.io import wire
from himo_lib.types import FrameResult, SceneResult
import numpy as np
r = SceneResult("s", "none", 0.1, (FrameResult("0", np.zeros((2, 3), np.float32), np.zeros((2, 3), np.float32),
                                              np.zeros((2, 3), np.float32)),))
back = services.client.result_from_bytes(wire.encode_result(r, wire.ARRAYS), wire.ARRAYS)
assert back.frames[0].comp_dis.shape == (2, 3) and back.estimator == "none"
print("ok")
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         cwd=Path(__file__).resolve().parents[2])
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-3000:]


#: packages the client install must not bring (the library's and the server's)
HEAVY = {"scipy", "numba", "llvmlite", "pyarrow", "matplotlib", "dufomap", "hdbscan", "fast-hdbscan", "click",
         "fastapi", "uvicorn", "celery", "redis", "kombu", "torch", "onnxruntime", "scikit-learn", "rerun-sdk"}

LIGHT_SCRIPT = """
import sys
import numpy as np
from services.client import HimoClient
import services.grpc.client  # the streaming client imports too
h5 = open(sys.argv[2], "rb").read()
with HimoClient(sys.argv[1]) as c:
    r = c.undistort_scene(h5)
np.savez(sys.argv[3], estimator=r.estimator, **{"f" + f.key: f.comp_dis for f in r.frames})
"""


@pytest.mark.slow
def test_a_fresh_venv_with_only_the_client_extra_runs_the_client(url, scene, tmp_path: Path):
    """Issue 14: ``pip install -e '.[client]'`` in a fresh venv (no system packages) brings numpy,
    h5py, urllib3, grpcio and protobuf only; its client gets, from a server of the full install, the
    library's result; its ``himo`` command says what to install instead of a traceback."""
    import json
    import os

    root = Path(__file__).resolve().parents[2]
    env_dir = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(env_dir)], check=True, timeout=300)
    py = env_dir / "bin" / "python"
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    r = subprocess.run([str(py), "-m", "pip", "install", "--quiet", "-e", f"{root}[client]"],
                       capture_output=True, text=True, timeout=900, env=env, cwd=tmp_path)
    if r.returncode != 0 and ("No matching distribution" in r.stderr or "Could not find a version" in r.stderr):
        pytest.skip(f"no package index reachable for the fresh venv: {r.stderr[-300:]}")
    assert r.returncode == 0, r.stderr[-3000:]
    listed = subprocess.run([str(py), "-m", "pip", "list", "--format", "json"], capture_output=True,
                            text=True, timeout=120, env=env, check=True)
    names = {p["name"].lower().replace("_", "-") for p in json.loads(listed.stdout)}
    assert {"numpy", "h5py", "urllib3", "grpcio", "protobuf", "himo"} <= names
    assert not names & HEAVY, f"the client install brought {sorted(names & HEAVY)}"

    h5 = write_scene(scene, tmp_path / "s.h5")
    out = tmp_path / "got.npz"
    run = subprocess.run([str(py), "-c", LIGHT_SCRIPT, url, str(h5), str(out)], capture_output=True,
                         text=True, timeout=300, env=env, cwd=tmp_path)
    assert run.returncode == 0, run.stderr[-3000:]
    got = np.load(out)
    ref = undistort_scene(scene, "rigid")
    assert str(got["estimator"]) == "rigid"
    for f in ref.frames:
        np.testing.assert_array_equal(got["f" + f.key], f.comp_dis)

    cli = subprocess.run([str(env_dir / "bin" / "himo"), "--help"], capture_output=True, text=True,
                         timeout=120, env=env, cwd=tmp_path)
    assert cli.returncode == 2 and "pip install 'himo[lib]'" in cli.stderr, cli.stderr[-2000:]
    assert "Traceback" not in cli.stderr
