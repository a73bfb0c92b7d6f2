"""The ``seflowpp`` estimator on a real DeFlow++ network (the ``compact`` preset, randomly
initialised with a fixed seed, saved as .pt and exported to .onnx at test time: real weights of a
real network, not a mock): shapes and dtypes, ground and last-frame handling, ONNX vs torch,
the per-process model cache, bad model files, options and ``himo undistort -e seflowpp``."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("onnxruntime")

from himo_lib.errors import ConfigError  # noqa: E402
from himo_lib.estimators import build_estimator, window  # noqa: E402
from himo_lib.sim import simulate  # noqa: E402

REPO = Path(__file__).resolve().parents[2]


#: the ``compact`` network on a ±25.6 m grid: the same layers, a quarter of the cells (the tests run
#: on a loaded 2-core machine; the full-range compact grid takes seconds per frame under torch there)
TEST_RANGE = (-25.6, -25.6, -3.0, 25.6, 25.6, 3.0)


def make_model_files(d: Path, seed: int = 0) -> tuple[Path, Path]:
    """A compact-layout DeFlow++ (:data:`TEST_RANGE`) with seeded random weights as
    ``seflowpp-test.pt`` and its ONNX export ``seflowpp-test.onnx`` in ``d`` (the same network in
    both files; the export's own parity check runs on one small window)."""
    import torch

    from himo_lib.models.config import get_preset
    from himo_lib.models.deflowpp import DeFlowPP
    from himo_lib.models.export import export_onnx
    from himo_lib.models.files import save_model

    torch.manual_seed(seed)
    cfg = dataclasses.replace(get_preset("compact"), point_cloud_range=TEST_RANGE, preset="custom")
    net = DeFlowPP(cfg).eval()
    pt = d / "seflowpp-test.pt"
    save_model(pt, net, meta={"trained_on": "random initialisation (tests)"})
    onnx = d / "seflowpp-test.onnx"
    rng = np.random.default_rng(seed)
    clouds = [rng.uniform(-20, 20, (800, 3)).astype(np.float32) * [1, 1, 0.1] for _ in range(3)]
    report = export_onnx(pt, onnx, samples=[("random", *clouds)])
    assert report.ok, report.table()
    return pt, onnx


def session_model_files(tmp_path_factory, seed: int = 0) -> tuple[Path, Path]:
    """:func:`make_model_files` once per test session and seed (the export takes ~15 s on a busy
    2-core machine; tests/service/test_service_models.py uses the same files)."""
    d = tmp_path_factory.getbasetemp() / f"seflowpp-model-seed{seed}"
    pt, onnx = d / "seflowpp-test.pt", d / "seflowpp-test.onnx"
    if not (pt.is_file() and onnx.is_file()):
        d.mkdir(exist_ok=True)
        make_model_files(d, seed)
    return pt, onnx


@pytest.fixture(scope="module")
def model_files(tmp_path_factory):
    return session_model_files(tmp_path_factory)


@pytest.fixture(scope="module")
def scene():
    return simulate("av2", frames=3, seed=11, column_scale=0.06)


def test_flow_for_every_point_in_frame_t_axes(model_files, scene):
    from himo_lib.models.inputs import network_inputs

    _, onnx = model_files
    # fill_outside_m=0: the reference's zero flow on every row the network did not see (the
    # default fill of out-of-range rows: tests/lib/test_seflowpp_fill.py; checked at the end)
    est = build_estimator("seflowpp", model=str(onnx), backend="onnx", fill_outside_m=0.0)
    filled = build_estimator("seflowpp", model=str(onnx), backend="onnx")
    assert est.name == "seflowpp"
    fm = est.flow_model
    for i in range(len(scene)):
        w = window(scene, i)
        out = est.estimate(w)
        default = filled.estimate(w).residual_flow
        np.testing.assert_array_equal(default[w.cur.ground_mask], 0)
        seen = np.any(out.residual_flow != 0, axis=1)
        np.testing.assert_array_equal(default[seen], out.residual_flow[seen])
        n = w.cur.num_points
        assert out.residual_flow.shape == (n, 3) and out.residual_flow.dtype == np.float32
        assert out.dynamic.shape == (n,) and out.dynamic.dtype == bool
        assert out.motion is None
        assert np.all(np.isfinite(out.residual_flow))
        # ground rows (the scene's own mask) and rows the network never saw get exactly 0
        ground = w.cur.ground_mask
        assert ground.any() and not np.any(out.residual_flow[ground])
        inp = network_inputs(w, fm.config)
        unseen = np.ones(n, bool)
        unseen[inp.index0] = False
        assert unseen[ground].all() and not np.any(out.residual_flow[unseen])
        # the prediction, rotated from the network frame back into frame t's axes; negated on
        # the time-mirrored last frame (there the network sees t -> t-1)
        pred = np.asarray(fm.predict(inp.pc0, inp.pc1, inp.pch1), np.float64)
        rot = np.asarray(inp.net_T_cur)[:3, :3].T  # R(t <- net)
        want = pred @ rot.T * (-1.0 if i == len(scene) - 1 else 1.0)
        assert inp.mirrored == (i == len(scene) - 1)
        np.testing.assert_allclose(out.residual_flow[inp.index0], want, atol=1e-5)
        assert np.abs(want).max() > 1e-4  # a real network with random weights predicts non-zero flow
        # dynamic: |flow over one period| above 0.05 m per 0.1 s
        np.testing.assert_array_equal(out.dynamic, np.linalg.norm(out.residual_flow, axis=1) > 0.05)


def test_dynamic_threshold_is_a_speed(model_files, scene):
    """The threshold is per 0.1 s: at 20 Hz a point is dynamic above half the distance."""
    _, onnx = model_files
    w = window(scene, 1)
    norm = np.linalg.norm(build_estimator("seflowpp", model=str(onnx)).estimate(w).residual_flow, axis=1)
    thr = float(np.quantile(norm[norm > 0], 0.5))  # a threshold that splits the predicted flow
    est = build_estimator("seflowpp", model=str(onnx), dynamic_threshold_m=thr)
    np.testing.assert_array_equal(est.estimate(w).dynamic, norm > thr)
    fast = dataclasses.replace(w, sensor_period_s=0.05)
    np.testing.assert_array_equal(est.estimate(fast).dynamic, norm > thr / 2)
    with pytest.raises(ConfigError, match="dynamic_threshold_m"):
        build_estimator("seflowpp", model=str(onnx), dynamic_threshold_m=-1.0)


def test_onnx_and_torch_backends_agree(model_files, scene):
    pt, onnx = model_files
    a = build_estimator("seflowpp", model=str(onnx), backend="onnx")
    b = build_estimator("seflowpp", model=str(pt), backend="torch")
    assert a.flow_model.info.backend == "onnx" and b.flow_model.info.backend == "torch"
    for i in range(len(scene)):
        w = window(scene, i)
        fa, fb = a.estimate(w).residual_flow, b.estimate(w).residual_flow
        assert np.abs(fa - fb).max() <= 1e-4, (i, float(np.abs(fa - fb).max()))


def test_model_loaded_once_per_process(model_files):
    _, onnx = model_files
    a = build_estimator("seflowpp", model=str(onnx), backend="onnx")
    b = build_estimator("seflowpp", model=str(onnx), backend="onnx", dynamic_threshold_m=0.1)
    assert a.flow_model is b.flow_model


def test_bad_model_files_are_config_errors(model_files, tmp_path, monkeypatch):
    from himo_lib.estimators import seflowpp

    missing = tmp_path / "nope.onnx"
    with pytest.raises(ConfigError, match="nope.onnx"):
        build_estimator("seflowpp", model=str(missing))
    corrupt = tmp_path / "corrupt.onnx"
    corrupt.write_bytes(b"this is not a model" * 10)
    with pytest.raises(ConfigError, match="corrupt.onnx"):
        build_estimator("seflowpp", model=str(corrupt))
    with pytest.raises(ConfigError, match="backend"):
        build_estimator("seflowpp", model=str(model_files[1]), backend="tensorflow")
    # no model named: HIMO_MODEL, else the shipped model; neither there is a clear error
    monkeypatch.delenv("HIMO_MODEL", raising=False)
    monkeypatch.setattr(seflowpp, "SHIPPED_MODEL", tmp_path / "weights" / "seflowpp-compact.onnx")
    with pytest.raises(ConfigError, match=r"no model file at .*seflowpp-compact.onnx; pass --option model=PATH "
                                          r"or set HIMO_MODEL"):
        build_estimator("seflowpp")
    monkeypatch.setenv("HIMO_MODEL", str(model_files[1]))
    assert build_estimator("seflowpp").flow_model.info.backend == "onnx"


def test_options_are_typed_and_listed(model_files):
    from click.testing import CliRunner

    from himo_lib.cli import main
    from himo_lib.estimators.options import parse_options

    assert parse_options("seflowpp", ["model=/m.onnx", "backend=onnx", "dynamic_threshold_m=0.1"]) == {
        "model": "/m.onnx", "backend": "onnx", "dynamic_threshold_m": 0.1}
    with pytest.raises(ConfigError, match="backend"):
        parse_options("seflowpp", ["backend=tf"])
    with pytest.raises(ConfigError, match="dynamic_threshold_m"):
        parse_options("seflowpp", {"dynamic_threshold_m": "fast"})
    r = CliRunner().invoke(main, ["options", "seflowpp"])
    assert r.exit_code == 0, r.output
    assert {"model", "backend", "device", "dynamic_threshold_m"} <= {ln.split()[0] for ln in r.output.splitlines()}


def test_himo_undistort_with_seflowpp(model_files, scene, tmp_path):
    from click.testing import CliRunner

    from himo_lib.cli import main
    from himo_lib.io.h5 import read_result_arrays, write_scene
    from himo_lib.pipeline import undistort_scene

    _, onnx = model_files
    src, out = tmp_path / "s.h5", tmp_path / "r.h5"
    write_scene(scene, src)
    r = CliRunner().invoke(main, ["undistort", str(src), "-o", str(out), "-e", "seflowpp",
                                  "-O", f"model={onnx}", "-O", "backend=onnx"])
    assert r.exit_code == 0, r.output
    assert "estimator seflowpp" in r.output
    lib = undistort_scene(scene, build_estimator("seflowpp", model=str(onnx), backend="onnx"))
    flows, undistorted = read_result_arrays(out, "flow_est"), read_result_arrays(out, "lidar_undistorted")
    for fr in lib.frames:
        np.testing.assert_array_equal(flows[fr.key], fr.flow_est)
        np.testing.assert_array_equal(undistorted[fr.key], fr.points_undistorted)
    bad = CliRunner().invoke(main, ["undistort", str(src), "-o", str(tmp_path / "x.h5"), "-e", "seflowpp",
                                    "-O", f"model={tmp_path / 'missing.onnx'}"])
    assert bad.exit_code == 2 and "missing.onnx" in bad.output and "Traceback" not in bad.output


def test_importing_the_estimator_and_the_help_do_not_import_torch():
    code = ("import sys; import himo_lib.estimators.seflowpp, services.models, services.cli; "
            "from click.testing import CliRunner; from services.cli import main; "
            "assert CliRunner().invoke(main, ['--help']).exit_code == 0; "
            "print(sorted(m for m in ('torch', 'onnxruntime') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"
