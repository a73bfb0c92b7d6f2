"""Estimator options from text or JSON, checked against each estimator's typed configuration.

The same parser serves every entry point: ``himo undistort --option voxel_m=0.5`` (text pairs),
and the service's request parameters (JSON values). An unknown option, a value of the wrong type
or out of range is a :class:`~himo_lib.errors.ConfigError` naming the option, the estimator and
what is allowed — never a crash deep inside the estimator.

    parse_options("rigid", ["voxel_m=0.5", "axis_sweep=false"])  # {'voxel_m': 0.5, 'axis_sweep': False}
    option_types("rigid")["voxel_m"]                             # float
"""

from __future__ import annotations

import math
from dataclasses import fields
from typing import Any, Iterable, Mapping, Union

from ..errors import ConfigError
from . import REGISTRY

__all__ = ["option_types", "parse_options"]

_TRUE = {"1", "true", "yes", "on"}
_FALSE = {"0", "false", "no", "off"}


def option_types(name: str) -> dict[str, type]:
    """Option name → Python type (bool, int, float, str, tuple) of estimator ``name``."""
    if name not in REGISTRY:
        raise ConfigError(f"unknown estimator {name!r}; choose one of: {', '.join(REGISTRY)}")
    if name in ("rigid", "rigid-da"):
        from .rigid import RigidConfig

        by_name = {"bool": bool, "int": int, "float": float, "str": str}
        return {f.name: by_name.get(str(f.type), str) for f in fields(RigidConfig)}
    if name == "nsfp":
        from .nsfp import DEFAULTS

        return {k: (type(v) if v is not None else int) for k, v in DEFAULTS.items()}
    if name == "file":
        return {"path": str, "flow_key": str, "flow_kind": str}
    if name == "seflowpp":
        from .seflowpp import OPTION_TYPES

        return dict(OPTION_TYPES)
    return {}  # none, gt: no options


def _coerce(name: str, key: str, value: Any, typ: type) -> Any:
    where = f"option {key!r} of estimator {name!r}"
    if isinstance(value, str):
        text = value.strip()
        if typ is bool:
            if text.lower() in _TRUE:
                return True
            if text.lower() in _FALSE:
                return False
            raise ConfigError(f"{where}: {value!r} is not a boolean; use true or false")
        if typ is int:
            try:
                return int(text)
            except ValueError:
                raise ConfigError(f"{where}: {value!r} is not a whole number") from None
        if typ is float:
            try:
                v = float(text)
            except ValueError:
                raise ConfigError(f"{where}: {value!r} is not a number") from None
            if not math.isfinite(v):
                raise ConfigError(f"{where}: {value!r} must be finite")
            return v
        if typ is tuple:
            try:
                return tuple(float(x) for x in text.strip("()[] ").split(","))
            except ValueError:
                raise ConfigError(f"{where}: {value!r} is not a comma-separated list of numbers") from None
        return text
    # JSON values (the service's requests)
    if typ is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{where}: {value!r} is not a boolean; use true or false")
    if typ is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise ConfigError(f"{where}: {value!r} is not a whole number")
    if typ is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
            return float(value)
        raise ConfigError(f"{where}: {value!r} is not a finite number")
    if typ is tuple:
        if isinstance(value, (list, tuple)) and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                     for x in value):
            return tuple(float(x) for x in value)
        raise ConfigError(f"{where}: {value!r} is not a list of numbers")
    if isinstance(value, str):
        return value
    raise ConfigError(f"{where}: {value!r} is not a string")


def parse_options(name: str, options: Union[Iterable[str], Mapping[str, Any], None]) -> dict[str, Any]:
    """Typed options of estimator ``name`` from ``key=value`` texts or a JSON mapping.

    The result is checked by building the estimator's configuration, so a value out of range fails
    here too (e.g. ``rigid``'s ``voxel_m=-1``)."""
    if not options:
        return {}
    types = option_types(name)
    if isinstance(options, Mapping):
        pairs = list(options.items())
    else:
        pairs = []
        for text in options:
            key, sep, value = str(text).partition("=")
            if not sep or not key.strip():
                raise ConfigError(f"option {text!r}: write it as key=value (e.g. voxel_m=0.5)")
            pairs.append((key.strip(), value))
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key not in types:
            known = ", ".join(sorted(types)) or "none (it takes no options)"
            raise ConfigError(f"option {key!r} is not an option of estimator {name!r}; known: {known}")
        out[key] = _coerce(name, key, value, types[key])
    if name in ("rigid", "rigid-da"):
        from .rigid import RigidConfig

        RigidConfig(**out)  # range checks (__post_init__)
    elif name == "nsfp":
        from .nsfp import _check_cfg

        _check_cfg(out)
    elif name == "seflowpp":
        from .seflowpp import check_options

        check_options(out)
    return out
