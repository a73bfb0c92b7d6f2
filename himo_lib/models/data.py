"""3-frame training windows over auto-labelled scenes (reference-method.md §1.3, §3.2).

A labelled scene is an OpenSceneFlow ``.h5`` file written by ``himo autolabel SCENE -o
LABELED.h5`` (:func:`himo_lib.autolabel.write_labeled_scene`): the scene plus, per frame, the
datasets ``dufo``, ``cluster``, ``dufocluster``, ``nnd`` and ``label``. The loss uses ``label``
(int16: 0 static, 1 dynamic without cluster — reserved, never written —, ≥ 2 dynamic cluster id;
:mod:`himo_lib.autolabel.labels`), which already is the configured label function's output
(``seflowpp_auto`` by default), so nothing is recomputed here.

Windows: one per centre frame t with **both** neighbours (t = 1 … n−2). The reference clamps the
centre index to [first + 1, last − 1] and clamps the history index, which samples the edge frames
twice; we simply do not centre a window on the first or last frame, so every window holds three
real, distinct sweeps (a scene of n frames gives n − 2 windows; fewer than 3 frames is an error).

Each item (:class:`TrainWindow`) is the window's :class:`~himo_lib.models.inputs.NetworkInputs`
(ground removed, cropped to the model's ``point_cloud_range``) plus the labels aligned with its
three clouds. Ground: the frame's ``ground_mask`` when stored, else the grid fit of
:mod:`himo_lib.ground` — the same fallback the auto-labeller used, so the labels' ground and ours
agree.

Memory: the windows are computed once, scene by scene (one scene's frames are held at a time
while its windows are built, then released), and kept: per window about 66 bytes per kept point
(three float32 clouds, three int64 row maps, three int16 label arrays), i.e. ~6.6 MB for a window
of 100k non-ground points per frame, ~0.66 GB for 100 such windows. ``max_windows`` caps the count
(evenly spaced over all windows, so every scene contributes).

Order: :meth:`WindowDataset.epoch_order` is a permutation drawn from ``(seed, epoch)`` only, so
the same seed gives the same order (and ``--resume`` continues it). Augmentation (off by default,
as the reference's ``train_aug=False``): :meth:`WindowDataset.augmented` applies the reference's
random height shift (p 0.8, uniform −0.5…2 m), random flip of x or y (p 0.2) and point jitter
(σ 0.01 m, clipped at 0.05 m), drawn from ``(seed, epoch, window)``.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Iterable, Optional, Sequence, Union

import numpy as np

from ..errors import InputError
from ..estimators.base import window as frame_window
from ..types import Scene
from .inputs import NetworkInputs, frame_ground, network_inputs

__all__ = ["TrainWindow", "WindowDataset", "read_frame_labels", "load_labeled_scene", "LABEL_DATASET"]

log = logging.getLogger(__name__)

#: The per-frame dataset the loss uses.
LABEL_DATASET = "label"
_FIX = "auto-label it first: himo autolabel SCENE -o LABELED.h5, then train on LABELED.h5"


@dataclass(frozen=True, eq=False)
class TrainWindow:
    """One training item.

    Attributes:
        inputs: the network's inputs of centre frame t (:mod:`himo_lib.models.inputs`).
        label0: (M0,) int16, the auto-labels of the ``inputs.pc0`` rows (frame t).
        label1: (M1,) int16, of the ``inputs.pc1`` rows (frame t+1).
        labelh: (Mh,) int16, of the ``inputs.pch1`` rows (frame t−1).
        scene: the scene file's name.
        index: t, the centre frame's index in its scene.
    """

    inputs: NetworkInputs
    label0: np.ndarray
    label1: np.ndarray
    labelh: np.ndarray
    scene: str
    index: int

    @property
    def num_points(self) -> int:
        """Kept points over the three clouds."""
        return int(self.inputs.pc0.shape[0] + self.inputs.pc1.shape[0] + self.inputs.pch1.shape[0])


def read_frame_labels(path: Union[str, os.PathLike], scene: Scene, name: str = LABEL_DATASET) -> list[np.ndarray]:
    """The per-frame dataset ``name`` of a labelled scene file, one (N,) int16 array per frame of
    ``scene`` (the scene read from the same file), in the scene's frame order.

    Raises:
        InputError: the file has no such dataset in some frame (names the frame and the fix:
            ``himo autolabel``), or its length differs from the frame's point count.
    """
    from ..io.h5 import _h5py

    h5py = _h5py()
    path = Path(path)
    out = []
    with h5py.File(path, "r") as f:
        for fr in scene.frames:
            key = fr.key or str(fr.timestamp_ns)
            g = f.get(key)
            if g is None or name not in g or not isinstance(g[name], h5py.Dataset):
                raise InputError(f"{path.name}:{key}/{name}", "dataset is missing: the scene is not auto-labelled",
                                 _FIX)
            ds = g[name]
            if ds.shape != (fr.num_points,) or ds.dtype.kind not in "iu":
                raise InputError(f"{path.name}:{key}/{name}",
                                 f"has shape {ds.shape} dtype {ds.dtype}; expected ({fr.num_points},) integers",
                                 "label the scene again: " + _FIX)
            out.append(np.asarray(ds[()]).astype(np.int16))
    return out


def load_labeled_scene(path: Union[str, os.PathLike]) -> tuple[Scene, list[np.ndarray]]:
    """(scene, per-frame ``label`` arrays) of a labelled ``.h5`` scene (module doc).

    Raises:
        InputError: not a file, not an ``.h5`` scene, unreadable, no poses, or no labels.
    """
    from ..io.h5 import read_scene

    p = Path(path)
    if not p.is_file():
        raise InputError(str(p), "is not a file", "pass auto-labelled .h5 scenes (" + _FIX + ")")
    scene = read_scene(p, with_gt=False)
    return scene, read_frame_labels(p, scene)


def _windows_of(path: Path, config, wanted: Optional[set[int]] = None) -> list[TrainWindow]:
    scene, labels = load_labeled_scene(path)
    n = len(scene)
    if n < 3:
        raise InputError(f"{path.name}", f"has {n} frame(s); a training window needs 3 consecutive "
                         "sweeps (t−1, t, t+1)", "train on scenes of at least 3 frames")
    if any(f.ground_mask is None for f in scene.frames):
        log.warning("%s: frames without ground_mask; fitting ground with himo_lib.ground as the "
                    "auto-labeller did", path.name)
    ground = [frame_ground(f) for f in scene.frames]
    out = []
    for t in range(1, n - 1):
        if wanted is not None and t not in wanted:
            continue
        w = frame_window(scene, t)
        ni = network_inputs(w, config, ground=(ground[t - 1], ground[t], ground[t + 1]))
        if not (ni.pc0.shape[0] and ni.pc1.shape[0] and ni.pch1.shape[0]):
            log.warning("%s: window at frame %d skipped: a cloud has no non-ground point in range", path.name, t)
            continue
        out.append(TrainWindow(inputs=ni, label0=labels[t][ni.index0], label1=labels[t + 1][ni.index1],
                               labelh=labels[t - 1][ni.indexh], scene=path.name, index=t))
    return out


def _frame_count(path: Path) -> int:
    from ..io.h5 import _frame_keys, _h5py

    try:
        with _h5py().File(path, "r") as f:
            return len(_frame_keys(f))
    except InputError:
        raise
    except Exception as exc:
        raise InputError(str(path), f"is not a readable HDF5 scene ({exc})", _FIX) from exc


class WindowDataset:
    """The training windows of a list of labelled scenes (module doc).

    Args:
        paths: labelled ``.h5`` scene files.
        config: the model's :class:`~himo_lib.models.config.ModelConfig` (its
            ``point_cloud_range`` crops the clouds).
        max_windows: keep at most this many windows, evenly spaced over all of them.
        seed: seeds :meth:`epoch_order` and :meth:`augmented`.
        augment: apply :meth:`augmented` in :meth:`item`.
    Raises:
        InputError: no scenes, a missing or unlabelled scene, a scene under 3 frames.
    """

    def __init__(self, paths: Sequence[Union[str, os.PathLike]], config, *, max_windows: Optional[int] = None,
                 seed: int = 42069, augment: bool = False, progress: bool = False) -> None:
        self.paths = [Path(p) for p in paths]
        if not self.paths:
            raise InputError("scenes", "no training scenes given", "pass at least one auto-labelled .h5 scene")
        if max_windows is not None and max_windows < 1:
            raise InputError("max_windows", f"is {max_windows}; must be >= 1", "pass a positive count or leave it out")
        for p in self.paths:
            if not p.is_file():
                raise InputError(str(p), "does not exist or is not a file", "pass auto-labelled .h5 scenes")
        self.seed = int(seed)
        self.augment = bool(augment)
        counts = [max(0, _frame_count(p) - 2) for p in self.paths]
        total = sum(counts)
        if total == 0:
            raise InputError("scenes", "no scene has 3 or more frames: no training window",
                             "train on scenes of at least 3 consecutive sweeps")
        keep = np.arange(total)
        if max_windows is not None and max_windows < total:
            keep = np.unique(np.linspace(0, total - 1, max_windows).round().astype(np.int64))
        windows: list[TrainWindow] = []
        start = 0
        paths: Iterable = list(zip(self.paths, counts))
        if progress:
            from tqdm import tqdm

            paths = tqdm(paths, desc="windows", unit="scene")
        for p, c in paths:
            mine = {int(k - start) + 1 for k in keep if start <= k < start + c}
            start += c
            if c and mine:
                windows += _windows_of(p, config, mine)
            elif c == 0:
                _windows_of(p, config, set())  # still refuses unlabelled or short scenes by name
        if not windows:
            raise InputError("scenes", "no training window has points in every cloud (all ground or out of "
                             "the model's range)", "check the scenes' ground masks and the preset's point_cloud_range")
        self.windows = windows

    def __len__(self) -> int:
        return len(self.windows)

    def __getitem__(self, i: int) -> TrainWindow:
        return self.windows[i]

    def epoch_order(self, epoch: int) -> np.ndarray:
        """(len,) int64 permutation of the windows for ``epoch`` (depends on seed and epoch only)."""
        return np.random.default_rng((self.seed, int(epoch))).permutation(len(self.windows))

    def item(self, i: int, epoch: int) -> TrainWindow:
        """Window ``i`` as training sees it in ``epoch`` (augmented when ``augment``)."""
        w = self.windows[i]
        return self.augmented(w, epoch, i) if self.augment else w

    def augmented(self, w: TrainWindow, epoch: int, i: int) -> TrainWindow:
        """The reference's augmentations (module doc), drawn from ``(seed, epoch, i)``; the same
        transform moves all three clouds, so the labels stay aligned."""
        rng = np.random.default_rng((self.seed, int(epoch), int(i), 1))
        shift = np.zeros(3, np.float32)
        if rng.random() < 0.8:
            shift[2] = rng.uniform(-0.5, 2.0)
        flip = rng.random() < 0.2
        axis = int(rng.integers(0, 2))

        def tf(p: np.ndarray) -> np.ndarray:
            q = p + shift
            if flip:
                q[:, axis] = -q[:, axis]
            jit = np.clip(rng.normal(0.0, 0.01, q.shape), -0.05, 0.05).astype(np.float32)
            return (q + jit).astype(np.float32)

        ni = w.inputs
        return replace(w, inputs=replace(ni, pc0=tf(ni.pc0), pc1=tf(ni.pc1), pch1=tf(ni.pch1)))
