"""Estimator options: typed and checked against the estimator's configuration, from text
(``himo undistort -O key=value``) and from JSON, with a clear error naming the option."""

from __future__ import annotations

import pytest
from click.testing import CliRunner

from himo_lib.cli import main
from himo_lib.errors import ConfigError
from himo_lib.estimators import build_estimator
from himo_lib.estimators.options import option_types, parse_options
from himo_lib.estimators.rigid import RigidConfig


def test_text_pairs_are_typed_by_the_configuration():
    got = parse_options("rigid", ["voxel_m=0.5", "axis_sweep=false", "icp_iters=3", "seed= 7"])
    assert got == {"voxel_m": 0.5, "axis_sweep": False, "icp_iters": 3, "seed": 7}
    assert isinstance(got["voxel_m"], float) and got["axis_sweep"] is False
    est = build_estimator("rigid", **got)
    assert est.cfg.voxel_m == 0.5 and not est.cfg.axis_sweep and est.cfg.icp_iters == 3


def test_json_values_are_checked_too():
    assert parse_options("rigid", {"voxel_m": 1, "yaw_rate": True}) == {"voxel_m": 1.0, "yaw_rate": True}
    with pytest.raises(ConfigError, match="yaw_rate"):
        parse_options("rigid", {"yaw_rate": 1})  # a number is not a boolean
    with pytest.raises(ConfigError, match="icp_iters"):
        parse_options("rigid", {"icp_iters": 2.5})
    with pytest.raises(ConfigError, match="icp_iters"):
        parse_options("rigid", {"icp_iters": True})


@pytest.mark.parametrize("bad, names", [
    (["voxel=0.5"], ("'voxel'", "voxel_m")),              # unknown: the known ones are listed
    (["voxel_m=abc"], ("voxel_m", "not a number")),
    (["voxel_m=-1"], ("voxel_m", "> 0")),
    (["voxel_m=nan"], ("voxel_m", "finite")),
    (["icp_iters=0"], ("icp_iters",)),
    (["axis_sweep=maybe"], ("axis_sweep", "true or false")),
    (["min_speed_mps=60"], ("min_speed_mps", "max_speed_mps")),
    (["voxel_m"], ("key=value",)),
])
def test_bad_options_name_the_option(bad, names):
    with pytest.raises(ConfigError) as exc:
        parse_options("rigid", bad)
    for n in names:
        assert n in str(exc.value), str(exc.value)


def test_estimators_without_options_refuse_any():
    assert option_types("none") == {} and parse_options("none", []) == {}
    with pytest.raises(ConfigError, match="no options"):
        parse_options("none", ["voxel_m=1"])
    with pytest.raises(ConfigError, match="unknown estimator"):
        parse_options("icp-flow", ["a=1"])


def test_every_rigid_option_has_a_type_and_the_defaults_are_valid():
    types = option_types("rigid")
    assert set(types) == set(RigidConfig.__dataclass_fields__)
    assert types["voxel_m"] is float and types["icp_iters"] is int and types["axis_sweep"] is bool
    RigidConfig()  # the defaults pass their own checks


def test_the_cli_takes_options_and_refuses_bad_ones_with_status_2(tmp_path):
    r = CliRunner().invoke(main, ["simulate", "-o", str(tmp_path / "s.h5"), "--frames", "2"])
    assert r.exit_code == 0, r.output
    bad = CliRunner().invoke(main, ["undistort", str(tmp_path / "s.h5"), "-o", str(tmp_path / "r.h5"),
                                    "-e", "rigid", "-O", "voxel_m=-2"])
    assert bad.exit_code == 2 and "voxel_m" in bad.output and not (tmp_path / "r.h5").exists()
    ok = CliRunner().invoke(main, ["undistort", str(tmp_path / "s.h5"), "-o", str(tmp_path / "r.h5"),
                                   "-e", "none", ])
    assert ok.exit_code == 0, ok.output
    listed = CliRunner().invoke(main, ["options", "rigid"])
    assert listed.exit_code == 0 and "voxel_m" in listed.output and "float" in listed.output
