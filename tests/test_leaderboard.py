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
