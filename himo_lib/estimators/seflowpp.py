"""``seflowpp``: SeFlow++ — a trained DeFlow++ network, one forward pass per frame (issue 12).

The network (:mod:`himo_lib.models`; reference-method.md §5) sees three ground-removed clouds in
the ego frame of the sweep after frame t and predicts the residual flow of frame t's points
(:mod:`himo_lib.models.inputs` builds them, brings the prediction back into frame t's axes and
handles the edge windows: the first frame's history is a copy of frame t, the last frame is
time-mirrored and its prediction negated, i.e. the backward motion under constant velocity that
:class:`~himo_lib.estimators.base.FlowEstimate` asks for). Ground points get zero residual flow.

**Points outside the network's range: where we differ from the reference.** The reference gives
them pose flow only (zero residual; ``seflowpp_best``, reference-method.md §1.2 and §9), and its
range ends at z = 3 m. On a highway that is the top of every truck and bus: on the simulated
truck-rig highway (seed 0, frames 1–3), 99.7 % of the moving points the shipped model left
without motion (under 0.2 of it) were points above z = 3 m of 3.6–4 m tall vehicles whose lower
part it moved, so a corrected truck kept a distorted top edge. By default (``fill_outside_m`` =
0.5) :func:`fill_outside` gives each such point the motion of the part below it: the out-of-range
non-ground points within :data:`FILL_REACH_M` of a moving predicted point are joined into groups by
chains of ≤ ``fill_outside_m``, and a group that comes within that distance of points the network
predicted takes the median of their flow; a group far from any (a gantry, a far building) keeps
zero. ``fill_outside_m=0`` is the reference's behaviour.

The model file (``.onnx`` run by ONNX Runtime, or ``.pt`` run by torch; ``backend="auto"`` picks by
the suffix) is loaded once per process and kept, per (path, backend, device, file version): a
service worker, a CLI run over many frames and the gRPC sessions of one process share it.

    himo undistort scene.h5 -o r.h5 -e seflowpp                       # the shipped compact model
    himo undistort scene.h5 -o r.h5 -e seflowpp -O model=my.onnx -O backend=onnx

``dynamic``: ‖residual flow over one period‖ > ``dynamic_threshold_m`` · T / 0.1 s. The threshold is
given per 0.1 s because that is how the reference states it (0.05 m per 0.1 s = 0.5 m/s, the
scene-flow v1 dynamic threshold, reference-method.md §7.1; :data:`~himo_lib.estimators.simple.DYNAMIC_SPEED_MPS`
of the other estimators): scaling by the sensor period keeps the same *speed* threshold on a 20 Hz
or 5 Hz rig, where a fixed distance per period would call slow objects static at 20 Hz and fast
noise dynamic at 5 Hz.
"""

from __future__ import annotations

import logging
import math
import os
import threading
from pathlib import Path
from typing import TYPE_CHECKING, Any, Optional

import numpy as np

from ..errors import ConfigError
from .base import FlowEstimate, FrameWindow

if TYPE_CHECKING:  # pragma: no cover
    from ..models.infer import FlowModel

__all__ = ["SeFlowPPEstimator", "build", "load_cached", "default_model_path", "SHIPPED_MODEL", "BACKENDS",
           "OPTION_TYPES", "OPTION_DEFAULTS", "check_options"]

log = logging.getLogger(__name__)

#: the compact model shipped with the package (the default model)
SHIPPED_MODEL = Path(__file__).resolve().parents[1] / "models" / "weights" / "seflowpp-compact.onnx"
BACKENDS = ("auto", "onnx", "torch")
#: the period the threshold is stated over (module doc)
THRESHOLD_PERIOD_S = 0.1
DEFAULT_DYNAMIC_THRESHOLD_M = 0.05
#: chain distance of :func:`fill_outside` (metres; 0 = the reference's zero residual outside the range)
DEFAULT_FILL_OUTSIDE_M = 0.5
#: cell of the representatives :func:`fill_outside` joins (metres): a dense wall near the sensor
#: has hundreds of points within 0.5 m of each other; one point per cell keeps the join cheap
FILL_CELL_M = 0.1
#: how far beyond the network's range (x, y, z metres, each side) points are filled: a vehicle's
#: top (4-5 m tall ones reach 2 m above the z = 3 m edge) or one straddling the x/y edge; beyond,
#: and on everything taller (buildings' upper floors), the flow stays zero
FILL_MARGIN_M = (10.0, 10.0, 3.0)
#: only points within this distance of a *moving* predicted point near the range's faces are
#: filled (a vehicle's top is within ~2 m of its predicted part): static walls and far buildings
#: are skipped, which is most of a city frame's points outside the range, and frames without such
#: movers cost nothing
FILL_REACH_M = 2.5

#: the options of ``build`` (for ``himo options seflowpp`` and ``-O KEY=VALUE``)
OPTION_TYPES: dict[str, type] = {"model": str, "backend": str, "device": str, "dynamic_threshold_m": float,
                                 "fill_outside_m": float}
OPTION_DEFAULTS: dict[str, Any] = {"model": None, "backend": "auto", "device": "auto",
                                   "dynamic_threshold_m": DEFAULT_DYNAMIC_THRESHOLD_M,
                                   "fill_outside_m": DEFAULT_FILL_OUTSIDE_M}

_cache_lock = threading.Lock()
_cache: dict[tuple, "FlowModel"] = {}


def default_model_path() -> Path:
    """The model used when none is named: ``HIMO_MODEL``, else the shipped compact model."""
    env = os.environ.get("HIMO_MODEL")
    return Path(env) if env else SHIPPED_MODEL


def _resolve(model: Optional[str | os.PathLike]) -> Path:
    path = Path(model) if model not in (None, "") else default_model_path()
    if not path.is_file():
        if model in (None, ""):
            raise ConfigError(f"seflowpp: no model file at {path}; pass --option model=PATH or set HIMO_MODEL")
        raise ConfigError(f"seflowpp: option model={str(model)!r}: no model file there; pass --option "
                          f"model=PATH of a .onnx or .pt model (himo export-onnx writes one)")
    return path


def check_options(opts: dict) -> None:
    """Range checks of ``seflowpp`` options (ConfigError naming the option and what is allowed)."""
    b = opts.get("backend")
    if b is not None and b not in BACKENDS:
        raise ConfigError(f"option 'backend' of estimator 'seflowpp': {b!r}; choose one of {', '.join(BACKENDS)}")
    t = opts.get("dynamic_threshold_m")
    if t is not None and not (isinstance(t, (int, float)) and math.isfinite(t) and t > 0):
        raise ConfigError(f"option 'dynamic_threshold_m' of estimator 'seflowpp': {t!r} must be a positive "
                          f"number of metres per 0.1 s (default {DEFAULT_DYNAMIC_THRESHOLD_M})")
    fo = opts.get("fill_outside_m")
    if fo is not None and not (isinstance(fo, (int, float)) and math.isfinite(fo) and 0 <= fo <= 5):
        raise ConfigError(f"option 'fill_outside_m' of estimator 'seflowpp': {fo!r} must be a distance in "
                          f"metres in [0, 5] (0 = zero flow outside the network's range, the reference's; "
                          f"default {DEFAULT_FILL_OUTSIDE_M})")
    d = opts.get("device")
    if d is not None and (not isinstance(d, str) or not d.strip()):
        raise ConfigError("option 'device' of estimator 'seflowpp': give auto, cpu or cuda")


def load_cached(model: Optional[str | os.PathLike] = None, backend: str = "auto", device: str = "auto") -> "FlowModel":
    """The loaded model file ``model`` (default :func:`default_model_path`), once per process per
    (path, backend, device, file size and mtime): a replaced file is loaded again.

    Raises:
        ConfigError: no file there, a file that is not a model, an unknown backend.
    """
    check_options({"backend": backend, "device": device})
    path = _resolve(model).resolve()
    st = path.stat()
    key = (str(path), backend, device, st.st_size, st.st_mtime_ns)
    with _cache_lock:
        fm = _cache.get(key)
        if fm is None:
            from ..models.infer import load_flow_model

            fm = load_flow_model(path, backend=backend, device=device)
            _cache[key] = fm
            log.info("seflowpp: loaded %s (%s backend)", path.name, fm.info.backend)
    return fm


def fill_outside(points: np.ndarray, residual: np.ndarray, predicted: np.ndarray, fill: np.ndarray,
                 radius_m: float, cell_m: float = FILL_CELL_M) -> np.ndarray:
    """The residual flow of the ``fill`` points from the ``predicted`` points they join (module doc).

    Args:
        points: (N, 3) float metres, one frame.
        residual: (N, 3) float32, the flow; its ``predicted`` rows are set.
        predicted: (P,) int64 rows the network predicted.
        fill: (F,) int64 rows to fill (non-ground, outside the network's range; disjoint from
            ``predicted``).
        radius_m: chain distance; ≤ 0 fills nothing.
        cell_m: the fill points are represented by one point per cell of this size (the first
            in row order) for the grouping.
    Returns:
        (N, 3) float32: ``residual`` with the ``fill`` rows of every group that comes within
        ``radius_m`` of a predicted point set to the median flow of those predicted points (each
        group member's nearest one); other rows unchanged.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    out = np.array(residual, dtype=np.float32, copy=True)
    fill = np.asarray(fill, np.int64)
    predicted = np.asarray(predicted, np.int64)
    if radius_m <= 0 or fill.size == 0 or predicted.size == 0:
        return out
    p = np.asarray(points, np.float64)
    pf = p[fill]
    # representatives: one fill point per cell (grouping ~70k points of a near wall costs millions
    # of pairs; one per 0.1 m cell costs thousands)
    cells = np.floor(pf / cell_m).astype(np.int64)
    cells -= cells.min(axis=0)
    span = cells.max(axis=0) + 1
    keys = (cells[:, 0] * span[1] + cells[:, 1]) * span[2] + cells[:, 2]
    _, rep, cell_of = np.unique(keys, return_index=True, return_inverse=True)
    cell_of = cell_of.reshape(-1)
    reps = pf[rep]
    # which representatives touch a predicted point, and that point's flow
    lo, hi = reps.min(axis=0) - radius_m, reps.max(axis=0) + radius_m
    pp = p[predicted]
    near = np.all((pp >= lo) & (pp <= hi), axis=1)
    if not near.any():
        return out
    src = predicted[near]
    dist, j = cKDTree(pp[near]).query(reps, k=1, distance_upper_bound=radius_m)
    touch = np.isfinite(dist)
    if not touch.any():
        return out
    pairs = cKDTree(reps).query_pairs(radius_m, output_type="ndarray")
    m = reps.shape[0]
    graph = coo_matrix((np.ones(pairs.shape[0], np.int8), (pairs[:, 0], pairs[:, 1])), shape=(m, m))
    n_groups, group = connected_components(graph, directed=False)
    flows = out[src[j[touch]]]
    g_touch = group[touch]
    order = np.argsort(g_touch, kind="stable")
    g_sorted, f_sorted = g_touch[order], flows[order]
    starts = np.flatnonzero(np.r_[True, g_sorted[1:] != g_sorted[:-1]])
    ends = np.r_[starts[1:], g_sorted.size]
    group_flow = np.zeros((n_groups, 3), np.float32)
    has = np.zeros(n_groups, bool)
    for a, b in zip(starts, ends):
        group_flow[g_sorted[a]] = np.median(f_sorted[a:b], axis=0)
        has[g_sorted[a]] = True
    g_point = group[cell_of]
    sel = has[g_point]
    out[fill[sel]] = group_flow[g_point[sel]]
    return out


class SeFlowPPEstimator:
    """Residual flow of frame t from a trained SeFlow++ network (module doc).

    Args:
        flow_model: a loaded :class:`himo_lib.models.infer.FlowModel` (``load_cached`` /
            ``load_flow_model``).
        dynamic_threshold_m: metres per 0.1 s above which a point is dynamic (module doc).
        fill_outside_m: chain distance of :func:`fill_outside` for the non-ground points outside
            the network's range (0 = zero flow there, the reference's behaviour).
    """

    name = "seflowpp"

    def __init__(self, flow_model: "FlowModel", dynamic_threshold_m: float = DEFAULT_DYNAMIC_THRESHOLD_M,
                 fill_outside_m: float = DEFAULT_FILL_OUTSIDE_M) -> None:
        check_options({"dynamic_threshold_m": dynamic_threshold_m, "fill_outside_m": fill_outside_m})
        self.flow_model = flow_model
        self.dynamic_threshold_m = float(dynamic_threshold_m)
        self.fill_outside_m = float(fill_outside_m)
        self._ground: dict[int, tuple[Any, np.ndarray]] = {}  # id(frame) -> (frame, mask): last 3 frames

    def _fill(self, points: np.ndarray, residual: np.ndarray, non_ground: np.ndarray, inp,
              limit: float) -> np.ndarray:
        """:func:`fill_outside` on frame t's non-ground points outside the range (within
        :data:`FILL_MARGIN_M` of it and :data:`FILL_REACH_M` of a predicted point near the range's
        faces that moves more than ``limit``), from the predicted points near those faces."""
        from scipy.spatial import cKDTree

        from ..geometry import transform_points

        cfg_range = self.flow_model.config.point_cloud_range
        if cfg_range is None:
            return residual
        r = self.fill_outside_m
        lo, hi = np.asarray(cfg_range[:3], np.float64), np.asarray(cfg_range[3:], np.float64)
        outside = non_ground.copy()
        outside[inp.index0] = False
        rows = np.flatnonzero(outside)
        if rows.size == 0:
            return residual
        margin = np.asarray(FILL_MARGIN_M)
        pn = transform_points(np.asarray(inp.net_T_cur, np.float64), np.asarray(points, np.float64)[rows])
        rows = rows[np.all((pn >= lo - margin) & (pn < hi + margin), axis=1)]
        # only predicted points within r of the range's faces can be within r of a point outside
        pc0 = np.asarray(inp.pc0, np.float64)
        edge = np.any((pc0 < lo + r) | (pc0 >= hi - r), axis=1)
        moving = edge & (np.linalg.norm(residual[inp.index0], axis=1) > limit)
        if rows.size == 0 or not moving.any():
            return residual
        p = np.asarray(points, np.float64)
        d, _ = cKDTree(p[inp.index0[moving]]).query(p[rows], k=1, distance_upper_bound=FILL_REACH_M)
        rows = rows[np.isfinite(d)]
        if rows.size == 0:
            return residual
        return fill_outside(points, residual, inp.index0[edge], rows, r)

    def _ground_of(self, frame) -> Optional[np.ndarray]:
        if frame is None:
            return None
        hit = self._ground.get(id(frame))
        if hit is not None and hit[0] is frame:
            return hit[1]
        from ..models.inputs import frame_ground

        g = frame_ground(frame)
        self._ground[id(frame)] = (frame, g)  # the frame is kept with it, so its id is not reused
        while len(self._ground) > 3:
            self._ground.pop(next(iter(self._ground)))
        return g

    def estimate(self, window: FrameWindow) -> FlowEstimate:
        """Frame t's residual flow, (N, 3) float32 metres over one period in frame t's axes (0 on
        ground; out-of-range points filled from the parts below them, module doc), ``dynamic``
        (N,) bool; no object motions."""
        from ..models.inputs import network_inputs

        ground = (self._ground_of(window.prev), self._ground_of(window.cur), self._ground_of(window.next))
        inp = network_inputs(window, self.flow_model.config, ground=ground)
        n = window.cur.num_points
        if inp.pc0.shape[0] == 0:  # every point is ground or out of range
            return FlowEstimate(np.zeros((n, 3), np.float32), np.zeros(n, bool))
        flow = self.flow_model.predict(inp.pc0, inp.pc1, inp.pch1)
        residual = inp.residual_flow(flow)
        limit = self.dynamic_threshold_m * window.sensor_period_s / THRESHOLD_PERIOD_S
        if self.fill_outside_m > 0:
            residual = self._fill(window.cur.points, residual, ~ground[1], inp, limit)
        dynamic = np.linalg.norm(residual, axis=1) > limit
        return FlowEstimate(residual, dynamic)


def build(model: Optional[str] = None, backend: str = "auto", device: str = "auto",
          dynamic_threshold_m: float = DEFAULT_DYNAMIC_THRESHOLD_M,
          fill_outside_m: float = DEFAULT_FILL_OUTSIDE_M) -> SeFlowPPEstimator:
    """``seflowpp`` (options ``model`` = a .onnx/.pt file, default ``HIMO_MODEL`` or the shipped
    compact model; ``backend`` = auto|onnx|torch; ``device`` = auto|cpu|cuda;
    ``dynamic_threshold_m``; ``fill_outside_m``, 0 = the reference's zero flow outside the
    network's range). The model is loaded once per process (:func:`load_cached`)."""
    check_options({"backend": backend, "device": device, "dynamic_threshold_m": dynamic_threshold_m,
                   "fill_outside_m": fill_outside_m})
    return SeFlowPPEstimator(load_cached(model, backend=backend, device=device), dynamic_threshold_m,
                             fill_outside_m)
