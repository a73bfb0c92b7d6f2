"""The practitioner views (issue 14, item 4): fixed plots, the Rerun 3D view and PLY export.

The result file is built here from a small simulated AV2-rig scene with a known, imperfect
correction (80 % of the GT one), so the files read back can be compared to exact arrays and the
per-object CDE must drop but not vanish. Every output is read back with its own reader: PNGs with
matplotlib, PLY with plyfile, ``.rrd`` with Rerun's ``RrdReader``. No test opens a window.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from himo_lib.cli import main as himo
from himo_lib.compensation import correction_vectors
from himo_lib.errors import InputError
from himo_lib.io.h5 import read_scene_result, write_result, write_scene
from himo_lib.motion import next_T_cur, residual_from_full_flow
from himo_lib.sim import simulate
from himo_lib.types import FrameResult, Scene, SceneResult
from himo_lib import views

plyfile = pytest.importorskip("plyfile", reason="the view extra: pip install 'himo[view]'")
rr = pytest.importorskip("rerun", reason="the view extra: pip install 'himo[view]'")


def _result_for(scene: Scene, fraction: float = 0.8) -> SceneResult:
    """A result that applies ``fraction`` of the GT correction; flow_est = the GT residual."""
    T = scene.sensor_period_s
    frames = []
    for i, f in enumerate(scene.frames):
        r = residual_from_full_flow(f, f.gt.flow, next_T_cur(scene, i))
        d = correction_vectors(r * fraction, f.lidar_dt_s, T)
        frames.append(FrameResult(key=f.key, points_undistorted=f.points + d, comp_dis=d, flow_est=r,
                                  dynamic=np.linalg.norm(r, axis=1) >= 0.5 * T))
    return SceneResult(scene.scene_id, "test80", T, tuple(frames))


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("views")
    scene = simulate("av2", frames=3, seed=0)
    scene_path = write_scene(scene, d / "scene.h5")
    result_path = write_result(_result_for(scene), d / "result.h5", source=scene_path)
    return d, scene_path, result_path


def _run(*args):
    res = CliRunner().invoke(himo, [str(a) for a in args], catch_exceptions=False)
    return res.exit_code, res.output


# ------------------------------------------------------------------------------ frame selection

def test_select_frames_specs():
    assert views.select_frames("0,2,4", 5) == [0, 2, 4]
    assert views.select_frames("all", 3) == [0, 1, 2]
    assert views.select_frames(None, 3) == [0, 1, 2]
    assert views.select_frames("middle", 5) == [2]
    assert views.select_frames("1-3", 5) == [1, 2, 3]
    assert views.select_frames("-1", 5) == [4]
    assert views.select_frames("2,2,0", 5) == [2, 0]
    assert views.select_frames(None, 5, extra=[3, 1]) == [3, 1]         # the old --frame option
    assert views.select_frames("0", 5, extra=[1]) == [0, 1]
    for bad in ("5", "-6", "x", "3-1", "1-y", ""):
        with pytest.raises(InputError, match="--frames"):
            views.select_frames(bad, 5)


def test_lidar_names_from_the_scene_attrs(files):
    _, scene_path, result_path = files
    scene, _ = read_scene_result(result_path)
    assert views.lidar_names(scene) == {1: "up", 2: "down"}            # sim av2 rig, read back
    av2 = Scene(frames=scene.frames[:1], sensor_period_s=0.1, attrs={"source": "av2"})
    assert views.lidar_names(av2) == {1: "up", 2: "down"}
    other = Scene(frames=scene.frames[:1], sensor_period_s=0.1, attrs={"rig": "no-such-rig"})
    assert views.lidar_names(other) == {1: "LiDAR 1", 2: "LiDAR 2"}
    assert views.scene_label(av2.__class__(frames=av2.frames, sensor_period_s=0.1,
                                           attrs={"log_id": "7fab2350"})) == "7fab2350"


# ------------------------------------------------------------------------------------------ PLY

def test_export_ply_reads_back_equal(files, tmp_path):
    _, _, result_path = files
    scene, result = read_scene_result(result_path)
    code, out = _run("export-ply", result_path, "-o", tmp_path / "ply", "--frames", "0,2")
    assert code == 0, out
    assert "wrote 4 PLY files" in out
    for i in (0, 2):
        f, r = scene.frames[i], result.frames[i]
        before = plyfile.PlyData.read(str(tmp_path / "ply" / f"{f.key}_before.ply"))
        after = plyfile.PlyData.read(str(tmp_path / "ply" / f"{f.key}_after.ply"))
        for ply in (before, after):
            assert not ply.text and ply.byte_order == "<"
            v = ply["vertex"].data
            assert v.shape == (f.num_points,)
            assert {"x", "y", "z", "lidar_id", "dynamic", "gt_dynamic", "comp_dx", "comp_dy",
                    "comp_dz", "red", "green", "blue"} <= set(v.dtype.names)
            assert v["x"].dtype == np.float32
            np.testing.assert_array_equal(v["lidar_id"], f.lidar_id)
            np.testing.assert_array_equal(v["dynamic"].astype(bool), r.dynamic)
        b, a = before["vertex"].data, after["vertex"].data
        xyz = lambda v: np.stack([v["x"], v["y"], v["z"]], axis=1)  # noqa: E731
        comp = np.stack([b["comp_dx"], b["comp_dy"], b["comp_dz"]], axis=1)
        np.testing.assert_array_equal(xyz(b), f.points)
        np.testing.assert_array_equal(xyz(a), r.points_undistorted)
        np.testing.assert_allclose(xyz(a), xyz(b) + comp, atol=1e-5)
        assert np.abs(comp).max() > 0.1                     # a real correction, not zeros
    assert not (tmp_path / "ply" / f"{scene.frames[1].key}_before.ply").exists()


def test_export_ply_which_after_only(files, tmp_path):
    _, _, result_path = files
    code, out = _run("export-ply", result_path, "-o", tmp_path, "--frames", "-1", "--which", "after")
    assert code == 0, out
    assert [p.name.endswith("_after.ply") for p in tmp_path.glob("*.ply")] == [True]


# ---------------------------------------------------------------------------------------- Rerun

def test_view_save_rrd_reads_back(files, tmp_path):
    _, _, result_path = files
    scene, result = read_scene_result(result_path)
    rrd = tmp_path / "v.rrd"
    code, out = _run("view", result_path, "--frames", "0,1", "--save", rrd, "--max-arrows", "300")
    assert code == 0, out
    from rerun.chunk import RrdReader

    rows: dict[str, int] = {}
    positions: dict[str, list[int]] = {}
    for chunk in RrdReader(rrd).stream():
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
        batch = chunk.to_record_batch()
        for name in ("Points3D:positions", "Arrows3D:vectors"):
            if name in batch.schema.names:
                col = batch.column(name)
                positions.setdefault(chunk.entity_path, []).extend(len(x) for x in col.to_pylist())
        if chunk.entity_path in ("/world/ego/before/up", "/world/ego", "/world/ego/flow_est"):
            assert "sweep_time" in chunk.timeline_names and "frame" in chunk.timeline_names
    want = {f"/world/ego/{s}/{n}" for s in ("before", "after") for n in ("up", "down")} | \
        {"/world/ego", "/world/ego/dynamic_est", "/world/ego/dynamic_gt", "/world/ego/flow_est"}
    assert want <= set(rows)
    for e in want:
        assert rows[e] == 2, e                                  # one row per shown frame
    f0, f1 = scene.frames[0], scene.frames[1]
    assert positions["/world/ego/before/up"] == [int((f.lidar_id == 1).sum()) for f in (f0, f1)]
    assert positions["/world/ego/after/down"] == [int((f.lidar_id == 2).sum()) for f in (f0, f1)]
    assert positions["/world/ego/dynamic_est"] == [int(result.frames[i].dynamic.sum()) for i in (0, 1)]
    assert all(0 < n <= 300 for n in positions["/world/ego/flow_est"])
    assert RrdReader(rrd).blueprints(), "the default layout (before | after | dynamic) is sent along"


def test_view_without_display_saves_beside_the_result(files, tmp_path, monkeypatch):
    if sys.platform != "linux":
        pytest.skip("the no-display fallback is decided by DISPLAY/WAYLAND_DISPLAY on Linux")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    _, _, result_path = files
    local = tmp_path / "r.h5"
    local.write_bytes(Path(result_path).read_bytes())
    code, out = _run("view", local, "--frames", "middle")
    assert code == 0, out
    assert (tmp_path / "r.rrd").is_file() and "rerun " in out
    code, out = _run("view", local, "--spawn")
    assert code == 2 and out.strip().startswith("error: --spawn") and len(out.strip().splitlines()) == 1


# ---------------------------------------------------------------------------------------- plots

def test_plot_frames_and_object_summaries(files, tmp_path):
    _, _, result_path = files
    scene, result = read_scene_result(result_path)
    code, out = _run("plot", result_path, "-o", tmp_path, "--frames", "0,2", "--max-objects", "3")
    assert code == 0, out
    keys = [scene.frames[i].key for i in (0, 2)]
    assert sorted(p.name for p in tmp_path.glob("*.png")) == \
        sorted([f"{k}_bev.png" for k in keys] + [f"{k}_objects.png" for k in keys])
    import matplotlib.image as mpimg

    img = mpimg.imread(tmp_path / f"{keys[0]}_objects.png")
    assert img.shape[0] > 300 and img.std() > 0.01                   # a drawn figure
    code, out = _run("plot", result_path, "-o", tmp_path / "old", "--frame", "1")   # the old option
    assert code == 0 and "wrote 2 plots" in out

    from himo_lib.plots import moving_objects, object_summaries

    objs = moving_objects(scene, 1, result.frames[1].dynamic)
    info = object_summaries(scene, result, 1, objs)
    assert info and all(s.speed_source == "GT" and s.label.startswith("id ") for s in info)
    assert all(s.category not in ("NONE", "no GT") for s in info)
    for s in info:   # 80 % of the correction: the error drops to about a fifth, never to zero
        assert 0 < s.cde_after_m < s.cde_before_m
    fast = [s for s in info if s.speed_mps > 10]
    assert fast and all(s.cde_after_m < 0.5 * s.cde_before_m for s in fast)


def test_plot_without_gt_says_no_gt(files, tmp_path):
    _, _, result_path = files
    scene, result = read_scene_result(result_path)
    bare = Scene(frames=tuple(f.with_(gt=None) for f in scene.frames), sensor_period_s=scene.sensor_period_s,
                 scene_id=scene.scene_id, attrs=scene.attrs)
    from himo_lib.plots import moving_objects, object_summaries, plot_result

    objs = moving_objects(bare, 1, result.frames[1].dynamic)
    info = object_summaries(bare, result, 1, objs)
    assert info and all(s.category == "no GT" and s.cde_before_m is None for s in info)
    assert all(s.speed_source == "est." and s.speed_mps > 0.5 for s in info)
    paths = plot_result(bare, result, tmp_path, frames=[1])
    assert [p.name for p in paths] == [f"{scene.frames[1].key}_bev.png", f"{scene.frames[1].key}_objects.png"]
    with pytest.raises(InputError, match="out of range"):
        plot_result(bare, result, tmp_path, frames=[7])


# ------------------------------------------------------------------------------------ bad input

@pytest.mark.parametrize("command", [["plot", "-o", "OUT"], ["view", "--save", "OUT/x.rrd"],
                                     ["export-ply", "-o", "OUT"]])
def test_bad_input_is_one_error_line(files, tmp_path, command):
    _, scene_path, result_path = files
    cmd = [c.replace("OUT", str(tmp_path / "o")) for c in command]
    junk = tmp_path / "junk.h5"
    junk.write_text("not hdf5")
    for path, extra, what in ((scene_path, [], "lidar_undistorted"),      # a scene, no results
                              (junk, [], ""),                             # not HDF5 at all
                              (result_path, ["--frames", "3"], "out of range"),
                              (result_path, ["--frames", "0;1"], "--frames")):
        code, out = _run(cmd[0], path, *cmd[1:], *extra)
        lines = out.strip().splitlines()
        assert code == 2, (cmd, path, out)
        assert len(lines) == 1 and lines[0].startswith("error: ") and what in lines[0], out
    assert not (tmp_path / "o").exists() or not any((tmp_path / "o").iterdir())


def test_panel_limits_hold_both_clouds():
    """The Ouster plot lost 'after' points off its panel: limits now come from both clouds."""
    from himo_lib.plots import _limits

    before = np.array([[10.0, 5.0], [11.0, 5.5]])
    after = np.array([[14.0, 4.0], [15.0, 9.0]])        # moved far, outside the before box
    (x0, x1), (y0, y1) = _limits(before, after, margin=0.5, min_half=2.5)
    for p in np.concatenate([before, after]):
        assert x0 < p[0] < x1 and y0 < p[1] < y1
    assert x1 - x0 == pytest.approx(y1 - y0)            # square: equal aspect without clipping


def test_a_result_file_missing_a_frame_s_result_is_an_input_error(files, tmp_path):
    import shutil

    import h5py

    _, _, result_path = files
    partial = tmp_path / "partial.h5"
    shutil.copyfile(result_path, partial)
    with h5py.File(partial, "r+") as f:
        del f[sorted(f.keys())[-1]]["comp_dis"]
    with pytest.raises(InputError, match="has no 'comp_dis'"):
        read_scene_result(partial)
    code, out = _run("export-ply", partial, "-o", tmp_path / "ply")
    assert code == 2 and "comp_dis" in out
