"""Importing the reference's Lightning checkpoint (issue 12 item 2).

The checkpoint is built here from a randomly initialised model with the reference's exact key
names and shapes (``model.`` prefix, GRU gates as Conv1d weights (out, in, 1)) and a
``hyper_parameters.cfg`` as the reference's Hydra config has it.
"""

from __future__ import annotations

import copy

import pytest

torch = pytest.importorskip("torch")

from himo_lib.errors import ConfigError  # noqa: E402
from himo_lib.models.checkpoint import import_checkpoint  # noqa: E402
from himo_lib.models.config import get_preset  # noqa: E402
from himo_lib.models.deflowpp import DeFlowPP  # noqa: E402
from himo_lib.models.files import file_sha256, load_model  # noqa: E402

GRU = ("head.gru.convz.weight", "head.gru.convr.weight", "head.gru.convq.weight")


def _reference_cfg(**target_extra) -> dict:
    """The shape of OpenSceneFlow's conf (config.yaml + model/deflowpp), interpolations left
    unresolved as a plain dump of the Hydra config has them."""
    return {
        "model": {"name": "deflowpp",
                  "target": {"_target_": "src.models.DeFlowPP", "voxel_size": "${voxel_size}",
                             "point_cloud_range": "${point_cloud_range}",
                             "grid_feature_size": [512, 512], "num_frames": "${num_frames}",
                             **target_extra},
                  "val_monitor": "val/Dynamic/Mean"},
        "voxel_size": [0.2, 0.2, 6], "point_cloud_range": [-51.2, -51.2, -3, 51.2, 51.2, 3],
        "num_frames": 3, "loss_fn": "seflowppLoss", "lr": 2e-4,
    }


def _lightning(model: DeFlowPP, cfg: dict) -> dict:
    state = {}
    for k, v in model.state_dict().items():
        v = v.clone()
        if k in GRU:
            v = v.unsqueeze(-1)  # Conv1d(k=1) weight: (out, in, 1)
        state["model." + k] = v
    return {"epoch": 11, "global_step": 4242, "pytorch-lightning_version": "2.0.2",
            "state_dict": state, "hyper_parameters": {"cfg": cfg}}


def _randomised(config) -> DeFlowPP:
    torch.manual_seed(7)
    model = DeFlowPP(config)
    with torch.no_grad():  # non-default BN statistics so that they must be carried over
        for m in model.modules():
            if isinstance(m, (torch.nn.BatchNorm1d, torch.nn.BatchNorm2d)):
                m.running_mean.uniform_(-0.1, 0.1)
                m.running_var.uniform_(0.5, 1.5)
                m.num_batches_tracked.fill_(1234)
    return model.eval()


@pytest.fixture(scope="module")
def reference():
    """(full-size source model, Lightning-like checkpoint dict of it)."""
    model = _randomised(get_preset("full"))
    return model, _lightning(model, _reference_cfg(num_iters=2))


@pytest.fixture(scope="module")
def coarse():
    """The reference's channels on a 1.6 m grid (64²): the same import path, but a forward
    pass costs well under a second on a 2-core CPU (the 512² one takes tens of seconds)."""
    cfg = _reference_cfg(num_iters=2) | {"voxel_size": [1.6, 1.6, 6]}
    cfg["model"]["target"]["grid_feature_size"] = [64, 64]
    model = _randomised(get_preset("full").__class__.from_dict(
        get_preset("full").to_dict() | {"voxel_size": [1.6, 1.6, 6.0], "preset": "custom"}))
    return model, _lightning(model, cfg)


def _window(n: int = 3000, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    return tuple(torch.cat([(torch.rand(n, 2, generator=g) * 2 - 1) * 40,
                            torch.rand(n, 1, generator=g) * 4 - 2], dim=1) for _ in range(3))


def test_reference_key_shapes(reference):
    _, ckpt = reference
    sd = ckpt["state_dict"]
    assert sd["model.embedder.feature_net.pfn_layers.0.0.weight"].shape == (32, 9)
    assert sd["model.head.gru.convz.weight"].shape == (192, 288, 1)
    assert sd["model.backbone.decoder_step1.u1_u2.0.weight"].shape == (384, 768, 1, 1)
    assert sd["model.backbone.decoder_step4.weight"].shape == (96, 96, 3, 3)
    assert sd["model.head.decoder.0.weight"].shape == (48, 288)


def test_import_full_carries_every_tensor(reference, tmp_path):
    model, ckpt = reference
    src = tmp_path / "seflowpp_best.ckpt"
    torch.save(ckpt, src)
    out = import_checkpoint(src, tmp_path / "seflowpp.pt")
    loaded, meta = load_model(out)
    assert loaded.config == get_preset("full")
    assert meta["source"]["file"] == "seflowpp_best.ckpt"
    assert meta["source"]["sha256"] == file_sha256(src)
    assert meta["source"]["epoch"] == 11 and meta["name"] == "seflowpp_best"
    mine = loaded.state_dict()
    for k, v in model.state_dict().items():
        assert torch.equal(mine[k], v), k


def test_import_gives_equal_outputs(coarse, tmp_path):
    model, ckpt = coarse
    torch.save(ckpt, tmp_path / "coarse.ckpt")
    loaded, _ = load_model(import_checkpoint(tmp_path / "coarse.ckpt", tmp_path / "coarse.pt"))
    assert loaded.config.grid_x == 64 and loaded.config.feat_channels == 32
    pc = _window()
    with torch.no_grad():
        torch.testing.assert_close(loaded(*pc), model(*pc), rtol=0, atol=0)


def test_import_reads_num_iters_voxel_size_and_range(reference, tmp_path):
    _, ckpt = reference
    ck = copy.copy(ckpt)
    cfg = _reference_cfg(num_iters=4)
    cfg |= {"voxel_size": [0.4, 0.4, 6], "point_cloud_range": [-51.2, -51.2, -3, 51.2, 51.2, 3]}
    cfg["model"]["target"]["grid_feature_size"] = [256, 256]
    ck["hyper_parameters"] = {"cfg": cfg}
    torch.save(ck, tmp_path / "c.ckpt")
    loaded, _ = load_model(import_checkpoint(tmp_path / "c.ckpt", tmp_path / "c.pt"))
    assert loaded.config.num_iters == 4 and loaded.config.grid_x == 256
    assert loaded.config.preset == "custom"


def _save_variant(tmp_path, ckpt, name, *, state=None, cfg=None):
    ck = dict(ckpt)
    if state is not None:
        ck["state_dict"] = state
    if cfg is not None:
        ck["hyper_parameters"] = {"cfg": cfg}
    path = tmp_path / f"{name}.ckpt"
    torch.save(ck, path)
    return path


def test_import_errors(reference, tmp_path):
    _, ckpt = reference
    sd = ckpt["state_dict"]
    out = tmp_path / "out.pt"

    missing = {k: v for k, v in sd.items() if k != "model.head.decoder.2.bias"}
    with pytest.raises(ConfigError, match="missing keys.*head.decoder.2.bias"):
        import_checkpoint(_save_variant(tmp_path, ckpt, "missing", state=missing), out)

    wrong = dict(sd) | {"model.backbone.decoder_step4.weight": torch.zeros(64, 64, 3, 3)}
    with pytest.raises(ConfigError, match=r"mis-shaped backbone.decoder_step4.weight \(64, 64"):
        import_checkpoint(_save_variant(tmp_path, ckpt, "shape", state=wrong), out)

    extra = dict(sd) | {"model.head.extra.weight": torch.zeros(3)}
    with pytest.raises(ConfigError, match="unexpected keys.*head.extra.weight"):
        import_checkpoint(_save_variant(tmp_path, ckpt, "extra", state=extra), out)

    unprefixed = dict(sd) | {"loss.weight": torch.zeros(1)}
    with pytest.raises(ConfigError, match="without the 'model.' prefix.*loss.weight"):
        import_checkpoint(_save_variant(tmp_path, ckpt, "prefix", state=unprefixed), out)

    cfg = _reference_cfg()
    cfg["model"] = {"name": "deflow", "target": {"_target_": "src.models.DeFlow"}}
    with pytest.raises(ConfigError, match="'src.models.DeFlow' is not DeFlowPP"):
        import_checkpoint(_save_variant(tmp_path, ckpt, "target", cfg=cfg), out)

    cfg = _reference_cfg() | {"num_frames": 2}
    with pytest.raises(ConfigError, match="num_frames = 2"):
        import_checkpoint(_save_variant(tmp_path, ckpt, "frames", cfg=cfg), out)

    cfg = _reference_cfg(grid_feature_size=[256, 256])
    with pytest.raises(ConfigError, match="grid_feature_size"):
        import_checkpoint(_save_variant(tmp_path, ckpt, "grid", cfg=cfg), out)

    no_cfg = tmp_path / "nocfg.ckpt"
    torch.save({"state_dict": sd}, no_cfg)
    with pytest.raises(ConfigError, match="hyper_parameters.cfg"):
        import_checkpoint(no_cfg, out)

    with pytest.raises(ConfigError, match="does not exist"):
        import_checkpoint(tmp_path / "nope.ckpt", out)
    junk = tmp_path / "junk.ckpt"
    junk.write_bytes(b"\x00" * 64)
    with pytest.raises(ConfigError, match="not a readable torch checkpoint"):
        import_checkpoint(junk, out)
    assert not out.exists()


class _PickledConfig(dict):
    """Stands in for omegaconf's DictConfig: a class that weights_only=True refuses."""


def test_pickled_config_needs_trust(coarse, tmp_path):
    model, ckpt = coarse
    cfg = ckpt["hyper_parameters"]["cfg"]
    ck = dict(ckpt) | {"hyper_parameters": {"cfg": _PickledConfig(cfg)}}
    path = tmp_path / "pickled.ckpt"
    torch.save(ck, path)
    with pytest.raises(ConfigError, match="--trust"):
        import_checkpoint(path, tmp_path / "p.pt")
    loaded, _ = load_model(import_checkpoint(path, tmp_path / "p.pt", trust=True))
    pc = _window(500, seed=1)
    with torch.no_grad():
        torch.testing.assert_close(loaded(*pc), model(*pc), rtol=0, atol=0)
