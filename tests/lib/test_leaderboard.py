"""The HiMo leaderboard zip (himo_lib.io.leaderboard, reference-method.md §2.1)."""

from __future__ import annotations

import zipfile

import numpy as np
import pyarrow as pa
import pyarrow.feather as feather
import pytest

from himo_lib.errors import FormatError, InputError
from himo_lib.io.leaderboard import COLUMNS, read_submission_zip, write_submission_zip
from himo_lib.types import FrameResult, SceneResult


def _scene(scene_id: str, keys, rng, n_range=(1, 5000)) -> SceneResult:
    frames = []
    for k in keys:
        n = int(rng.integers(*n_range))
        cd = (rng.standard_normal((n, 3)) * rng.choice([0, 1e-7, 1, 1e3], (n, 1))).astype(np.float32)
        frames.append(FrameResult(key=str(k), points_undistorted=cd, comp_dis=cd, flow_est=cd))
    return SceneResult(scene_id=scene_id, estimator="test", sensor_period_s=0.1,
                       frames=tuple(frames))


def test_round_trip_preserves_order_and_exact_values(tmp_path):
    rng = np.random.default_rng(0)
    scenes = [_scene("7fab2350-7eaf-3b7e-a39d-6937a4c1bede",
                     [315966265259836000, 315966265360032000], rng),
              _scene("scene_2", ["000001", "000002", "000003"], rng)]
    out = write_submission_zip(scenes, tmp_path / "sub" / "submission.zip")
    assert out == tmp_path / "sub" / "submission.zip" and out.is_file()
    assert [p.name for p in out.parent.iterdir()] == ["submission.zip"]  # no temp left behind
    got = read_submission_zip(out)
    expect = {(s.scene_id, f.key): f.comp_dis for s in scenes for f in s.frames}
    assert set(got) == set(expect)
    for k, cd in expect.items():
        assert got[k].dtype == np.float32
        np.testing.assert_array_equal(got[k], cd)   # exact, same row order
    with zipfile.ZipFile(out) as zf:
        names = zf.namelist()
    assert names == [f"{s.scene_id}/{f.key}.feather" for s in scenes for f in s.frames]
    # a single SceneResult is accepted too, and the zip is replaced
    write_submission_zip(scenes[1], out)
    assert set(read_submission_zip(out)) == {("scene_2", k) for k in ("000001", "000002", "000003")}


def test_member_columns_and_dtypes_are_exactly_the_spec(tmp_path):
    rng = np.random.default_rng(1)
    sr = _scene("s", [100], rng)
    path = write_submission_zip(sr, tmp_path / "a.zip")
    with zipfile.ZipFile(path) as zf:
        table = feather.read_table(pa.BufferReader(zf.read("s/100.feather")))
    assert tuple(table.column_names) == COLUMNS == ("comp_dis_x_m", "comp_dis_y_m", "comp_dis_z_m")
    assert all(t == pa.float32() for t in table.schema.types)
    assert table.num_rows == sr.frames[0].comp_dis.shape[0]
    # pandas-free plain read of the whole table works (what a scorer does)
    np.testing.assert_array_equal(
        np.stack([table.column(c).to_numpy() for c in COLUMNS], 1), sr.frames[0].comp_dis)


def _zip_with(tmp_path, members: dict[str, bytes]):
    p = tmp_path / "bad.zip"
    with zipfile.ZipFile(p, "w") as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    return p


def _feather(columns: dict) -> bytes:
    sink = pa.BufferOutputStream()
    feather.write_feather(pa.table(columns), sink)
    return sink.getvalue().to_pybytes()


GOOD = {c: pa.array(np.zeros(4, np.float32)) for c in COLUMNS}


@pytest.mark.parametrize("members, match", [
    ({"s/1.feather": _feather({**GOOD, "extra": pa.array(np.zeros(4, np.float32))})}, "columns"),
    ({"s/1.feather": _feather({"flow_tx_m": GOOD[COLUMNS[0]], "flow_ty_m": GOOD[COLUMNS[1]],
                                "flow_tz_m": GOOD[COLUMNS[2]]})}, "columns"),
    ({"s/1.feather": _feather({**GOOD, "comp_dis_z_m": pa.array(np.zeros(4, np.float16))})},
     "halffloat|float16"),
    ({"s/1.feather": _feather({**GOOD, "comp_dis_x_m": pa.array([0.0, None, 0, 0], pa.float32())})},
     "null"),
    ({"1.feather": _feather(GOOD)}, "member name"),
    ({"a/b/1.feather": _feather(GOOD)}, "member name"),
    ({"s/1.parquet": _feather(GOOD)}, "member name"),
    ({"s/1.feather": b"not feather at all"}, "not a Feather"),
    ({}, "no .feather members"),
])
def test_bad_zip_gives_input_error(tmp_path, members, match):
    p = _zip_with(tmp_path, members)
    with pytest.raises(InputError, match=match):
        read_submission_zip(p)


def test_not_a_zip_and_missing_file(tmp_path):
    p = tmp_path / "x.zip"
    p.write_bytes(b"PK garbage")
    with pytest.raises(FormatError, match="not a readable zip"):
        read_submission_zip(p)
    with pytest.raises(InputError, match="does not exist"):
        read_submission_zip(tmp_path / "nope.zip")


def test_write_rejects_bad_results_and_leaves_no_file(tmp_path):
    rng = np.random.default_rng(2)
    good = _scene("s", [1, 2], rng)
    bad_shape = SceneResult("s", "t", 0.1, (FrameResult("1", None, np.zeros((3, 2)), None),))
    nan = SceneResult("s", "t", 0.1, (FrameResult("1", None, np.full((3, 3), np.nan), None),))
    for results, match in [(bad_shape, "comp_dis"), (nan, "NaN"), ([good, good], "twice"),
                           (SceneResult("a/b", "t", 0.1, good.frames), "zip path"),
                           (SceneResult("s", "t", 0.1, ()), "no frames")]:
        with pytest.raises(InputError, match=match):
            write_submission_zip(results, tmp_path / "out.zip")
    assert list(tmp_path.iterdir()) == []


# ----------------------------------------------------------------------------- himo export-zip


def _cli(*args):
    from click.testing import CliRunner

    from himo_lib.cli import main

    return CliRunner().invoke(main, list(map(str, args)))


def _names(path):
    with zipfile.ZipFile(path) as zf:
        return sorted(zf.namelist())


def test_export_zip_uses_the_scenes_own_id_and_is_world_readable(tmp_path):
    from himo_lib.io.h5 import write_result, write_scene
    from himo_lib.pipeline import undistort_scene
    from himo_lib.sim import simulate
    from himo_lib.types import Scene

    sc = simulate(rig="av2", frames=2, seed=3, column_scale=0.25)
    log_id = "0c6e62d7-bdfa-3061-8d3d-03b13aa21f68"
    av2_like = Scene(frames=sc.frames, sensor_period_s=sc.sensor_period_s, scene_id=log_id,
                     attrs={**sc.attrs, "log_id": log_id})
    res = undistort_scene(av2_like, "none")
    r = write_result(res, tmp_path / "av2.h5", scene=av2_like)  # the file's name is not the log id
    out = _cli("export-zip", r, "-o", tmp_path / "sub.zip")
    assert out.exit_code == 0, out.output
    names = _names(tmp_path / "sub.zip")
    assert names == sorted(f"{log_id}/{f.key}.feather" for f in sc.frames)
    assert (tmp_path / "sub.zip").stat().st_mode & 0o777 == 0o644
    got = read_submission_zip(tmp_path / "sub.zip")
    assert {scene for scene, _ in got} == {log_id}
    # --scene-id overrides; a plain h5 scene keeps the input scene's id, not the result file's name
    write_scene(sc, tmp_path / "city.h5")
    from himo_lib.io.h5 import read_scene

    city = read_scene(tmp_path / "city.h5")
    r2 = write_result(undistort_scene(city, "none"), tmp_path / "r.h5", source=tmp_path / "city.h5")
    assert _cli("export-zip", r2, "-o", tmp_path / "c.zip").exit_code == 0
    assert {n.split("/")[0] for n in _names(tmp_path / "c.zip")} == {"city"}
    assert _cli("export-zip", r2, "--scene-id", "my-log", "-o", tmp_path / "m.zip").exit_code == 0
    assert {n.split("/")[0] for n in _names(tmp_path / "m.zip")} == {"my-log"}
    bad = _cli("export-zip", r, r2, "--scene-id", "one", "-o", tmp_path / "x.zip")
    assert bad.exit_code == 2 and "--scene-id" in bad.output and not (tmp_path / "x.zip").exists()
    # many scenes: one zip with both folders, or one zip per scene
    assert _cli("export-zip", r, r2, "-o", tmp_path / "both.zip").exit_code == 0
    assert {n.split("/")[0] for n in _names(tmp_path / "both.zip")} == {log_id, "city"}
    assert _cli("export-zip", r, r2, "--per-scene", "-o", tmp_path / "zips").exit_code == 0
    assert sorted(p.name for p in (tmp_path / "zips").iterdir()) == sorted([f"{log_id}.zip", "city.zip"])


def test_the_tours_av2_command_gives_the_log_id(tmp_path):
    from pathlib import Path

    import os

    data = Path(os.environ.get("HIMO_SHARED_DATA") or Path(__file__).resolve().parents[3] / "shared" / "data")
    log = data / "av2_sensor_test_logs" / "sensor" / "val" / "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"
    if not log.is_dir():
        pytest.skip(f"the real AV2 log is not at {log} (../shared/data or HIMO_SHARED_DATA; licence: not in the repo)")
    assert _cli("undistort", log, "-o", tmp_path / "av2.h5", "-e", "none").exit_code == 0
    assert _cli("export-zip", tmp_path / "av2.h5", "-o", tmp_path / "submission.zip").exit_code == 0
    names = _names(tmp_path / "submission.zip")
    assert len(names) == 2 and all(n.startswith("7fab2350-7eaf-3b7e-a39d-6937a4c1bede/") and n.endswith(".feather")
                                   for n in names), names
