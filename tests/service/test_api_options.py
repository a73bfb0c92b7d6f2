"""Estimator options over REST: typed and checked like the CLI's, carried by the job, part of the
content-addressed keys (a request with other options is not answered from another's result)."""

from __future__ import annotations

import numpy as np
import pytest
from fastapi.testclient import TestClient

from himo_lib.io import wire
from himo_lib.estimators import build_estimator
from himo_lib.pipeline import undistort_scene
from himo_lib.sim import simulate
from services.api.app import create_app
from services.config import Settings


@pytest.fixture(scope="module")
def client():
    with TestClient(create_app(Settings(estimator="rigid"), grpc_port=None)) as c:
        yield c


@pytest.fixture(scope="module")
def scene():
    return simulate("av2", frames=2, seed=8, column_scale=0.1)


def _post(c, scene, **params):
    return c.post("/v1/undistort", content=wire.encode_scene(scene, wire.ARRAYS), params={"wait": 120, **params},
                  headers={"content-type": wire.ARRAYS})


def test_options_reach_the_estimator_and_the_keys(client, scene):
    opts = {"voxel_m": 0.9, "axis_sweep": False, "icp_iters": 2}
    ref = undistort_scene(scene, build_estimator("rigid", **opts))
    base = undistort_scene(scene, "rigid")
    r = _post(client, scene, option=["voxel_m=0.9", "axis_sweep=false", "icp_iters=2"])
    assert r.status_code == 200, r.text
    arrays, _ = wire.decode_result(r.content, wire.ARRAYS)
    for fr in ref.frames:
        np.testing.assert_array_equal(arrays[fr.key]["comp_dis"], fr.comp_dis)
    job = client.get(f"/v1/jobs/{r.headers['x-himo-job-id']}").json()
    assert job["params"]["estimator_options"] == opts
    # the same scene without options: its own result (the options are part of the output keys)
    r2 = _post(client, scene)
    assert r2.status_code == 200
    arrays2, _ = wire.decode_result(r2.content, wire.ARRAYS)
    for fr in base.frames:
        np.testing.assert_array_equal(arrays2[fr.key]["comp_dis"], fr.comp_dis)
    assert "estimator_options" not in client.get(f"/v1/jobs/{r2.headers['x-himo-job-id']}").json()["params"]


@pytest.mark.parametrize("option, words", [
    (["voxel=1"], ("voxel", "voxel_m")),
    (["voxel_m=-1"], ("voxel_m", "> 0")),
    (["icp_iters=many"], ("icp_iters", "whole number")),
    (["voxel_m"], ("key=value",)),
    (["threads=8"], ("threads", "server decides")),  # the operator's cores, not a request's
    (["threads=1000"], ("threads", "at most 64")),
])
def test_bad_options_are_a_422_naming_the_option(client, scene, option, words):
    r = _post(client, scene, option=option)
    assert r.status_code == 422, r.text
    body = r.json()
    assert body["field"] == "option" and all(w in body["detail"] for w in words), body


def test_options_for_an_estimator_without_any_and_the_file_estimator(client, scene):
    r = _post(client, scene, estimator="none", option=["voxel_m=1"])
    assert r.status_code == 422 and "no options" in r.json()["detail"]
    r = _post(client, scene, estimator="file")  # no flow_key
    assert r.status_code == 422 and r.json()["field"] == "option" and "flow_key" in r.json()["detail"], r.text
    r = _post(client, scene, estimator="file", option=["flow_key=seflowpp_best"])  # arrays carry no flow datasets
    assert r.status_code == 422 and r.json()["field"] == "estimator" and "HDF5" in r.json()["detail"], r.text
    r = _post(client, scene, estimator="file", option=["flow_key=k", "path=/etc/passwd"])
    assert r.status_code == 422 and "never from a file" in r.json()["detail"], r.text


def test_the_operator_s_estimator_options_are_the_base_of_every_request(scene):
    """HIMO_ESTIMATOR_OPTIONS: the default estimator's options for every request (a request's own
    options win; they are part of the job's parameters, hence of its result keys), including
    ``threads``, which a request may not set itself."""
    settings = Settings(estimator="rigid", estimator_options="threads=1,voxel_m=0.9,axis_sweep=false")
    with TestClient(create_app(settings, grpc_port=None)) as c:
        r = _post(c, scene)
        assert r.status_code == 200, r.text
        job = c.get(f"/v1/jobs/{r.headers['x-himo-job-id']}").json()
        assert job["params"]["estimator_options"] == {"threads": 1, "voxel_m": 0.9, "axis_sweep": False}
        ref = undistort_scene(scene, build_estimator("rigid", voxel_m=0.9, axis_sweep=False))
        arrays, _ = wire.decode_result(r.content, wire.ARRAYS)
        for fr in ref.frames:
            np.testing.assert_array_equal(arrays[fr.key]["comp_dis"], fr.comp_dis)
        r = _post(c, scene, option=["voxel_m=0.5"])
        job = c.get(f"/v1/jobs/{r.headers['x-himo-job-id']}").json()
        assert job["params"]["estimator_options"] == {"threads": 1, "voxel_m": 0.5, "axis_sweep": False}
        r = _post(c, scene, estimator="none")  # another estimator: none of them
        assert "estimator_options" not in c.get(f"/v1/jobs/{r.headers['x-himo-job-id']}").json()["params"]


def test_a_path_job_takes_options_as_an_object(tmp_path, scene):
    from himo_lib.io.h5 import write_scene

    write_scene(scene, tmp_path / "s.h5")
    app = create_app(Settings(estimator="rigid", data_roots=(str(tmp_path),)), grpc_port=None)
    with TestClient(app) as c:
        bad = c.post("/v1/jobs", json={"source": str(tmp_path / "s.h5"), "options": {"voxel_m": "big"}})
        assert bad.status_code == 422 and bad.json()["field"] == "options", bad.text
        bad = c.post("/v1/jobs", json={"source": str(tmp_path / "s.h5"), "options": "voxel_m=1"})
        assert bad.status_code == 422 and bad.json()["field"] == "options", bad.text
        ok = c.post("/v1/jobs", json={"source": str(tmp_path / "s.h5"), "options": {"voxel_m": 0.9}})
        assert ok.status_code == 202, ok.text
        assert ok.json()["params"]["estimator_options"] == {"voxel_m": 0.9}
        bad = c.post("/v1/jobs", json={"source": str(tmp_path / "s.h5"), "task": "autolabel",
                                       "options": {"voxel_m": 0.9}})
        assert bad.status_code == 422 and bad.json()["field"] == "options", bad.text
