"""Readers and writers. Each file format is imported in exactly one module:

* :mod:`.h5` — OpenSceneFlow HDF5 scenes (input and results)
* :mod:`.av2` — Argoverse 2 sensor logs (feather sweeps, poses, annotations → GT flow)
* :mod:`.raw` — raw, not ego-motion-compensated sweeps (Ouster pcap/OSF) with SE(3) de-skewing
* :mod:`.leaderboard` — the HiMo leaderboard zip of per-frame ``comp_dis`` feathers

:func:`load_scene` picks the reader from the path.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Optional

from ..errors import InputError
from ..types import Scene

__all__ = ["load_scene", "scene_kind"]


def scene_kind(path: str | os.PathLike) -> str:
    """``"h5"``, ``"av2"`` (a log folder with ``sensors/lidar``) or ``"ouster"`` (``.pcap``/``.osf``)."""
    p = Path(path)
    if p.is_dir():
        if (p / "sensors" / "lidar").is_dir():
            return "av2"
        raise InputError(str(p), "is a folder but not an Argoverse 2 log (no sensors/lidar inside)",
                         "pass an OpenSceneFlow .h5 file, an AV2 log folder or an Ouster .pcap/.osf")
    if p.suffix.lower() in (".pcap", ".osf"):
        return "ouster"
    return "h5"


def load_scene(path: str | os.PathLike, *, sensor_period_s: Optional[float] = None) -> Scene:
    """Read a scene from any supported input (see :func:`scene_kind`)."""
    p = Path(path)
    if not p.exists():
        raise InputError(str(p), "does not exist", "check the path")
    kind = scene_kind(p)
    if kind == "av2":
        from .av2 import read_av2_log

        return read_av2_log(p)
    if kind == "ouster":
        from .raw import read_ouster

        return read_ouster(p, sensor_period_s=sensor_period_s)
    from .h5 import read_scene

    return read_scene(p, sensor_period_s=sensor_period_s)
