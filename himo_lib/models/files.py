"""The model-file format (``.pt``): one ``torch.save`` of a plain dict

    {"format": "himo-seflowpp/1",
     "config": ModelConfig.to_dict(),          # JSON-safe
     "state_dict": {name: tensor},             # DeFlowPP.state_dict() (BN running stats included)
     "meta": {...}}                            # JSON-safe: name, trained_on, seed, command, created…

Loaded with ``torch.load(weights_only=True)``: a model file can hold tensors and plain
containers only, never pickled code, so loading a file from elsewhere cannot run code.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any

import torch

from ..errors import ConfigError
from .config import ModelConfig
from .deflowpp import DeFlowPP

__all__ = ["FORMAT", "save_model", "load_model", "file_sha256"]

FORMAT = "himo-seflowpp/1"


def _json_safe_meta(meta: Any) -> dict:
    if meta is None:
        return {}
    if not isinstance(meta, dict):
        raise ConfigError(f"model meta: expected a dict, got {type(meta).__name__}")
    try:
        return json.loads(json.dumps(meta, allow_nan=False))
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"model meta is not JSON-safe: {exc} (fix: pass str/int/float/bool/"
                          "list/dict values only)") from None


def file_mode() -> int:
    """The mode a normally created file gets under this process's umask (0644 under 022): files
    written through ``mkstemp`` (0600) get it before they are renamed into place."""
    um = os.umask(0)
    os.umask(um)
    return 0o666 & ~um


def save_model(path: str | os.PathLike, model: DeFlowPP, *, meta: dict | None = None) -> Path:
    """Write ``model`` (its config, weights and ``meta``) to ``path`` atomically (tmp + rename).

    Returns the path written. ``meta`` must be JSON-safe.
    """
    if not isinstance(model, DeFlowPP):
        raise ConfigError(f"save_model: expected a DeFlowPP, got {type(model).__name__}")
    path = Path(path)
    payload = {
        "format": FORMAT,
        "config": model.config.to_dict(),
        "state_dict": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
        "meta": _json_safe_meta(meta),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            torch.save(payload, fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, file_mode())  # mkstemp makes 0600; a model file is read by other users (workers)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    return path


def _read_payload(path: Path, map_location: Any) -> dict:
    if not path.is_file():
        raise ConfigError(f"model file {str(path)!r} does not exist (fix: check the path, or "
                          "train/import a model first)")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # noqa: BLE001  (torch raises many kinds for a bad file)
        first = str(exc).strip().splitlines()[0][:200] if str(exc).strip() else type(exc).__name__
        raise ConfigError(f"model file {str(path)!r} is not a himo model file (.pt) "
                          f"readable with weights_only=True: {first}") from None
    if not isinstance(payload, dict) or "format" not in payload:
        raise ConfigError(f"model file {str(path)!r} is not a himo model file: no 'format' entry "
                          "(a reference Lightning checkpoint? fix: himo import-checkpoint)")
    if payload["format"] != FORMAT:
        raise ConfigError(f"model file {str(path)!r}: format {payload['format']!r} is not "
                          f"supported (this version reads {FORMAT!r})")
    for key in ("config", "state_dict"):
        if not isinstance(payload.get(key), dict):
            raise ConfigError(f"model file {str(path)!r}: missing or malformed {key!r}")
    return payload


def load_state_checked(model: DeFlowPP, state: dict, where: str) -> None:
    """``load_state_dict`` with missing/unexpected/mis-shaped keys → ConfigError naming them."""
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    shapes = sorted(k for k in set(own) & set(state)
                    if not isinstance(state[k], torch.Tensor) or state[k].shape != own[k].shape)
    problems = []
    if missing:
        problems.append(f"missing keys {missing[:8]}{' …' if len(missing) > 8 else ''}")
    if unexpected:
        problems.append(f"unexpected keys {unexpected[:8]}{' …' if len(unexpected) > 8 else ''}")
    if shapes:
        problems.append("mis-shaped " + ", ".join(
            f"{k} {tuple(getattr(state[k], 'shape', ()))} (expected {tuple(own[k].shape)})"
            for k in shapes[:8]))
    if problems:
        raise ConfigError(f"{where}: weights do not match the config: " + "; ".join(problems))
    model.load_state_dict(state, strict=True)


def load_model(path: str | os.PathLike, *,
               map_location: Any = "cpu") -> tuple[DeFlowPP, dict]:
    """Read a model file → (DeFlowPP in eval mode, meta dict).

    Missing file, not a model file, wrong format version, an invalid config or weights that do
    not fit it → ConfigError naming the path and the problem.
    """
    path = Path(path)
    payload = _read_payload(path, map_location)
    try:
        config = ModelConfig.from_dict(payload["config"])
    except (ConfigError, TypeError) as exc:
        raise ConfigError(f"model file {str(path)!r}: bad config: {exc}") from None
    model = DeFlowPP(config)
    load_state_checked(model, payload["state_dict"], f"model file {str(path)!r}")
    if isinstance(map_location, (str, torch.device)):
        model.to(map_location)
    meta = payload.get("meta") or {}
    if not isinstance(meta, dict):
        meta = {}
    return model.eval(), meta


def file_sha256(path: str | os.PathLike) -> str:
    """Hex SHA-256 of the file's bytes (the model's version)."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()
