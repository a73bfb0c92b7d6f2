"""DeFlow++ network, its config, the .pt model files and the inference runtime (issue 12)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from himo_lib.errors import ConfigError, InputError  # noqa: E402
from himo_lib.models.config import PRESETS, ModelConfig, get_preset  # noqa: E402
from himo_lib.models.deflowpp import DeFlowPP, parameter_count  # noqa: E402
from himo_lib.models.files import FORMAT, file_sha256, load_model, save_model  # noqa: E402
from himo_lib.models.infer import TorchFlowModel, load_flow_model  # noqa: E402

#: the smallest legal network: quick to build and run in every test below
TINY = ModelConfig(voxel_size=(1.6, 1.6, 6.0), feat_channels=4, encoder_channels=(4, 8, 8),
                   encoder_blocks=(1, 1, 1), num_iters=2, preset="tiny")


def _cloud(n: int, seed: int, half: float = 40.0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    xy = (torch.rand(n, 2, generator=g) * 2 - 1) * half
    z = torch.rand(n, 1, generator=g) * 4 - 2
    return torch.cat([xy, z], dim=1)


def _window(n0=600, n1=650, nh=620, seed=0):
    return _cloud(n0, seed), _cloud(n1, seed + 1), _cloud(nh, seed + 2)


def _trained_bn(model: DeFlowPP) -> DeFlowPP:
    """Give the BatchNorms non-trivial running statistics (one training step's worth)."""
    model.train()
    with torch.no_grad():
        for _ in range(2):
            model.forward_batch([_window(seed=5), _window(300, 320, 310, seed=9)])
    return model.eval()


# -- config ------------------------------------------------------------------------------------


def test_full_preset_has_the_reference_parameter_count():
    # reference-method.md §5.1: DeFlow++ / SeFlow++ = 10,264,771 (one broken layer changes it)
    assert parameter_count(DeFlowPP(get_preset("full"))) == 10_264_771


def test_compact_preset_parameter_count_and_grid():
    cfg = get_preset("compact")
    assert (cfg.grid_x, cfg.grid_y) == (256, 256)
    n = parameter_count(DeFlowPP(cfg))
    print("compact parameters", n)
    assert n == 976_675
    assert n * 4 < 10e6  # float32 file ≤ 10 MB


def test_full_preset_fields():
    cfg = get_preset("full")
    assert cfg.voxel_size == (0.2, 0.2, 6.0)
    assert cfg.point_cloud_range == (-51.2, -51.2, -3.0, 51.2, 51.2, 3.0)
    assert (cfg.grid_x, cfg.grid_y, cfg.feat_channels, cfg.num_iters) == (512, 512, 32, 2)
    assert cfg.decoder_channels == ((768, 384, 384), (384, 192, 192), (192, 96, 96))


def test_config_round_trip_is_json_safe():
    for cfg in (*PRESETS.values(), TINY):
        d = json.loads(json.dumps(cfg.to_dict()))
        assert ModelConfig.from_dict(d) == cfg


@pytest.mark.parametrize("change, field", [
    ({"voxel_size": (0.2, 0.0, 6.0)}, "voxel_size[1]"),
    ({"voxel_size": (0.3, 0.2, 6.0)}, "voxel_size[0]"),        # 102.4 / 0.3 is not whole
    ({"voxel_size": (0.8, 0.8, 6.0), "point_cloud_range": (-50, -50, -3, 50, 50, 3)},
     "voxel_size[0]"),                                        # 125 cells: not divisible by 8
    ({"point_cloud_range": (-51.2, -51.2, 3, 51.2, 51.2, -3)}, "point_cloud_range"),
    ({"voxel_size": (0.2, 0.2, 3.0)}, "voxel_size[2]"),        # pillars need one z cell
    ({"feat_channels": 0}, "feat_channels"),
    ({"encoder_blocks": (4, 0, 6)}, "encoder_blocks[1]"),
    ({"num_iters": 0}, "num_iters"),
    ({"num_frames": 2}, "num_frames"),
    ({"voxel_size": (0.2, "a", 6.0)}, "voxel_size"),
    ({"point_cloud_range": (0, 1, 2)}, "point_cloud_range"),
])
def test_config_validation_names_the_field(change, field):
    d = get_preset("full").to_dict() | change
    with pytest.raises(ConfigError, match=field.replace("[", r"\[").replace("]", r"\]")):
        ModelConfig.from_dict(d)


def test_config_unknown_key_and_unknown_preset():
    with pytest.raises(ConfigError, match="'voxel'"):
        ModelConfig.from_dict(get_preset("full").to_dict() | {"voxel": 1})
    with pytest.raises(ConfigError, match="compact.*full"):
        get_preset("huge")


# -- forward -----------------------------------------------------------------------------------


def test_out_of_range_and_non_finite_points_get_exactly_zero():
    model = _trained_bn(DeFlowPP(TINY))
    pc0, pc1, pch1 = _window()
    bad = torch.tensor([[60.0, 0.0, 0.0], [0.0, -51.3, 0.0], [0.0, 0.0, 3.5], [0.0, 0.0, -3.0001],
                        [math.nan, 1.0, 1.0], [math.inf, 0.0, 0.0], [1e30, 1e30, 0.0]])
    pc0_bad = torch.cat([pc0[:100], bad, pc0[100:]])
    pc1_bad = torch.cat([pc1, bad])  # junk in the other frames must not leak either
    with torch.no_grad():
        flow = model(pc0_bad, pc1_bad, torch.cat([bad, pch1]))
        clean = model(pc0, pc1, pch1)
    assert flow.shape == pc0_bad.shape and flow.dtype == torch.float32
    assert torch.isfinite(flow).all()
    assert (flow[100:107] == 0).all()
    assert (flow[:100] != 0).any(dim=1).all()
    # invalid points are ignored, not merely zeroed: the others' flow is as without them
    torch.testing.assert_close(torch.cat([flow[:100], flow[107:]]), clean, rtol=1e-5, atol=1e-5)


def test_dynamic_point_counts_including_one_and_zero():
    model = DeFlowPP(TINY).eval()
    pc0, pc1, pch1 = _window()
    with torch.no_grad():
        assert model(pc0[:1], pc1, pch1).shape == (1, 3)
        assert model(pc0[:0], pc1, pch1).shape == (0, 3)
        out = model(pc0, pc1[:0], pch1[:0])  # empty neighbour frames: still a prediction
        assert out.shape == pc0.shape and torch.isfinite(out).all()


def test_forward_rejects_bad_shapes_with_input_error():
    model = DeFlowPP(TINY).eval()
    pc0, pc1, pch1 = _window()
    with pytest.raises(InputError, match="pc1"):
        model(pc0, pc1[:, :2], pch1)
    with pytest.raises(InputError, match="pch1"):
        model(pc0, pc1, pch1.to(torch.int64))
    with pytest.raises(InputError, match="samples"):
        model.forward_batch([])


def test_forward_batch_equals_forward_per_sample():
    model = _trained_bn(DeFlowPP(TINY))
    samples = [_window(600, 650, 620, seed=1), _window(250, 700, 400, seed=2),
               _window(1, 30, 20, seed=3)]
    with torch.no_grad():
        batched = model.forward_batch(samples)
        single = [model(*s) for s in samples]
    assert [b.shape for b in batched] == [s.shape for s in single]
    for b, s in zip(batched, single):
        torch.testing.assert_close(b, s, rtol=1e-5, atol=1e-6)


def test_forward_batch_trains():
    model = DeFlowPP(TINY).train()
    samples = [_window(seed=1), _window(200, 220, 210, seed=2)]
    flows = model.forward_batch(samples)
    loss = sum((f ** 2).mean() for f in flows)
    loss.backward()
    grads = [p.grad for p in model.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    # the embedder runs once per frame (pch1, pc0, pc1), as in the reference
    assert model.embedder.feature_net.pfn_layers[0][1].num_batches_tracked.item() == 3


def test_initialisation_follows_the_reference():
    model = DeFlowPP(get_preset("compact"))
    conv = model.backbone.encoder_step_2[0].conv
    bound = math.sqrt(6.0 / ((conv.in_channels + conv.out_channels) * 9))
    assert conv.weight.abs().max() <= bound and conv.weight.abs().max() > 0.9 * bound
    assert (conv.bias == 0).all() and (model.head.decoder[0].bias == 0).all()
    bn = model.backbone.encoder_step_1[0].batchnorm
    assert (bn.weight == 1).all() and (bn.bias == 0).all()
    # GRU gates keep the PyTorch default (non-zero bias within 1/sqrt(fan_in))
    gz = model.head.gru.convz
    assert gz.bias.abs().max() > 0 and gz.bias.abs().max() <= 1 / math.sqrt(gz.in_features)


def test_reference_key_names():
    keys = set(DeFlowPP(get_preset("full")).state_dict())
    for k in ("embedder.feature_net.pfn_layers.0.0.weight",
              "embedder.feature_net.pfn_layers.0.1.running_var",
              "backbone.encoder_step_1.0.conv.weight", "backbone.encoder_step_3.5.batchnorm.bias",
              "backbone.decoder_step1.u1_u2.0.weight", "backbone.decoder_step3.u3.bias",
              "backbone.decoder_step2.u4_u5.1.weight", "backbone.decoder_step4.weight",
              "head.offset_encoder.weight", "head.gru.convq.bias", "head.decoder.2.weight"):
        assert k in keys, k


# -- model files -----------------------------------------------------------------------------


def test_model_file_round_trip(tmp_path):
    model = _trained_bn(DeFlowPP(TINY))
    meta = {"name": "tiny", "trained_on": "sim", "seed": 3, "command": "pytest"}
    path = save_model(tmp_path / "m.pt", model, meta=meta)
    assert not list(tmp_path.glob("*.tmp"))
    loaded, meta2 = load_model(path)
    assert meta2 == meta and not loaded.training and loaded.config == TINY
    pc = _window()
    with torch.no_grad():
        torch.testing.assert_close(loaded(*pc), model(*pc), rtol=0, atol=0)
    assert len(file_sha256(path)) == 64


def test_model_file_errors(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_model(tmp_path / "missing.pt")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a torch file")
    with pytest.raises(ConfigError, match="junk.pt.*not a himo model file"):
        load_model(junk)
    other = tmp_path / "other.pt"
    torch.save({"state_dict": {}}, other)
    with pytest.raises(ConfigError, match="no 'format'"):
        load_model(other)
    model = DeFlowPP(TINY)
    payload = {"format": "himo-seflowpp/99", "config": TINY.to_dict(),
               "state_dict": model.state_dict(), "meta": {}}
    torch.save(payload, tmp_path / "v99.pt")
    with pytest.raises(ConfigError, match="himo-seflowpp/99"):
        load_model(tmp_path / "v99.pt")
    state = dict(model.state_dict())
    state.pop("head.decoder.2.bias")
    torch.save(payload | {"format": FORMAT, "state_dict": state}, tmp_path / "missing_key.pt")
    with pytest.raises(ConfigError, match="missing keys.*head.decoder.2.bias"):
        load_model(tmp_path / "missing_key.pt")
    state = dict(model.state_dict()) | {"head.decoder.2.bias": torch.zeros(4)}
    torch.save(payload | {"format": FORMAT, "state_dict": state}, tmp_path / "shape.pt")
    with pytest.raises(ConfigError, match=r"mis-shaped head.decoder.2.bias \(4,\)"):
        load_model(tmp_path / "shape.pt")
    bad_cfg = TINY.to_dict() | {"num_iters": -1}
    torch.save(payload | {"format": FORMAT, "config": bad_cfg}, tmp_path / "cfg.pt")
    with pytest.raises(ConfigError, match="bad config.*num_iters"):
        load_model(tmp_path / "cfg.pt")
    with pytest.raises(ConfigError, match="JSON"):
        save_model(tmp_path / "x.pt", model, meta={"when": object()})


def test_model_file_refuses_pickled_code(tmp_path):
    class Evil:
        def __reduce__(self):
            return (print, ("pwned",))

    path = tmp_path / "evil.pt"
    torch.save({"format": FORMAT, "config": TINY.to_dict(), "state_dict": {}, "meta": Evil()},
               path)
    with pytest.raises(ConfigError, match="weights_only"):
        load_model(path)


# -- inference runtime (torch backend; the ONNX one is in test_models_onnx.py) -----------------


def test_load_flow_model_torch_backend(tmp_path):
    model = _trained_bn(DeFlowPP(TINY))
    path = save_model(tmp_path / "tiny.pt", model, meta={"name": "tiny-net", "trained_on": "sim"})
    fm = load_flow_model(path, device="cpu")
    assert fm.config == TINY
    info = fm.info.to_dict()
    assert info == {"name": "tiny-net", "version": file_sha256(path), "preset": "tiny",
                    "parameters": parameter_count(model), "trained_on": "sim",
                    "backend": "torch", "device": "cpu", "path": str(path)}
    pc = [t.numpy() for t in _window()]
    out = fm.predict(pc[0].astype(np.float64), pc[1], pc[2])
    assert out.dtype == np.float32 and out.shape == pc[0].shape
    with torch.no_grad():
        np.testing.assert_allclose(out, model(*map(torch.from_numpy, pc)).numpy(), atol=1e-6)
    assert fm.predict(pc[0][:0], pc[1], pc[2]).shape == (0, 3)
    with pytest.raises(InputError, match="pc0"):
        fm.predict(pc[0][:, :2], pc[1], pc[2])
    with pytest.raises(InputError, match="pch1"):
        fm.predict(pc[0], pc[1], pc[2].astype(np.int32))


def test_load_flow_model_errors(tmp_path):
    path = save_model(tmp_path / "tiny.pt", DeFlowPP(TINY))
    with pytest.raises(ConfigError, match="export"):
        load_flow_model(path, backend="onnx")
    (tmp_path / "x.onnx").write_bytes(b"junk")
    with pytest.raises(ConfigError, match="backend 'onnx'"):
        load_flow_model(tmp_path / "x.onnx", backend="torch")
    with pytest.raises(ConfigError, match="backend"):
        load_flow_model(path, backend="tensorrt")
    with pytest.raises(ConfigError, match="device"):
        load_flow_model(path, device="tpu")
    with pytest.raises(ConfigError, match="suffix"):
        load_flow_model(tmp_path / "model.bin")
    with pytest.raises(ConfigError, match="does not exist"):
        load_flow_model(tmp_path / "gone.pt")
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match="cuda"):
            load_flow_model(path, device="cuda")


def test_from_module_keeps_training_mode():
    model = DeFlowPP(TINY).train()
    fm = TorchFlowModel.from_module(model, name="val")
    assert fm.info.version == "unsaved" and fm.info.name == "val"
    assert fm.info.parameters == parameter_count(model)
    pc = [t.numpy() for t in _window()]
    out = fm.predict(*pc)
    assert model.training and out.shape == pc[0].shape
    with pytest.raises(ConfigError):
        TorchFlowModel.from_module(torch.nn.Linear(2, 2))


def test_model_files_are_readable_by_other_users(tmp_path):
    """Written atomically through mkstemp (0600), a model file still gets the umask's mode: the
    workers that load it run as another user than the one who trained or exported it."""
    import os
    import stat

    old = os.umask(0o022)
    try:
        path = save_model(tmp_path / "m.pt", DeFlowPP(get_preset("compact")))
    finally:
        os.umask(old)
    assert stat.S_IMODE(path.stat().st_mode) == 0o644
