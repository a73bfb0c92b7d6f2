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
from himo_lib import wire
from himo_lib.types import FrameResult, SceneResult
import numpy as np
r = SceneResult("s", "none", 0.1, (FrameResult("0", np.zeros((2, 3), np.float32), np.zeros((2, 3), np.float32),
                                              np.zeros((2, 3), np.float32)),))
back = services.client.result_from_bytes(wire.encode_result(r, wire.ARRAYS), wire.ARRAYS)
assert back.frames[0].comp_dis.shape == (2, 3) and back.estimator == "none"
print("ok")
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         cwd=Path(__file__).resolve().parents[1])
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-3000:]
