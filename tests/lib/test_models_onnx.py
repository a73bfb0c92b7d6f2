"""ONNX export and the ONNX Runtime backend (issue 12 item 4): parity with torch on simulated
windows (and on the real AV2 log when present), metadata, the CLI, and the scatter check."""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")
ort = pytest.importorskip("onnxruntime")
onnx = pytest.importorskip("onnx")

from click.testing import CliRunner  # noqa: E402

from himo_lib.errors import ConfigError  # noqa: E402
from himo_lib.models.config import ModelConfig, get_preset  # noqa: E402
from himo_lib.models.deflowpp import DeFlowPP, parameter_count  # noqa: E402
from himo_lib.models.export import (check_scatter_reductions, export_module, export_onnx,  # noqa: E402
                                    scene_windows, sim_windows)
from himo_lib.models.files import file_sha256, save_model  # noqa: E402
from himo_lib.models.infer import load_flow_model  # noqa: E402

from tests.conftest import shared_data_dir  # noqa: E402

AV2_LOG = "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"
TINY = ModelConfig(voxel_size=(1.6, 1.6, 6.0), feat_channels=4, encoder_channels=(4, 8, 8),
                   encoder_blocks=(1, 1, 1), num_iters=2, preset="tiny")


def _with_bn_stats(model: DeFlowPP) -> DeFlowPP:
    """Non-trivial BatchNorm statistics, so that eval-mode BN is really exercised."""
    torch.manual_seed(1)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, (torch.nn.BatchNorm1d, torch.nn.BatchNorm2d)):
                m.running_mean.uniform_(-0.2, 0.2)
                m.running_var.uniform_(0.5, 2.0)
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.1, 0.1)
    return model.eval()


@pytest.fixture(scope="module")
def windows():
    """Two small simulated AV2-rig windows (pc1's frame, ground removed), plus a window with
    junk rows (out of range, NaN) in every frame."""
    wins = sim_windows(2, seed=3, max_points=6000)
    name, pc0, pc1, pch1 = wins[0]
    junk = np.array([[80.0, 0, 0], [0, 0, 9.0], [np.nan, 1, 1], [np.inf, 0, 0]], np.float32)
    wins.append((name + "+junk", np.concatenate([junk, pc0]), np.concatenate([pc1, junk]),
                 np.concatenate([junk, pch1])))
    return wins


@pytest.fixture(scope="module")
def compact_files(tmp_path_factory, windows):
    d = tmp_path_factory.mktemp("compact")
    torch.manual_seed(0)
    model = _with_bn_stats(DeFlowPP(get_preset("compact")))
    pt = save_model(d / "compact.pt", model, meta={"name": "compact-test", "trained_on": "nothing"})
    report = export_onnx(pt, d / "compact.onnx", samples=windows)
    return model, pt, d / "compact.onnx", report


def test_compact_parity(compact_files):
    _, _, onnx_path, report = compact_files
    print(report.table())
    assert report.ok and len(report.samples) == 3
    assert report.max_abs_m <= 1e-4
    assert report.samples[2].points == 6004


def test_onnx_model_metadata_and_info(compact_files):
    model, pt, onnx_path, _ = compact_files
    proto = onnx.load(str(onnx_path))
    props = {p.key: p.value for p in proto.metadata_props}
    assert json.loads(props["himo.config"]) == get_preset("compact").to_dict()
    meta = json.loads(props["himo.meta"])
    assert meta["name"] == "compact-test" and meta["exported_from"]["sha256"] == file_sha256(pt)
    ops = {n.op_type for n in proto.graph.node}
    assert "ScatterElements" in ops
    check_scatter_reductions(proto)  # every scatter has reduction=add
    fm = load_flow_model(onnx_path, device="cpu")
    assert fm.info.backend == "onnx" and fm.info.device == "CPUExecutionProvider"
    assert fm.info.version == file_sha256(onnx_path)
    assert fm.info.parameters == parameter_count(model) and fm.info.trained_on == "nothing"
    assert fm.config == get_preset("compact")


def test_onnx_dynamic_counts_and_zero_rows(compact_files, windows):
    model, _, onnx_path, _ = compact_files
    fm = load_flow_model(onnx_path, backend="onnx", device="cpu")
    _, pc0, pc1, pch1 = windows[2]
    out = fm.predict(pc0, pc1, pch1)
    assert out.shape == pc0.shape and np.isfinite(out).all()
    assert (out[:4] == 0).all()  # junk rows: exactly zero
    assert fm.predict(pc0[4:5].astype(np.float64), pc1, pch1).shape == (1, 3)
    assert fm.predict(pc0[:0], pc1, pch1).shape == (0, 3)
    one = fm.predict(pc0[4:300], pc1[:1], pch1[:1])
    with torch.no_grad():
        ref = model(*(torch.from_numpy(a) for a in (pc0[4:300], pc1[:1], pch1[:1]))).numpy()
    np.testing.assert_allclose(one, ref, atol=1e-4)


@pytest.mark.slow
def test_full_parity(tmp_path, windows):
    """The reference-size network (512², 10.3 M parameters); ~20-40 s on a 2-core CPU."""
    torch.manual_seed(0)
    model = _with_bn_stats(DeFlowPP(get_preset("full")))
    pt = save_model(tmp_path / "full.pt", model)
    report = export_onnx(pt, tmp_path / "full.onnx", samples=[windows[2]])
    print(report.table())
    assert report.ok and report.max_abs_m <= 1e-4


@pytest.mark.realdata
def test_parity_on_real_av2_frames(compact_files):
    data = shared_data_dir()
    log = None if data is None else data / "av2_sensor_test_logs" / "sensor" / "val" / AV2_LOG
    if log is None or not log.is_dir():
        pytest.skip("AV2 test log not found: expected ../shared/data/av2_sensor_test_logs beside "
                    "the repository, or set HIMO_SHARED_DATA to the shared/data folder")
    from himo_lib.io.av2 import read_av2_log

    scene = read_av2_log(log)
    samples = scene_windows(scene, sorted({0, len(scene.frames) - 2}), max_points=20000)
    model, _, onnx_path, _ = compact_files
    from himo_lib.models.export import parity

    report = parity(model, onnx_path, samples, 1e-4)
    print(report.table())
    assert report.ok and all(s.points == 20000 for s in report.samples)


def test_scatter_check_catches_index_add(tmp_path):
    """index_add_ exports to ScatterElements without reduction=add (last write wins, §5.3): the
    check must refuse such a graph, and ORT really gives a different answer for it."""
    from onnx import TensorProto, helper

    def graph(reduction):
        kw = {"reduction": reduction} if reduction else {}
        node = helper.make_node("ScatterElements", ["data", "idx", "v"], ["out"], axis=0, **kw)
        g = helper.make_graph(
            [node], "g",
            [helper.make_tensor_value_info("data", TensorProto.FLOAT, [4, 2]),
             helper.make_tensor_value_info("idx", TensorProto.INT64, [6, 2]),
             helper.make_tensor_value_info("v", TensorProto.FLOAT, [6, 2])],
            [helper.make_tensor_value_info("out", TensorProto.FLOAT, [4, 2])])
        return helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])

    bad, good = graph(None), graph("add")
    with pytest.raises(ConfigError, match="reduction=none"):
        check_scatter_reductions(bad)
    check_scatter_reductions(good)
    idx = np.repeat(np.array([[0], [0], [1], [1], [1], [3]]), 2, axis=1)
    feed = {"data": np.zeros((4, 2), np.float32), "idx": idx, "v": np.ones((6, 2), np.float32)}
    want = torch.zeros(4, 2).scatter_add(0, torch.from_numpy(idx), torch.ones(6, 2)).numpy()
    outs = []
    for proto in (bad, good):
        sess = ort.InferenceSession(proto.SerializeToString(), providers=["CPUExecutionProvider"])
        outs.append(sess.run(None, feed)[0])
    assert not np.allclose(outs[0], want) and np.allclose(outs[1], want)


def test_export_errors(tmp_path):
    model = DeFlowPP(TINY)
    with pytest.raises(ConfigError, match="opset"):
        export_module(model, tmp_path / "x.onnx", opset=13)
    with pytest.raises(ConfigError, match="does not exist"):
        export_onnx(tmp_path / "none.pt", tmp_path / "x.onnx")
    (tmp_path / "a.onnx").write_bytes(b"junk")
    with pytest.raises(ConfigError, match="already an ONNX"):
        export_onnx(tmp_path / "a.onnx", tmp_path / "x.onnx")
    with pytest.raises(ConfigError, match="not a readable ONNX"):
        load_flow_model(tmp_path / "a.onnx")
    plain = tmp_path / "plain.onnx"
    torch.onnx.export(torch.nn.Linear(3, 3), (torch.zeros(2, 3),), str(plain), dynamo=False)
    with pytest.raises(ConfigError, match="himo.config"):
        load_flow_model(plain)


# -- CLI --------------------------------------------------------------------------------------


def test_cli_export_onnx_exit_codes(tmp_path, monkeypatch):
    from himo_lib.cli import main
    import himo_lib.models.export as export_mod

    small = sim_windows(1, seed=4, max_points=3000)
    monkeypatch.setattr(export_mod, "sim_windows", lambda *a, **k: small)
    model = _with_bn_stats(DeFlowPP(TINY))
    pt = save_model(tmp_path / "tiny.pt", model)
    runner = CliRunner()
    res = runner.invoke(main, ["export-onnx", str(pt), "-o", str(tmp_path / "tiny.onnx")])
    assert res.exit_code == 0, res.output
    assert "max |Δ| m" in res.output and "OK" in res.output
    # a tolerance of 0 cannot be met by float32 ORT vs torch on thousands of points: exit 1
    res = runner.invoke(main, ["export-onnx", str(pt), "-o", str(tmp_path / "t0.onnx"),
                               "--tolerance", "0"])
    assert res.exit_code == 1, res.output
    assert "FAIL" in res.output
    res = runner.invoke(main, ["export-onnx", str(tmp_path / "missing.pt"), "-o",
                               str(tmp_path / "m.onnx")])
    assert res.exit_code == 2 and "error:" in res.output and "does not exist" in res.output


def test_cli_import_checkpoint(tmp_path):
    from himo_lib.cli import main

    runner = CliRunner()
    res = runner.invoke(main, ["import-checkpoint", str(tmp_path / "x.ckpt"), "-o",
                               str(tmp_path / "x.pt")])
    assert res.exit_code == 2 and res.output.count("\n") == 1 and "error:" in res.output
    torch.save({"state_dict": {}}, tmp_path / "bad.ckpt")
    res = runner.invoke(main, ["import-checkpoint", str(tmp_path / "bad.ckpt"), "-o",
                               str(tmp_path / "x.pt")])
    assert res.exit_code == 2 and "hyper_parameters" in res.output
