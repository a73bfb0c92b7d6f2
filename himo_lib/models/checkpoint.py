"""Import the reference's Lightning checkpoint (SeFlow++ / DeFlow++, OpenSceneFlow) as our model file.

Layout of the reference checkpoint (reference-method.md §5.1):

- ``ckpt["state_dict"]``: the network's weights with a ``model.`` prefix; our
  :class:`~himo_lib.models.deflowpp.DeFlowPP` uses the same names, except that the GRU gates are
  ``Conv1d(k=1)`` there, weights (out, in, 1), and ``Linear`` here: they are squeezed;
- ``ckpt["hyper_parameters"]["cfg"]``: the Hydra training config. Read here:
  ``model.target._target_`` (must be DeFlowPP) / ``model.name``, ``num_frames`` (must be 3),
  ``voxel_size``, ``point_cloud_range``, ``num_iters`` (default 2), ``decoder_option`` (must be
  "gru"), ``grid_feature_size`` (must match the grid). The channel widths are the reference's
  (the ``full`` preset); they are not configurable there.

**Security.** A Lightning checkpoint pickles the Hydra config (omegaconf objects), so it cannot
be read with ``torch.load(weights_only=True)``; unpickling runs code chosen by the file's author.
:func:`import_checkpoint` first tries ``weights_only=True`` (a checkpoint holding plain
containers only, e.g. one re-saved without omegaconf, loads that way) and only with
``trust=True`` (CLI ``--trust``) falls back to full unpickling. Import only checkpoints you trust,
e.g. the authors' published files. The resulting ``.pt`` model file holds tensors and plain
containers only and is always read with ``weights_only=True``.
"""

from __future__ import annotations

import os
import pickle
import zipfile
from datetime import datetime, timezone
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from ..errors import ConfigError
from .config import ModelConfig, get_preset
from .deflowpp import DeFlowPP
from .files import file_sha256, load_state_checked, save_model

__all__ = ["import_checkpoint", "config_from_reference_cfg", "state_from_reference"]

_PREFIX = "model."
_GRU_WEIGHTS = tuple(f"head.gru.conv{g}.weight" for g in "zrq")


def _plain(cfg: Any) -> Any:
    """omegaconf DictConfig/ListConfig → plain containers (resolved); plain data as is."""
    try:
        from omegaconf import DictConfig, ListConfig, OmegaConf
    except ImportError:
        return cfg
    if isinstance(cfg, (DictConfig, ListConfig)):
        return OmegaConf.to_container(cfg, resolve=True)
    return cfg


def _resolve(value: Any, top: Mapping) -> Any:
    """Resolve a literal ``${key}`` interpolation against the top level (unresolved dumps)."""
    if isinstance(value, str) and value.startswith("${") and value.endswith("}"):
        return top.get(value[2:-1])
    return value


def config_from_reference_cfg(cfg: Any, where: str = "checkpoint") -> ModelConfig:
    """The reference's Hydra training config (``hyper_parameters.cfg``) → :class:`ModelConfig`."""
    cfg = _plain(cfg)
    if not isinstance(cfg, Mapping):
        raise ConfigError(f"{where}: hyper_parameters.cfg is not a mapping "
                          f"({type(cfg).__name__})")
    model = cfg.get("model") or {}
    model = model if isinstance(model, Mapping) else {}
    target = model.get("target") or {}
    target = target if isinstance(target, Mapping) else {}
    name = str(target.get("_target_") or model.get("name") or "")
    if not name:
        raise ConfigError(f"{where}: hyper_parameters.cfg has no model.target._target_ / model.name "
                          "(fix: import a SeFlow++/DeFlow++ checkpoint of OpenSceneFlow)")
    if name.rsplit(".", 1)[-1].lower() != "deflowpp":
        raise ConfigError(f"{where}: model target {name!r} is not DeFlowPP (this network is the "
                          "3-frame DeFlow++ of SeFlow++; other models cannot be imported)")

    def pick(key: str, default: Any = None) -> Any:
        v = _resolve(target.get(key), cfg)
        if v is None:
            v = _resolve(cfg.get(key), cfg)
        return default if v is None else v

    num_frames = pick("num_frames", 3)
    if num_frames != 3:
        raise ConfigError(f"{where}: num_frames = {num_frames!r}; DeFlow++ here needs 3 "
                          "(pch1, pc0, pc1)")
    decoder = pick("decoder_option", "gru")
    if decoder != "gru":
        raise ConfigError(f"{where}: decoder_option {decoder!r} is not supported (only 'gru')")
    full = get_preset("full")
    try:
        config = ModelConfig(
            voxel_size=tuple(pick("voxel_size", full.voxel_size)),
            point_cloud_range=tuple(pick("point_cloud_range", full.point_cloud_range)),
            feat_channels=full.feat_channels, encoder_channels=full.encoder_channels,
            encoder_blocks=full.encoder_blocks, num_iters=int(pick("num_iters", 2)),
            num_frames=3, preset="full")
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: bad network config: {exc}") from None
    if config.to_dict() | {"preset": "x"} != full.to_dict() | {"preset": "x"}:
        config = ModelConfig.from_dict(config.to_dict() | {"preset": "custom"})
    grid = pick("grid_feature_size")
    if grid is not None and list(grid) != [config.grid_x, config.grid_y]:
        raise ConfigError(f"{where}: grid_feature_size {list(grid)} does not match the voxel grid "
                          f"{[config.grid_x, config.grid_y]} of voxel_size/point_cloud_range")
    return config


def state_from_reference(state: Mapping[str, Any], where: str = "checkpoint") -> dict:
    """Reference ``state_dict`` → ours: strip ``model.``, squeeze the GRU Conv1d weights.

    Keys without the prefix → ConfigError listing them (this is not a Lightning checkpoint of
    the network, or a different wrapper)."""
    out, foreign = {}, []
    for k, v in state.items():
        if not isinstance(k, str) or not k.startswith(_PREFIX):
            foreign.append(str(k))
            continue
        k = k[len(_PREFIX):]
        if k in _GRU_WEIGHTS and isinstance(v, torch.Tensor) and v.dim() == 3 and v.shape[-1] == 1:
            v = v.squeeze(-1)
        out[k] = v
    if foreign:
        raise ConfigError(f"{where}: state_dict keys without the 'model.' prefix: "
                          f"{sorted(foreign)[:8]}{' …' if len(foreign) > 8 else ''}")
    return out


def _load(path: Path, trust: bool) -> Any:
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        if not zipfile.is_zipfile(path):  # torch.save writes a zip: this is a broken file
            msg = str(exc).strip().splitlines()[0][:200] if str(exc).strip() else "unpickling failed"
            raise ConfigError(f"checkpoint {str(path)!r} is not a readable torch checkpoint: "
                              f"{msg}") from None
        if not trust:
            raise ConfigError(
                f"checkpoint {str(path)!r} pickles Python objects (the Lightning/Hydra config) "
                "and cannot be read safely (weights_only=True); unpickling can run code chosen "
                "by its author (fix: only if you trust the file, pass --trust / trust=True)"
            ) from None
    except Exception as exc:  # noqa: BLE001  (torch raises many kinds for a bad file)
        msg = str(exc).strip().splitlines()[0][:200] if str(exc).strip() else type(exc).__name__
        raise ConfigError(f"checkpoint {str(path)!r} is not a readable torch checkpoint: "
                          f"{msg}") from None
    try:
        return torch.load(path, map_location="cpu", weights_only=False)
    except ModuleNotFoundError as exc:
        raise ConfigError(f"checkpoint {str(path)!r} needs the Python module {exc.name!r} to be "
                          f"unpickled (fix: pip install {exc.name})") from None
    except Exception as exc:  # noqa: BLE001
        msg = str(exc).strip().splitlines()[0][:200] if str(exc).strip() else type(exc).__name__
        raise ConfigError(f"checkpoint {str(path)!r} is not a readable torch checkpoint: "
                          f"{msg}") from None


def import_checkpoint(ckpt_path: str | os.PathLike, output: str | os.PathLike, *,
                      trust: bool = False, name: str | None = None) -> Path:
    """Map the reference Lightning checkpoint ``ckpt_path`` onto :class:`DeFlowPP` and write our
    model file ``output`` (:func:`~himo_lib.models.files.save_model`).

    ``trust=True`` allows full unpickling (needed for checkpoints holding omegaconf objects; see
    the module docstring). The file's meta records the source file name and sha256.
    Unreadable file, wrong model target, unknown/missing/mis-shaped keys → ConfigError.
    """
    ckpt_path = Path(ckpt_path)
    where = f"checkpoint {str(ckpt_path)!r}"
    if not ckpt_path.is_file():
        raise ConfigError(f"{where} does not exist (fix: check the path)")
    ckpt = _load(ckpt_path, trust)
    if not isinstance(ckpt, Mapping) or not isinstance(ckpt.get("state_dict"), Mapping):
        raise ConfigError(f"{where} has no 'state_dict' mapping: not a Lightning checkpoint "
                          "(a himo model file needs no import)")
    hyper = ckpt.get("hyper_parameters")
    hyper = _plain(hyper)
    if not isinstance(hyper, Mapping) or "cfg" not in hyper:
        raise ConfigError(f"{where} has no hyper_parameters.cfg (the training config that says "
                          "which network it is)")
    config = config_from_reference_cfg(hyper["cfg"], where)
    model = DeFlowPP(config)
    load_state_checked(model, state_from_reference(ckpt["state_dict"], where), where)
    meta = {
        "name": name or ckpt_path.stem,
        "trained_on": "reference checkpoint",
        "source": {"file": ckpt_path.name, "sha256": file_sha256(ckpt_path),
                   "format": "OpenSceneFlow Lightning checkpoint"},
        "command": "import-checkpoint",
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    }
    for key in ("epoch", "global_step"):
        if isinstance(ckpt.get(key), int):
            meta["source"][key] = ckpt[key]
    return save_model(output, model.eval(), meta=meta)
