"""The network's inputs for one frame window, shared by training and inference.

The DeFlow++ network sees three ground-removed clouds in the ego frame of the sweep **after** frame
t (reference-method.md §1.4, ``wrap_batch_pcs``):

* ``pc0``  = frame t moved rigidly with T(t+1 ← t),
* ``pc1``  = frame t+1 as is,
* ``pch1`` = frame t−1 moved with T(t+1 ← t−1) = T(t+1 ← t)·T(t ← t−1),

and predicts the **residual** (non-ego) flow of the ``pc0`` rows, in t+1's axes. Frame t's
residual flow (what :class:`~himo_lib.estimators.base.FlowEstimate` wants, in t's axes) is
``R(t ← t+1) · flow`` (:meth:`NetworkInputs.residual_flow` does that and scatters the rows back
onto frame t's points; ground and cropped points get 0).

Edge windows (reference §1.3):

* **first frame** (no t−1): the reference clamps the history index to the first frame, so
  ``pch1`` is a copy of ``pc0`` (``first=True``). We do the same.
* **last frame** (no t+1): the reference's training never centres a sample there and its eval
  uses the previous frame instead. The estimator interface asks for frame t's "backward motion
  under constant velocity" (:mod:`himo_lib.estimators.base`), so we **mirror time**: frame t−1
  takes the role of pc1 (``pc0`` = frame t moved with T(t−1 ← t), ``pc1`` = frame t−1), there is
  no "t+2" so ``pch1`` is a copy of ``pc0`` (the same clamp as the first frame), and the network's
  prediction — the motion t → t−1 — is **negated**: ``residual = −R(t ← t−1) · flow``
  (``mirrored=True``). Under constant velocity that is the forward motion over one period.
* a window with neither neighbour is refused (:class:`~himo_lib.errors.InputError`).

Cropping: the reference's voxeliser drops points outside ``point_cloud_range`` (after the clouds
are in pc1's frame) and its loss sees only the kept points; we crop the same way here
(``lo <= p < hi`` per axis, the voxeliser's rule), so the loss and the network agree on which
points exist and no work is spent on points the network would zero anyway. ``crop=False``
keeps every non-ground point (the network then gives out-of-range rows 0).

This module needs only NumPy (no torch): the ``seflowpp`` estimator and the ONNX path import it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Optional, Sequence

import numpy as np

from ..errors import InputError
from ..geometry import inv_se3, transform_points
from ..ground import ground_mask_grid

if TYPE_CHECKING:  # pragma: no cover
    from ..estimators.base import FrameWindow
    from ..types import Frame

__all__ = ["NetworkInputs", "network_inputs", "frame_ground", "range_mask"]


@dataclass(frozen=True, eq=False)
class NetworkInputs:
    """The three clouds of one window in the network's frame (module doc), with their row maps.

    Attributes:
        pc0: (M0, 3) float32 metres, frame t's non-ground (in-range) points moved into the
            network frame (t+1's ego frame; t−1's when ``mirrored``).
        pc1: (M1, 3) float32 metres, frame t+1's (t−1's when ``mirrored``) non-ground points.
        pch1: (Mh, 3) float32 metres, frame t−1's non-ground points moved into the network frame;
            a copy of ``pc0`` when ``first`` or ``mirrored``.
        index0: (M0,) int64, row of frame t's points for each ``pc0`` row (increasing: the
            input's point order is kept).
        index1: (M1,) int64, row of the pc1 frame's points for each ``pc1`` row.
        indexh: (Mh,) int64, row of the pch1 frame's points for each ``pch1`` row (``index0`` when
            ``pch1`` is a copy of ``pc0``).
        net_T_cur: (4, 4) float64, network frame ← ego(t) (the transform applied to frame t).
        num_points: N, frame t's point count (for :meth:`residual_flow`).
        first: True when frame t had no t−1 and ``pch1`` is a copy of ``pc0``.
        mirrored: True on the last frame: pc1 is frame t−1 and the prediction is negated.
    """

    pc0: np.ndarray
    pc1: np.ndarray
    pch1: np.ndarray
    index0: np.ndarray
    index1: np.ndarray
    indexh: np.ndarray
    net_T_cur: np.ndarray
    num_points: int
    first: bool = False
    mirrored: bool = False

    @property
    def cur_R_net(self) -> np.ndarray:
        """(3, 3) float64 rotation R(t ← network frame)."""
        return np.asarray(self.net_T_cur, np.float64)[:3, :3].T

    def residual_flow(self, flow: np.ndarray) -> np.ndarray:
        """Frame t's residual flow from the network's prediction.

        Args:
            flow: (M0, 3) float, the predicted residual flow of the ``pc0`` rows in the network
                frame's axes, metres over one sensor period.
        Returns:
            (N, 3) float32 in frame t's ego axes, one row per point of frame t:
            ``±R(t ← net)·flow`` on the ``index0`` rows (− when ``mirrored``), 0 on ground and
            cropped points.
        """
        f = np.asarray(flow, dtype=np.float64)
        if f.shape != (self.index0.shape[0], 3):
            raise InputError("flow", f"has shape {f.shape}; expected ({self.index0.shape[0]}, 3), one "
                             "row per pc0 point", "pass the network's output for these inputs")
        r = f @ self.cur_R_net.T
        if self.mirrored:
            r = -r
        out = np.zeros((self.num_points, 3), np.float32)
        out[self.index0] = r.astype(np.float32)
        return out


def range_mask(points: np.ndarray, point_cloud_range: Optional[Sequence[float]]) -> np.ndarray:
    """(N,) bool: ``lo <= p < hi`` on every axis of ``point_cloud_range`` = (x0, y0, z0, x1, y1,
    z1) metres (the voxeliser's rule); all True when the range is None."""
    p = np.asarray(points)
    if point_cloud_range is None:
        return np.ones(p.shape[0], bool)
    r = np.asarray(point_cloud_range, dtype=np.float64).reshape(-1)
    if r.shape != (6,) or not np.all(np.isfinite(r)) or not np.all(r[:3] < r[3:]):
        raise InputError("point_cloud_range", f"is {list(map(float, r))}; expected "
                         "[x_min, y_min, z_min, x_max, y_max, z_max] with min < max",
                         "use a model preset's range, e.g. [-51.2, -51.2, -3, 51.2, 51.2, 3]")
    return np.all((p >= r[:3]) & (p < r[3:]), axis=1)


def frame_ground(frame: "Frame") -> np.ndarray:
    """(N,) bool ground mask of ``frame``: its own ``ground_mask`` when present, else
    :func:`himo_lib.ground.ground_mask_grid` on its ego-frame points (as the ``rigid`` estimator
    and the auto-labeller do)."""
    if frame.ground_mask is not None:
        return np.asarray(frame.ground_mask, dtype=bool)
    return ground_mask_grid(frame.points)


def _ground_of(frame: "Frame", given: Optional[np.ndarray], name: str) -> np.ndarray:
    if given is None:
        return frame_ground(frame)
    g = np.asarray(given)
    if g.shape != (frame.num_points,):
        raise InputError(f"ground[{name}]", f"has shape {g.shape}; expected ({frame.num_points},), one "
                         "flag per point of that frame", "pass the frame's own ground mask or None")
    return g.astype(bool, copy=False)


def _cloud(frame: "Frame", ground: np.ndarray, net_T_frame: Optional[np.ndarray],
           point_cloud_range) -> tuple[np.ndarray, np.ndarray]:
    """(points in the network frame, rows of ``frame``) of the non-ground in-range points."""
    keep = np.nonzero(~ground)[0]
    pts = frame.points[keep]
    if net_T_frame is not None:
        pts = transform_points(net_T_frame, pts)
    pts = np.ascontiguousarray(pts, dtype=np.float32)
    inside = range_mask(pts, point_cloud_range)
    return pts[inside], keep[inside].astype(np.int64)


def network_inputs(window: "FrameWindow", config=None, *,
                   ground: Optional[tuple[Optional[np.ndarray], Optional[np.ndarray],
                                          Optional[np.ndarray]]] = None,
                   crop: bool = True) -> NetworkInputs:
    """The network's inputs for frame t of ``window`` (module doc for the frames and edge cases).

    Args:
        window: frame t with its neighbours and ego motions
            (:func:`himo_lib.estimators.base.window`).
        config: a :class:`~himo_lib.models.config.ModelConfig` (its ``point_cloud_range`` is used
            for the crop) or None (no crop).
        ground: ``(prev, cur, next)`` ground masks, each (N,) bool for that frame of the window or
            None; a None (or ``ground=None``) takes the frame's ``ground_mask``, else fits one
            (:func:`frame_ground`). Pass them to avoid fitting each frame three times when
            running over a scene.
        crop: drop points outside ``config.point_cloud_range`` (after the move into the network
            frame).
    Returns:
        :class:`NetworkInputs`.
    Raises:
        InputError: a window without any neighbour frame, a ground mask of the wrong shape or a
            bad ``point_cloud_range``.
    """
    g_prev, g_cur, g_next = (None, None, None) if ground is None else tuple(ground)
    pcr = getattr(config, "point_cloud_range", None) if crop else None
    cur = window.cur
    gc = _ground_of(cur, g_cur, "cur")
    if window.next is not None:
        net_T_cur = np.asarray(window.next_T_cur, np.float64)
        pc0, i0 = _cloud(cur, gc, net_T_cur, pcr)
        pc1, i1 = _cloud(window.next, _ground_of(window.next, g_next, "next"), None, pcr)
        if window.prev is not None and window.cur_T_prev is not None:
            net_T_prev = net_T_cur @ np.asarray(window.cur_T_prev, np.float64)
            pch1, ih = _cloud(window.prev, _ground_of(window.prev, g_prev, "prev"), net_T_prev, pcr)
            first = False
        else:
            pch1, ih, first = pc0.copy(), i0.copy(), True
        return NetworkInputs(pc0=pc0, pc1=pc1, pch1=pch1, index0=i0, index1=i1, indexh=ih,
                             net_T_cur=net_T_cur, num_points=cur.num_points, first=first)
    if window.prev is None or window.cur_T_prev is None:
        raise InputError("window", f"frame {window.index} has no neighbour frame; the network needs "
                         "at least one", "send at least two consecutive sweeps of the same log")
    # last frame: time mirrored, t−1 plays pc1 (module doc)
    net_T_cur = inv_se3(window.cur_T_prev)
    pc0, i0 = _cloud(cur, gc, net_T_cur, pcr)
    pc1, i1 = _cloud(window.prev, _ground_of(window.prev, g_prev, "prev"), None, pcr)
    return NetworkInputs(pc0=pc0, pc1=pc1, pch1=pc0.copy(), index0=i0, index1=i1, indexh=i0.copy(),
                         net_T_cur=net_T_cur, num_points=cur.num_points, first=False, mirrored=True)
