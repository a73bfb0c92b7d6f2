"""``file``: another model's flow read from the scene file (issue 14 item 2)."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from himo_lib.cli import main
from himo_lib.errors import ConfigError, InputError
from himo_lib.estimators import build_estimator, window
from himo_lib.io.h5 import read_result_arrays, read_scene, write_scene
from himo_lib.motion import next_T_cur, residual_from_full_flow
from himo_lib.sim import simulate


@pytest.fixture()
def scene_file(tmp_path):
    """A simulated scene whose frames carry a SeFlow++-style full-flow dataset (here: its GT flow)."""
    sc = simulate(rig="av2", frames=3, seed=4, column_scale=0.25)
    path = write_scene(sc, tmp_path / "scene.h5")
    with h5py.File(path, "r+") as h:
        for f in sc.frames:
            h[f.key].create_dataset("seflowpp_best", data=f.gt.flow.astype(np.float32))
    return path


def _run(*args):
    return CliRunner().invoke(main, list(map(str, args)))


def test_a_models_full_flow_gives_what_the_gt_oracle_gives(scene_file, tmp_path):
    for spec in (["--estimator", "file", "--flow-key", "seflowpp_best"], ["-e", "file:seflowpp_best"]):
        r = _run("undistort", scene_file, "-o", tmp_path / "f.h5", *spec)
        assert r.exit_code == 0, r.output
        assert _run("undistort", scene_file, "-o", tmp_path / "g.h5", "-e", "gt").exit_code == 0
        got, ref = read_result_arrays(tmp_path / "f.h5"), read_result_arrays(tmp_path / "g.h5")
        assert set(got) == set(ref)
        for k in ref:
            np.testing.assert_array_equal(got[k], ref[k])
        assert max(np.abs(v).max() for v in ref.values()) > 0.1  # something moved
    ev = _run("eval", scene_file, "--result", tmp_path / "f.h5", "--json")
    assert ev.exit_code == 0 and '"cde"' in ev.output


def test_residual_kind_and_a_frame_without_the_dataset(scene_file):
    sc = read_scene(scene_file)
    with h5py.File(scene_file, "r+") as h:
        f0 = sc.frames[0]
        h[f0.key].create_dataset("resid", data=residual_from_full_flow(f0, f0.gt.flow, next_T_cur(sc, 0)))
    est = build_estimator("file", path=str(scene_file), flow_key="resid", flow_kind="residual")
    full = build_estimator("file", path=str(scene_file), flow_key="seflowpp_best")
    np.testing.assert_allclose(est.estimate(window(sc, 0)).residual_flow, full.estimate(window(sc, 0)).residual_flow,
                               atol=1e-5)
    out = est.estimate(window(sc, 1))  # frame 1 has no 'resid': pose flow only, no object correction
    assert not out.residual_flow.any() and not out.dynamic.any()


def test_bad_datasets_and_options_are_named(scene_file, tmp_path):
    sc = read_scene(scene_file)
    with h5py.File(scene_file, "r+") as h:
        h[sc.frames[0].key].create_dataset("short", data=np.zeros((5, 3), np.float32))
        bad = np.zeros((sc.frames[0].num_points, 3), np.float32)
        bad[3] = np.nan
        h[sc.frames[0].key].create_dataset("nan", data=bad)
    with pytest.raises(InputError) as exc:
        build_estimator("file", path=str(scene_file), flow_key="short").estimate(window(sc, 0))
    assert exc.value.field == f"{sc.frames[0].key}/short" and "points" in exc.value.problem
    with pytest.raises(InputError, match="NaN"):
        build_estimator("file", path=str(scene_file), flow_key="nan").estimate(window(sc, 0))
    with pytest.raises(ConfigError, match="flow_key"):
        build_estimator("file", path=str(scene_file))
    with pytest.raises(ConfigError, match="flow_kind"):
        build_estimator("file", path=str(scene_file), flow_key="x", flow_kind="partial")
    with pytest.raises(ConfigError, match="not a file"):
        build_estimator("file", path=str(tmp_path / "missing.h5"), flow_key="x")
    r = _run("undistort", scene_file, "-o", tmp_path / "x.h5", "-e", "file", "--flow-key", "short")
    assert r.exit_code == 2 and "short" in r.output and not (tmp_path / "x.h5").exists()
    r = _run("undistort", scene_file, "-o", tmp_path / "x.h5", "-e", "rigid", "--flow-key", "k")
    assert r.exit_code == 2 and "--flow-key" in r.output


def test_over_rest_an_uploaded_or_server_side_scene_brings_its_own_flow(scene_file, tmp_path):
    """REST: an HDF5 upload (or a server-side .h5 source) holding ``<frame>/seflowpp_best`` with
    estimator=file, option flow_key: the result equals the GT oracle's; ``path`` is refused (the
    flow is read from the scene sent, never from a file a request names), and so is an input that
    is not an HDF5 file."""
    from fastapi.testclient import TestClient

    from himo_lib.io import wire
    from himo_lib.pipeline import undistort_scene
    from services.api.app import create_app
    from services.config import Settings

    scene = read_scene(scene_file)
    ref = undistort_scene(scene, "gt")
    body = scene_file.read_bytes()
    app = create_app(Settings(estimator="rigid", data_roots=(str(tmp_path),)), grpc_port=None)
    with TestClient(app) as c:
        def post(content, ctype, **params):
            return c.post("/v1/undistort", content=content, headers={"content-type": ctype, "accept": wire.ARRAYS},
                          params={"wait": 120, **params})

        r = post(body, wire.HDF5, estimator="file", option=["flow_key=seflowpp_best"])
        assert r.status_code == 200, r.text
        assert r.headers["x-himo-estimator"] == "file"
        arrays, _ = wire.decode_result(r.content, wire.ARRAYS)
        for fr in ref.frames:
            np.testing.assert_array_equal(arrays[fr.key]["comp_dis"], fr.comp_dis)
        assert max(np.abs(fr.comp_dis).max() for fr in ref.frames) > 0.1
        # a server-side source: the same
        job = c.post("/v1/jobs", json={"source": str(scene_file), "estimator": "file",
                                       "options": {"flow_key": "seflowpp_best"}, "response_encoding": wire.ARRAYS})
        assert job.status_code == 202, job.text
        got = c.get(f"/v1/jobs/{job.json()['id']}/result", params={"wait": 120})
        deadline = __import__("time").monotonic() + 120
        while got.status_code == 409 and __import__("time").monotonic() < deadline:
            __import__("time").sleep(0.2)
            got = c.get(f"/v1/jobs/{job.json()['id']}/result")
        assert got.status_code == 200, got.text
        arrays, _ = wire.decode_result(got.content, wire.ARRAYS)
        for fr in ref.frames:
            np.testing.assert_array_equal(arrays[fr.key]["comp_dis"], fr.comp_dis)
        # refused, naming what to change
        bad = post(body, wire.HDF5, estimator="file", option=["flow_key=seflowpp_best", f"path={scene_file}"])
        assert bad.status_code == 422 and "path" in bad.json()["detail"] and "never from a file" in bad.json()["detail"]
        bad = post(body, wire.HDF5, estimator="file")
        assert bad.status_code == 422 and "flow_key" in bad.json()["detail"], bad.text
        bad = post(wire.encode_scene(scene, wire.ARRAYS), wire.ARRAYS, estimator="file", option=["flow_key=x"])
        assert bad.status_code == 422 and bad.json()["field"] == "estimator" and "HDF5" in bad.json()["detail"]
        # a dataset of the wrong shape: the job fails naming it
        with h5py.File(scene_file, "r+") as h:
            k = sorted(h.keys())[1]
            del h[k]["seflowpp_best"]
            h[k].create_dataset("seflowpp_best", data=np.zeros((3, 3), np.float32))
        bad = post(scene_file.read_bytes(), wire.HDF5, estimator="file", option=["flow_key=seflowpp_best"])
        assert bad.status_code == 422 and "seflowpp_best" in bad.text and "(3, 3)" in bad.text, bad.text


def test_a_flow_dataset_that_would_read_another_file_or_inflate_is_refused(scene_file, tmp_path):
    """The flow dataset is read only when it is a plain (N, 3) array of the file itself: an
    external link, a virtual dataset or a shape other than the frame's is an InputError naming
    it, before a byte is read (the bytes of an upload are opened on a worker)."""
    sc = read_scene(scene_file)
    k, n = sc.frames[0].key, sc.frames[0].num_points
    secret = tmp_path / "secret.h5"  # another file on the server, shaped like the frame's flow
    with h5py.File(secret, "w") as h:
        h.create_dataset("x", data=np.full((n, 3), 7.0, np.float32))
    cases = {
        "external": lambda g: g.__setitem__("seflowpp_best", h5py.ExternalLink(str(secret), "x")),
        "soft": lambda g: g.__setitem__("seflowpp_best", h5py.SoftLink(f"/{k}/lidar")),
        "virtual": lambda g: g.create_virtual_dataset(
            "seflowpp_best", _layout(h5py, str(secret), n)),
        "huge": lambda g: g.create_dataset("seflowpp_best", shape=(10 ** 9, 3), dtype=np.float32,
                                          chunks=(1 << 16, 3), compression="gzip"),
    }
    for name, make in cases.items():
        path = tmp_path / f"{name}.h5"
        path.write_bytes(scene_file.read_bytes())
        with h5py.File(path, "r+") as h:
            del h[k]["seflowpp_best"]
            make(h[k])
        est = build_estimator("file", path=str(path), flow_key="seflowpp_best")
        with pytest.raises(InputError) as ei:
            est.estimate(window(sc, 0))
        assert f"{k}/seflowpp_best" in str(ei.value), (name, str(ei.value))


def _layout(h5py, src: str, n: int):
    layout = h5py.VirtualLayout(shape=(n, 3), dtype=np.float32)
    layout[:] = h5py.VirtualSource(src, "x", shape=(n, 3))
    return layout
