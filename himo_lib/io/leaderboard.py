"""The HiMo leaderboard submission zip (reference-method.md §2.1, ``save_zip.py``).

Layout, one member per frame::

    <scene_id>/<frame key>.feather       (the frame key is the AV2 timestamp in ns)

Each member is a Feather (Arrow IPC v2) table with exactly three float32 columns
``comp_dis_x_m, comp_dis_y_m, comp_dis_z_m``: the correction vector D of every point of the
frame's full ``lidar`` array, **one row per input point, in input order, ground included** (the
server applies the evaluation masks itself). Feather's default (lz4) buffer compression is used;
the zip members are stored, not deflated again.
"""

from __future__ import annotations

import os
import re
import tempfile
import zipfile
from pathlib import Path
from typing import Iterable, Union

import numpy as np

from ..errors import FormatError, InputError
from ..types import SceneResult

__all__ = ["write_submission_zip", "read_submission_zip", "COLUMNS"]

#: The three columns of a submission member, in this order.
COLUMNS = ("comp_dis_x_m", "comp_dis_y_m", "comp_dis_z_m")

_NAME_PART = re.compile(r"^[A-Za-z0-9._-]+$")
_MEMBER = re.compile(r"^([A-Za-z0-9._-]+)/([A-Za-z0-9._-]+)\.feather$")


def _pa():
    import pyarrow as pa
    import pyarrow.feather as feather

    return pa, feather


def _check_name(field: str, value: str) -> str:
    value = str(value)
    if not value or value in (".", "..") or not _NAME_PART.match(value):
        raise InputError(field, f"{value!r} cannot be a zip path component",
                         "use letters, digits, '.', '_' or '-' only (no '/')")
    return value


def _feather_bytes(comp_dis: np.ndarray) -> bytes:
    pa, feather = _pa()
    table = pa.table({name: pa.array(comp_dis[:, i], type=pa.float32())
                      for i, name in enumerate(COLUMNS)})
    sink = pa.BufferOutputStream()
    feather.write_feather(table, sink)
    return sink.getvalue().to_pybytes()


def write_submission_zip(results: Union[Iterable[SceneResult], SceneResult],
                         path: str | os.PathLike) -> Path:
    """Write HiMo results as a leaderboard zip; returns the path written.

    Args:
        results: one :class:`SceneResult` or several (distinct ``scene_id``\\ s).
        path: the ``.zip`` to create (replaced atomically: written to a temporary file in the same
            folder, then renamed; a failed write leaves no partial file).
    Raises:
        InputError: a frame's ``comp_dis`` is not (N, 3) finite, or scene ids / frame keys are
            duplicated or not usable as zip path components.
    """
    if isinstance(results, SceneResult):
        results = [results]
    path = Path(path)
    members: list[tuple[str, np.ndarray]] = []
    seen: set[str] = set()
    for s_i, sr in enumerate(results):
        if not isinstance(sr, SceneResult):
            raise InputError(f"results[{s_i}]", f"is a {type(sr).__name__}, not a SceneResult")
        scene = _check_name(f"results[{s_i}].scene_id", sr.scene_id)
        for f_i, fr in enumerate(sr.frames):
            field = f"{scene}/frames[{f_i}]"
            key = _check_name(f"{field}.key", fr.key)
            arcname = f"{scene}/{key}.feather"
            if arcname in seen:
                raise InputError(field, f"member {arcname!r} appears twice",
                                 "scene ids and frame keys must be unique")
            seen.add(arcname)
            cd = np.asarray(fr.comp_dis)
            if cd.ndim != 2 or cd.shape[1] != 3 or cd.dtype.kind not in "iuf":
                raise InputError(f"{field}.comp_dis", f"has shape {cd.shape} / dtype {cd.dtype}; "
                                 "expected (N, 3) floats")
            cd = np.ascontiguousarray(cd, dtype=np.float32)
            if not np.all(np.isfinite(cd)):
                raise InputError(f"{field}.comp_dis", "has NaN/Inf values",
                                 "the leaderboard needs a finite correction for every point")
            members.append((arcname, cd))
    if not members:
        raise InputError("results", "holds no frames", "give at least one SceneResult with frames")

    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            with zipfile.ZipFile(fh, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
                for arcname, cd in members:
                    zf.writestr(arcname, _feather_bytes(cd))
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o644)  # a submission is shared (mkstemp makes 0600)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    return path


def read_submission_zip(path: str | os.PathLike) -> dict[tuple[str, str], np.ndarray]:
    """Read a leaderboard zip back: ``{(scene_id, frame key): (N, 3) float32 comp_dis}``.

    Raises:
        InputError: the file is missing.
        FormatError: not a zip, a member name not ``<scene>/<key>.feather``, a member that is not
            Feather, or columns other than exactly ``comp_dis_{x,y,z}_m`` float32 without nulls.
    """
    pa, feather = _pa()
    path = Path(path)
    if not path.is_file():
        raise InputError(str(path), "file does not exist")
    try:
        zf = zipfile.ZipFile(path, "r")
    except (zipfile.BadZipFile, OSError) as exc:
        raise FormatError(str(path), f"is not a readable zip ({exc})",
                          "write it with write_submission_zip") from exc
    out: dict[tuple[str, str], np.ndarray] = {}
    with zf:
        for info in zf.infolist():
            name = info.filename
            if info.is_dir():
                continue
            m = _MEMBER.match(name)
            if not m:
                raise FormatError(f"{path.name}:{name}", "member name is not <scene_id>/<key>.feather",
                                  "one Feather file per frame, arcname scene/timestamp.feather")
            scene, key = m.group(1), m.group(2)
            if (scene, key) in out:
                raise FormatError(f"{path.name}:{name}", "member appears twice")
            try:
                table = feather.read_table(pa.BufferReader(zf.read(info)))
            except Exception as exc:
                raise FormatError(f"{path.name}:{name}", f"is not a Feather table ({exc})") from exc
            cols = tuple(table.column_names)
            if cols != COLUMNS:
                raise FormatError(f"{path.name}:{name}", f"has columns {list(cols)}",
                                  f"expected exactly {list(COLUMNS)}")
            arrays = []
            for c in COLUMNS:
                col = table.column(c)
                if col.type != pa.float32():
                    raise FormatError(f"{path.name}:{name}", f"column {c} is {col.type}",
                                      "store the correction as float32")
                if col.null_count:
                    raise FormatError(f"{path.name}:{name}", f"column {c} has {col.null_count} nulls")
                arrays.append(col.to_numpy())
            out[(scene, key)] = np.stack(arrays, axis=1).astype(np.float32, copy=False)
    if not out:
        raise FormatError(str(path), "holds no .feather members")
    return out
