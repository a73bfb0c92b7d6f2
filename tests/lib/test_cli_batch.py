"""`himo undistort FOLDER -o OUT_DIR`: a folder of scenes (or an AV2 split folder) in one command."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from himo_lib.cli import main
from himo_lib.errors import InputError
from himo_lib.estimators import DEFAULT_ESTIMATOR
from himo_lib.io import is_scene_folder, list_scenes
from himo_lib.io.h5 import read_result_arrays, write_scene
from himo_lib.pipeline import undistort_scene

from tests.conftest import moving_car_scene


@pytest.fixture
def folder(tmp_path: Path) -> Path:
    d = tmp_path / "scenes"
    d.mkdir()
    write_scene(moving_car_scene(n_frames=3), d / "a.h5")
    write_scene(moving_car_scene(n_frames=2, speed_mps=10.0), d / "b.hdf5")
    (d / "c.h5").write_bytes(b"not an hdf5 file")
    (d / "notes.txt").write_text("ignored")
    return d


def test_list_scenes_finds_h5_files_and_av2_logs_in_name_order(tmp_path: Path, folder: Path) -> None:
    log = folder / "0a-log"
    (log / "sensors" / "lidar").mkdir(parents=True)
    (folder / ".hidden.h5").write_bytes(b"")
    assert [p.name for p in list_scenes(folder)] == ["0a-log", "a.h5", "b.hdf5", "c.h5"]
    assert is_scene_folder(folder) and not is_scene_folder(log)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(InputError, match="holds no scenes"):
        list_scenes(empty)


def test_a_folder_gives_one_result_per_scene_a_summary_and_exit_1_when_one_failed(tmp_path: Path,
                                                                                  folder: Path) -> None:
    out = tmp_path / "out"
    r = CliRunner().invoke(main, ["undistort", str(folder), "-o", str(out), "-e", "gt"])
    assert r.exit_code == 1, r.output
    assert sorted(p.name for p in out.iterdir()) == ["a.h5", "b.h5"]  # c failed, the rest went on
    lines = r.output.splitlines()
    row_a = next(ln for ln in lines if ln.startswith("a "))
    assert "→" in row_a and "%" in row_a  # CDE/MPE before → after (the scenes have GT)
    assert any(ln.startswith("c ") and "FAILED" in ln and "HDF5" in ln for ln in lines)
    assert "wrote 2 of 3 results" in r.output
    # the batch result equals the single-scene command on the same input
    single = tmp_path / "single.h5"
    r1 = CliRunner().invoke(main, ["undistort", str(folder / "a.h5"), "-o", str(single), "-e", "gt"])
    assert r1.exit_code == 0, r1.output
    a, b = read_result_arrays(out / "a.h5", "comp_dis"), read_result_arrays(single, "comp_dis")
    assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


def test_a_folder_of_good_scenes_exits_0(tmp_path: Path, folder: Path) -> None:
    (folder / "c.h5").unlink()
    r = CliRunner().invoke(main, ["undistort", str(folder), "-o", str(tmp_path / "out"), "-e", "none"])
    assert r.exit_code == 0, r.output
    assert "wrote 2 of 2 results" in r.output


def test_bad_folder_arguments_exit_2_naming_the_problem(tmp_path: Path, folder: Path) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    r = CliRunner().invoke(main, ["undistort", str(empty), "-o", str(tmp_path / "o")])
    assert r.exit_code == 2 and "holds no scenes" in r.output
    afile = tmp_path / "file.h5"
    afile.write_bytes(b"")
    r = CliRunner().invoke(main, ["undistort", str(folder), "-o", str(afile)])
    assert r.exit_code == 2 and "--output" in r.output and "is a file" in r.output
    r = CliRunner().invoke(main, ["undistort", str(folder / "a.h5"), "-o", str(empty)])
    assert r.exit_code == 2 and "is a folder" in r.output
    r = CliRunner().invoke(main, ["undistort", str(folder), "-o", str(tmp_path / "o"), "-e", "nope"])
    assert r.exit_code == 2 and "unknown estimator" in r.output
    assert not (tmp_path / "o").exists()  # nothing written before the estimator is known


def test_undistort_scene_defaults_to_the_cli_default_estimator() -> None:
    assert undistort_scene(moving_car_scene()).estimator == DEFAULT_ESTIMATOR
