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

__all__ = ["load_scene", "scene_kind", "ouster_siblings", "is_scene_folder", "list_scenes"]

#: File suffixes read as OpenSceneFlow HDF5 scenes when a folder is listed.
H5_SUFFIXES = (".h5", ".hdf5")


def ouster_siblings(path: Path) -> tuple[Optional[Path], Optional[Path]]:
    """Metadata JSON and KITTI poses stored beside an Ouster recording, if any.

    The JSON is ``<stem>.json`` or the longest ``*.json`` whose name is a prefix of the recording's
    (ouster-sdk's test data names them so); poses are ``<stem>_poses_kitti.txt``.
    """
    meta = path.with_suffix(".json")
    if not meta.is_file():
        cands = [j for j in path.parent.glob("*.json") if path.stem.startswith(j.stem)]
        meta = max(cands, key=lambda j: len(j.stem)) if cands else None
    poses = path.with_name(path.stem + "_poses_kitti.txt")
    return meta, (poses if poses.is_file() else None)


def scene_kind(path: str | os.PathLike) -> str:
    """``"h5"``, ``"av2"`` (a log folder with ``sensors/lidar``) or ``"ouster"`` (``.pcap``/``.osf``)."""
    p = Path(path)
    if p.is_dir():
        if (p / "sensors" / "lidar").is_dir():
            return "av2"
        raise InputError(str(p), "is a folder but not an Argoverse 2 log (no sensors/lidar inside)",
                         "pass an OpenSceneFlow .h5 file, an AV2 log folder or an Ouster .pcap/.osf "
                         "(`himo undistort FOLDER -o OUT_DIR` compensates a folder of scenes)")
    if p.suffix.lower() in (".pcap", ".osf"):
        return "ouster"
    return "h5"


def is_scene_folder(path: str | os.PathLike) -> bool:
    """True for a folder of scenes (h5 files, AV2 logs, Ouster recordings), e.g. an AV2 split
    folder such as ``val/``, as opposed to one AV2 log folder."""
    p = Path(path)
    return p.is_dir() and not (p / "sensors" / "lidar").is_dir()


def list_scenes(folder: str | os.PathLike) -> list[Path]:
    """The scenes directly inside ``folder``, sorted by name: OpenSceneFlow ``.h5``/``.hdf5`` files,
    AV2 log folders (a split folder such as ``val/`` holds those) and Ouster ``.pcap``/``.osf``
    recordings. Hidden entries are skipped. An empty folder is an error naming what it may hold."""
    p = Path(folder)
    if not p.is_dir():
        raise InputError(str(p), "is not a folder", "pass a folder of scenes or one scene")
    out = []
    for child in sorted(p.iterdir()):
        if child.name.startswith("."):
            continue
        if child.is_dir() and (child / "sensors" / "lidar").is_dir():
            out.append(child)
        elif child.is_file() and child.suffix.lower() in (*H5_SUFFIXES, ".pcap", ".osf"):
            out.append(child)
    if not out:
        raise InputError(str(p), "holds no scenes (no .h5/.hdf5 files, AV2 log folders with "
                         "sensors/lidar, or .pcap/.osf recordings)",
                         "pass a folder of OpenSceneFlow .h5 scenes or an AV2 split folder (e.g. val/)")
    return out


def load_scene(path: str | os.PathLike, *, sensor_period_s: Optional[float] = None,
               meta: str | os.PathLike | None = None, poses: str | os.PathLike | None = None) -> Scene:
    """Read a scene from any supported input (see :func:`scene_kind`).

    ``meta`` (sensor metadata JSON, .pcap only) and ``poses`` (KITTI/TUM/CSV, see
    :func:`himo_lib.io.raw.read_poses`) are for raw Ouster recordings; when not given, the files
    beside the recording are used (:func:`ouster_siblings`). For other inputs they are an error.
    """
    p = Path(path)
    if not p.exists():
        raise InputError(str(p), "does not exist", "check the path")
    kind = scene_kind(p)
    if kind != "ouster" and (meta is not None or poses is not None):
        flag = "--meta" if meta is not None else "--poses"
        raise InputError(flag, f"is for raw Ouster recordings (.pcap/.osf), not a {kind} input",
                         f"drop {flag}: {'AV2 logs and h5 scenes carry their own poses' if poses else 'only pcap needs it'}")
    if kind == "av2":
        from .av2 import read_av2_log

        return read_av2_log(p)
    if kind == "ouster":
        from .raw import read_ouster

        sib_meta, sib_poses = ouster_siblings(p)
        if p.suffix.lower() == ".osf":
            sib_meta = None  # an OSF file embeds its metadata (ouster-sdk refuses 'meta' for it)
        return read_ouster(p, meta_path=meta if meta is not None else sib_meta,
                           poses_path=poses if poses is not None else sib_poses,
                           sensor_period_s=sensor_period_s)
    from .h5 import read_scene

    return read_scene(p, sensor_period_s=sensor_period_s)
