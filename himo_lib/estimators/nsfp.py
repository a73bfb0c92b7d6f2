"""``nsfp``: Neural Scene Flow Prior, optimised at run time on every frame (reference-method.md §6.1).

For frame t and its neighbour (t+1, or t−1 on the last frame):

1. remove ground (:func:`himo_lib.ground.ensure_ground_mask`) and crop both clouds, each in its own
   ego frame, to ``point_cloud_range`` (default ±51.2 m in x/y, z in [−3, 3]);
2. move pc0 (frame t) into the neighbour's ego frame with the ego motion alone, so that what is
   left to explain is the **residual** (non-ego) flow;
3. optimise two freshly initialised MLPs (3→F, (L−1)×(F→F), F→3, ReLU; L = ``layer_size`` 8,
   F = ``filter_size`` 128, PyTorch default init seeded with ``seed``): a forward net g and a
   backward net h, with

       loss = TD(pc0 + g(pc0), pc1) + TD(p' + h(p'), pc0),   p' = pc0 + g(pc0)

   where TD is the NSFP truncated Chamfer distance: squared nearest-neighbour distances in both
   directions, entries ≥ ``trunc_dist_m2`` (2 m²) set to 0, the mean of each direction, summed.
   Adam (lr 8e-3, no weight decay), at most ``max_iters`` iterations, early stopping after
   ``patience`` iterations without a loss improvement of ``min_delta``; g at the lowest loss seen
   is kept;
4. evaluate g on every cropped non-ground point of frame t. Ground points and points outside the
   crop get zero residual flow.

Nearest neighbours (``nn="kdtree"``, the default) come from scipy's cKDTree without gradient —
pc1's and pc0's trees are built once, the trees of the two moving clouds are rebuilt every
iteration — and the squared distances are then computed in torch on the gathered neighbours, so the
loss stays differentiable (the CPU path of reference-method.md §5). ``nn="brute"`` finds the
neighbours with a chunked torch ``cdist`` on the compute device instead (useful on a GPU).

Deviations from the reference, chosen for CPU cost and stated honestly:

* ``max_points`` (default 30 000): when a cropped non-ground cloud is larger, the nets are trained
  on a seeded random subset of that size (pc0 and pc1 independently) and g is then evaluated on
  **all** cropped points. The reference trains on the full cloud (~15 s/frame on a GPU); on a CPU
  the full cloud costs minutes per frame. ``max_points=None`` disables the subsampling.
* The best-loss snapshot is taken on every strict improvement of the loss; ``min_delta`` only
  governs the patience counter.
* Axes: g is a displacement in the neighbour's ego axes and is returned as such, exactly like the
  project's GT residual (``gt.flow − pose_flow``) and the reference, which ignore the small
  ego-rotation mismatch between frames. ``rotate_to_cur=True`` rotates it into frame t's axes
  with R(next_T_cur)ᵀ instead.
* Last frame (no t+1): the flow from t to t−1 is estimated the same way (pc0 moved into t−1's
  frame with inv(cur_T_prev)) and its negative is returned (constant velocity).

``num_threads`` sets torch's intra-op threads for the fit (restored afterwards). On a machine whose
cores are shared with other busy processes, use ``num_threads=1``: OpenMP regions then wait for
descheduled threads, and on our 2-core CI box two threads ran over ten times slower than one.

The dynamic flag is ‖residual‖ / T_sensor ≥ :data:`~himo_lib.estimators.simple.DYNAMIC_SPEED_MPS`.
Diagnostics of the last :meth:`NSFPEstimator.estimate` call (iterations, best loss, point counts,
seconds) are in ``last_info``.
"""

from __future__ import annotations

import copy
import logging
import time

import numpy as np
from scipy.spatial import cKDTree

from ..errors import ConfigError
from ..geometry import inv_se3, transform_points
from ..ground import ensure_ground_mask
from .base import FlowEstimate, FrameWindow
from .simple import DYNAMIC_SPEED_MPS

try:  # optional dependency: pip install 'himo[torch]'
    import torch
except ImportError:  # pragma: no cover - exercised by monkeypatching in the tests
    torch = None

log = logging.getLogger(__name__)

__all__ = ["DEFAULTS", "NSFPEstimator", "build"]

#: Every option of :func:`build` and its default (reference values from ``conf/model/nsfp.yaml``).
DEFAULTS: dict = {
    "max_iters": 5000,
    "lr": 8e-3,
    "weight_decay": 0.0,
    "patience": 30,
    "min_delta": 5e-5,
    "layer_size": 8,
    "filter_size": 128,
    "trunc_dist_m2": 2.0,
    "point_cloud_range": (-51.2, -51.2, -3.0, 51.2, 51.2, 3.0),
    "max_points": 30_000,
    "seed": 0,
    "device": "auto",
    "num_threads": None,
    "nn": "kdtree",
    "rotate_to_cur": False,
    "min_points": 10,
}

_EVAL_CHUNK = 65_536
_BRUTE_CHUNK = 4096
#: below this many query points a single-threaded cKDTree query is faster than a thread pool
_PARALLEL_QUERY_MIN = 16_384


def _query(tree: cKDTree, q: np.ndarray) -> np.ndarray:
    """Index of the nearest neighbour in ``tree`` of every row of ``q``."""
    return tree.query(q, k=1, workers=-1 if len(q) >= _PARALLEL_QUERY_MIN else 1)[1]


def _mlp(layer_size: int, filter_size: int):
    """3 → F, (layer_size − 1) × (F → F), F → 3 with ReLU after every hidden layer."""
    nn = torch.nn
    layers = [nn.Linear(3, filter_size), nn.ReLU()]
    for _ in range(layer_size - 1):
        layers += [nn.Linear(filter_size, filter_size), nn.ReLU()]
    layers.append(nn.Linear(filter_size, 3))
    return nn.Sequential(*layers)


class NSFPEstimator:
    """Neural Scene Flow Prior, optimised per frame (see the module docstring)."""

    name = "nsfp"

    def __init__(self, **cfg) -> None:
        self.cfg = cfg
        self.last_info: dict = {}
        dev = cfg["device"]
        if dev == "auto":
            dev = "cuda" if torch.cuda.is_available() else "cpu"
        self.device = torch.device(dev)

    # -- preparation ---------------------------------------------------------------------------

    def _crop(self, points: np.ndarray) -> np.ndarray:
        x0, y0, z0, x1, y1, z1 = self.cfg["point_cloud_range"]
        p = points
        return ((p[:, 0] >= x0) & (p[:, 0] <= x1) & (p[:, 1] >= y0) & (p[:, 1] <= y1)
                & (p[:, 2] >= z0) & (p[:, 2] <= z1))

    def _select(self, frame) -> np.ndarray:
        """Boolean mask of the frame's non-ground points inside the crop."""
        return self._crop(frame.points) & ~np.asarray(ensure_ground_mask(frame), bool)

    def _subsample(self, pts: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        m = self.cfg["max_points"]
        if m is None or len(pts) <= m:
            return pts
        return pts[np.sort(rng.choice(len(pts), size=m, replace=False))]

    # -- nearest neighbours --------------------------------------------------------------------

    def _nn_brute(self, query, ref):
        out = []
        for s in range(0, query.shape[0], _BRUTE_CHUNK):
            out.append(torch.cdist(query[s:s + _BRUTE_CHUNK], ref).argmin(dim=1))
        return torch.cat(out)

    def _td(self, a, b, tree_b: cKDTree | None):
        """NSFP truncated Chamfer between clouds ``a`` (moving, differentiable) and ``b`` (fixed).

        ``tree_b`` is a prebuilt cKDTree of ``b`` (kdtree backend) or None (brute backend).
        """
        trunc = self.cfg["trunc_dist_m2"]
        with torch.no_grad():
            if tree_b is not None:
                a_np = a.detach().cpu().numpy()
                idx_ab = torch.from_numpy(_query(tree_b, a_np)).to(a.device)
                tree_a = cKDTree(a_np, balanced_tree=False, compact_nodes=False)
                idx_ba = torch.from_numpy(_query(tree_a, tree_b.data)).to(a.device)
            else:
                idx_ab = self._nn_brute(a.detach(), b)
                idx_ba = self._nn_brute(b, a.detach())
        d_ab = ((a - b[idx_ab]) ** 2).sum(dim=1)
        d_ba = ((b - a[idx_ba]) ** 2).sum(dim=1)
        d_ab = torch.where(d_ab.detach() >= trunc, torch.zeros_like(d_ab), d_ab)
        d_ba = torch.where(d_ba.detach() >= trunc, torch.zeros_like(d_ba), d_ba)
        return d_ab.mean() + d_ba.mean()

    # -- optimisation --------------------------------------------------------------------------

    def _fit(self, pc0_all: np.ndarray, pc1_all: np.ndarray) -> tuple[np.ndarray, dict]:
        """Train g and h on (subsets of) pc0 → pc1 and return g evaluated on all of ``pc0_all``."""
        cfg = self.cfg
        dev = self.device
        rng = np.random.default_rng(cfg["seed"])
        pc0_np = np.ascontiguousarray(self._subsample(pc0_all, rng), np.float32)
        pc1_np = np.ascontiguousarray(self._subsample(pc1_all, rng), np.float32)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(cfg["seed"])
            g = _mlp(cfg["layer_size"], cfg["filter_size"]).to(dev)
            h = _mlp(cfg["layer_size"], cfg["filter_size"]).to(dev)
        params = list(g.parameters()) + list(h.parameters())
        opt = torch.optim.Adam(params, lr=cfg["lr"], weight_decay=cfg["weight_decay"])
        pc0 = torch.from_numpy(pc0_np).to(dev)
        pc1 = torch.from_numpy(pc1_np).to(dev)
        if cfg["nn"] == "kdtree":
            tree0 = cKDTree(pc0_np)
            tree1 = cKDTree(pc1_np)
        else:
            tree0 = tree1 = None

        best_loss, best_state = float("inf"), copy.deepcopy(g.state_dict())
        best_iter, patience_ref, stale, it = -1, float("inf"), 0, 0
        for it in range(cfg["max_iters"]):
            opt.zero_grad(set_to_none=True)
            warped = pc0 + g(pc0)
            back = warped + h(warped)
            loss = self._td(warped, pc1, tree1) + self._td(back, pc0, tree0)
            val = float(loss.detach())
            if not np.isfinite(val):
                log.warning("nsfp: non-finite loss at iteration %d; keeping the best so far", it)
                break
            if val < best_loss:  # snapshot of the parameters that produced this loss
                best_loss, best_iter = val, it
                best_state = {k: v.detach().clone() for k, v in g.state_dict().items()}
            if val < patience_ref - cfg["min_delta"]:
                patience_ref, stale = val, 0
            else:
                stale += 1
                if stale >= cfg["patience"]:
                    break
            loss.backward()
            opt.step()

        g.load_state_dict(best_state)
        g.eval()
        out = np.empty_like(pc0_all, dtype=np.float32)
        with torch.no_grad():
            for s in range(0, len(pc0_all), _EVAL_CHUNK):
                chunk = torch.from_numpy(np.ascontiguousarray(pc0_all[s:s + _EVAL_CHUNK], np.float32))
                out[s:s + _EVAL_CHUNK] = g(chunk.to(dev)).cpu().numpy()
        info = {"iters": it + 1, "best_iter": best_iter, "best_loss": best_loss,
                "n_opt0": len(pc0_np), "n_opt1": len(pc1_np), "n_eval": len(pc0_all)}
        return out, info

    def estimate(self, window: FrameWindow) -> FlowEstimate:
        t0 = time.perf_counter()
        cur = window.cur
        n = cur.num_points
        flow = np.zeros((n, 3), np.float32)
        if window.next is not None:
            other, other_T_cur, sign = window.next, np.asarray(window.next_T_cur, np.float64), 1.0
        elif window.prev is not None and window.cur_T_prev is not None:
            other, other_T_cur, sign = window.prev, inv_se3(window.cur_T_prev), -1.0
        else:
            log.warning("nsfp: frame %s has no neighbour; residual flow left at zero", cur.key)
            self.last_info = {"iters": 0, "skipped": "no neighbour"}
            return FlowEstimate(flow, np.zeros(n, bool))

        sel0 = self._select(cur)
        pc0 = transform_points(other_T_cur, cur.points[sel0])
        pc1 = other.points[self._select(other)]
        if len(pc0) < self.cfg["min_points"] or len(pc1) < self.cfg["min_points"]:
            log.warning("nsfp: frame %s has too few non-ground points in range (%d, %d); "
                        "residual flow left at zero", cur.key, len(pc0), len(pc1))
            self.last_info = {"iters": 0, "skipped": "too few points"}
            return FlowEstimate(flow, np.zeros(n, bool))

        threads = self.cfg["num_threads"]
        old_threads = torch.get_num_threads()
        if threads is not None:
            torch.set_num_threads(int(threads))
        try:
            g, info = self._fit(pc0, pc1)
        finally:
            if threads is not None:
                torch.set_num_threads(old_threads)
        if self.cfg["rotate_to_cur"]:
            g = (g.astype(np.float64) @ other_T_cur[:3, :3]).astype(np.float32)  # Rᵀ·v per row
        flow[sel0] = sign * g
        info["seconds"] = time.perf_counter() - t0
        info["direction"] = "forward" if sign > 0 else "backward"
        self.last_info = info
        log.debug("nsfp frame %s: %s", cur.key, info)
        speed = np.linalg.norm(flow, axis=1) / window.sensor_period_s
        return FlowEstimate(flow, speed >= DYNAMIC_SPEED_MPS)


def _check_cfg(cfg: dict) -> dict:
    unknown = set(cfg) - set(DEFAULTS)
    if unknown:
        raise ConfigError(f"nsfp: unknown option(s) {sorted(unknown)}; valid: {', '.join(DEFAULTS)}")
    c = {**DEFAULTS, **cfg}

    def pos_int(key, allow_none=False):
        v = c[key]
        if v is None and allow_none:
            return
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise ConfigError(f"nsfp: {key} must be a positive integer, got {v!r}")
        c[key] = int(v)

    for k in ("max_iters", "patience", "layer_size", "filter_size", "min_points"):
        pos_int(k)
    pos_int("max_points", allow_none=True)
    pos_int("num_threads", allow_none=True)
    for k, lo_ok in (("lr", False), ("trunc_dist_m2", False), ("weight_decay", True), ("min_delta", True)):
        try:
            v = float(c[k])
        except (TypeError, ValueError):
            raise ConfigError(f"nsfp: {k} must be a number, got {c[k]!r}") from None
        if not np.isfinite(v) or v < 0 or (v == 0 and not lo_ok):
            raise ConfigError(f"nsfp: {k} must be {'≥' if lo_ok else '>'} 0, got {v!r}")
        c[k] = v
    try:
        rng = tuple(float(x) for x in c["point_cloud_range"])
    except (TypeError, ValueError):
        rng = ()
    if len(rng) != 6 or not all(rng[i] < rng[i + 3] for i in range(3)):
        raise ConfigError("nsfp: point_cloud_range must be (xmin, ymin, zmin, xmax, ymax, zmax) "
                          f"with min < max, got {c['point_cloud_range']!r}")
    c["point_cloud_range"] = rng
    if c["nn"] not in ("kdtree", "brute"):
        raise ConfigError(f"nsfp: nn must be 'kdtree' or 'brute', got {c['nn']!r}")
    try:
        c["seed"] = int(c["seed"])
    except (TypeError, ValueError):
        raise ConfigError(f"nsfp: seed must be an integer, got {c['seed']!r}") from None
    c["rotate_to_cur"] = bool(c["rotate_to_cur"])
    dev = c["device"]
    if dev != "auto":
        try:
            torch.device(dev)
        except (RuntimeError, TypeError) as exc:
            raise ConfigError(f"nsfp: invalid device {dev!r} ({exc})") from None
        if str(dev).startswith("cuda") and not torch.cuda.is_available():
            raise ConfigError(f"nsfp: device {dev!r} requested but CUDA is not available; "
                              "use device='cpu' or 'auto'")
    return c


def build(**cfg) -> NSFPEstimator:
    """The ``nsfp`` estimator; options and defaults in :data:`DEFAULTS` (see the module docstring).

    Raises:
        ConfigError: torch is not installed, or an option is unknown or out of range.
    """
    if torch is None:
        raise ConfigError("estimator 'nsfp' needs PyTorch; install it with: pip install 'himo[torch]'")
    return NSFPEstimator(**_check_cfg(cfg))
