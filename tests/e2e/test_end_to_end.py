"""The CLI chain on simulated scenes of both rigs: simulate → eval → undistort → eval → zip → plot."""

from __future__ import annotations

import json
import subprocess
import sys
import zipfile

import numpy as np
import pytest

from himo_lib.io.h5 import read_result_arrays, read_scene
from himo_lib.io.leaderboard import read_submission_zip

HIMO = [sys.executable, "-m", "himo_lib.cli"]


def run(*args) -> str:
    proc = subprocess.run([*HIMO, *map(str, args)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    return proc.stdout


@pytest.mark.parametrize("rig", ["av2", "truck"])
def test_gt_oracle_removes_the_distortion(tmp_path, rig):
    scene = tmp_path / "s.h5"
    run("simulate", "-o", scene, "--rig", rig, "--frames", "3", "--seed", "3")
    raw = json.loads(run("eval", scene, "--json"))
    for agg in ("reference", "per_object"):
        for bucket in ("CAR", "OTHERS", "Total"):
            assert set(raw[agg][bucket]) >= {"cde", "mpe", "objects", "points"}
    # the distortion baseline is real: fast highway traffic is smeared by decimetres
    assert raw["reference"]["Total"]["cde"] > 0.05
    assert raw["reference"]["Total"]["mpe"] > 0.3
    assert raw["reference"]["CAR"]["objects"] > 0 and raw["reference"]["OTHERS"]["objects"] > 0

    result = tmp_path / "r.h5"
    run("undistort", scene, "-o", result, "--estimator", "gt")
    good = json.loads(run("eval", scene, "--result", result, "--json"))
    for agg in ("reference", "per_object"):
        assert good[agg]["Total"]["cde"] < 0.01
        assert good[agg]["Total"]["mpe"] < 0.01
        assert good[agg]["Total"]["objects"] == raw[agg]["Total"]["objects"]

    # the result is a copy of the scene plus the three result datasets, order preserved
    s = read_scene(scene)
    und = read_result_arrays(result, "lidar_undistorted")
    comp = read_result_arrays(result, "comp_dis")
    flow = read_result_arrays(result, "flow_est")
    for f in s.frames:
        assert und[f.key].shape == (f.num_points, 3) and und[f.key].dtype == np.float32
        np.testing.assert_allclose(und[f.key], f.points + comp[f.key], atol=1e-5)
        assert flow[f.key].shape == (f.num_points, 3)
        # the oracle's undistorted points agree with the simulator's exact ones (straight road)
        obj = f.gt.instance_id > 0
        err = np.linalg.norm(und[f.key][obj] - f.gt.undistorted[obj], axis=1)
        assert np.median(err) < 0.01

    z = tmp_path / "sub.zip"
    run("export-zip", result, "-o", z)
    sub = read_submission_zip(z)
    assert len(sub) == len(s)
    # the folder is the input scene's id (its file's name), not the result file's ("r")
    for f in s.frames:
        np.testing.assert_array_equal(sub[(s.scene_id, f.key)], comp[f.key])
    with zipfile.ZipFile(z) as zf:
        assert all(n.startswith(f"{s.scene_id}/") and n.endswith(".feather") for n in zf.namelist())
    assert s.scene_id != "r"

    out = run("plot", result, "-o", tmp_path / "plots", "--frame", "1")
    assert "wrote 2 plots" in out
    assert (tmp_path / "plots").glob("*_bev.png")


def test_table_output_is_the_papers_layout(tmp_path):
    scene = tmp_path / "s.h5"
    run("simulate", "-o", scene, "--frames", "2", "--seed", "5")
    out = run("eval", scene)
    assert "CDE (m)" in out and "MPE (m)" in out and "CAR" in out and "OTHERS" in out
    assert "ego-motion compensation only" in out and "three-way EPE" in out


def test_eval_prints_epe_in_metres_and_ends_quietly_into_a_closed_pipe(tmp_path):
    """The printed EPE uses the unit of --json and docs/RESULTS.md (metres), and `himo eval … | head`
    does not end with a broken-pipe error (issue 14)."""
    import subprocess
    import sys

    scene = tmp_path / "s.h5"
    run("simulate", "-o", scene, "--frames", "2", "--seed", "5")
    out = run("eval", scene)
    assert "three-way EPE (m)" in out and "(cm)" not in out
    code = "import sys; from himo_lib.cli import main; sys.argv = ['himo', 'eval', sys.argv[1]]; main()"
    # `| true`: the reader is gone before the first write, so every write meets a closed pipe
    p = subprocess.run(f"{sys.executable} -c \"{code}\" {scene} | true", shell=True, capture_output=True,
                       text=True, timeout=120)
    assert p.returncode == 0 and "Broken pipe" not in p.stderr and "Traceback" not in p.stderr, p.stderr
