"""The SeFlow++ self-supervised loss (reference-method.md §4.1–§4.3; HiMo paper Sec. IV-A).

Per sample (one window: ``pc0`` = frame t in pc1's ego frame, ``pc1`` = frame t+1, ``pch1`` =
frame t−1 in pc1's ego frame, all ground-removed and in range; ``f`` = the predicted residual flow
of ``pc0``; labels ℓ0, ℓ1, ℓh of the auto-labeller: 0 static, 1 dynamic without cluster, ≥ 2
dynamic cluster id, :mod:`himo_lib.autolabel.labels`):

1. ``chamfer_dis`` = ½·[CD(pc0 + f, pc1) + CD(pc0 − f, pch1)] (the backward term: constant
   velocity, the same flow negated explains the previous sweep);
2. ``dynamic_chamfer_dis`` = ½·[CD((pc0 + f)[ℓ0>0], pc1[ℓ1>0]) + CD((pc0 − f)[ℓ0>0], pch1[ℓh>0])],
   the first part only when more than 256 dynamic points are in pc0 **and** in pc1, the second
   only when, in addition, pch1 has more than 256 (else that part is 0; the ½ stays, as coded);
3. ``static_flow_loss`` = mean ‖f‖ (L2, not squared) over the ℓ0 = 0 points (0 when there are
   none);
4. ``cluster_based_pc0pc1``: the raw nearest neighbour in pc1 of every **unwarped** pc0 point;
   per cluster (ℓ0 > 1, only under the 256-point guard of 2.) its points sorted by that raw
   distance, descending (stable on ties), the first whose neighbour has ℓ1 > 0 gives the target
   ``t = pc1[nn] − pc0[point]``; the term is the mean of ‖f_i − t‖ over all points of all clusters
   that found a target. When none did but the guard holds: the constant (gradient-free) raw
   truncated Chamfer of pc0 vs pc1, as the reference returns.

CD is the truncated Chamfer distance on **squared** nearest-neighbour distances:
``CD(A, B) = mean{d²(a→B) ≤ 4} + mean{d²(b→A) ≤ 4}`` (``TRUNCATED_DIST`` = 4 m², a 2 m cut). An
empty selection gives NaN, as torch.nanmean of an empty tensor does in the reference
(OpenSceneFlow #20); HEAD's trainer then skips that term, and so do we (below).

Total = Σ weight·term with the reference weights 1, 1, 1, 1.

**Batch reduction: mean over samples.** The pinned reference sums per-sample losses over the
batch; HEAD averages the Chamfer terms, sums the static term and averages the cluster term over
all cluster points of the batch. We take, for every term, the mean over the samples of the batch
where it is finite (a NaN term of one sample is skipped, as HEAD skips NaN terms; a term NaN in
every sample adds nothing). This makes the loss scale, and so the effect of the 5.0 gradient clip,
independent of the batch size (reference-method.md §4.3 asks for this choice).

Nearest neighbours: only the indices are searched without gradient — on CPU tensors with a
KD-tree (``scipy.spatial.cKDTree``, ``workers=-1``; SciPy is already a dependency, and pykdtree's
OpenMP queries would buy little on the 2-core target), on CUDA tensors by chunked brute force
(``torch.cdist`` + argmin, at most ``BRUTE_CHUNK_ELEMENTS`` distances per chunk). The distances are
then computed in torch on the gathered neighbours, so both paths give the same values and
gradients (up to exact ties) and the gradient is the exact one of the squared distance (as the
reference's CUDA kernel's). The Chamfer searches stop at the cut (a point with no neighbour within
2 m is out of the truncated mean anyway), which changes no value and halves the KD-tree time; only
the cluster term's raw search is unbounded (its targets may be farther).

Cost on the 2-core development VM (load ~6 from other jobs): 1.8 CPU s for a window of 87k / 88k /
87k points (9 searches), about as much as the compact network's forward and backward pass.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping, Optional, Sequence, Union

import numpy as np
import torch
from scipy.spatial import cKDTree

from ..errors import ConfigError, InputError

__all__ = ["TRUNCATED_DIST", "DYNAMIC_MIN_POINTS", "TERMS", "DEFAULT_WEIGHTS", "nearest_index",
           "nn_sqdist", "truncated_chamfer", "seflowpp_sample_loss", "SeFlowPPLoss", "LossSample"]

#: Cut of the truncated Chamfer distance on squared distances, m² (a 2 m cut).
TRUNCATED_DIST = 4.0
#: The dynamic terms need strictly more than this many dynamic points (reference §4.1).
DYNAMIC_MIN_POINTS = 256
#: The loss terms, in the order they are logged.
TERMS = ("chamfer_dis", "dynamic_chamfer_dis", "static_flow_loss", "cluster_based_pc0pc1")
#: The reference's ``add_seloss`` weights.
DEFAULT_WEIGHTS: Mapping[str, float] = {t: 1.0 for t in TERMS}
#: Brute-force NN: at most this many pairwise distances per chunk (256 MiB of float32).
BRUTE_CHUNK_ELEMENTS = 1 << 26
NN_METHODS = ("auto", "kdtree", "brute")


def _method(method: str, a: torch.Tensor) -> str:
    if method not in NN_METHODS:
        raise ConfigError(f"nearest-neighbour method {method!r} is not one of {', '.join(NN_METHODS)}")
    if method == "auto":
        return "kdtree" if a.device.type == "cpu" else "brute"
    return method


def nearest_index(a: torch.Tensor, b: torch.Tensor, *, method: str = "auto",
                  max_dist: Optional[float] = None) -> torch.Tensor:
    """Index of the nearest point of ``b`` for every point of ``a`` (no gradient).

    Args:
        a: (Na, 3) float tensor; b: (Nb, 3) float tensor, Nb ≥ 1, same device.
        method: ``"kdtree"`` (CPU, SciPy), ``"brute"`` (chunked ``torch.cdist``, any device) or
            ``"auto"`` (KD-tree for CPU tensors, brute force otherwise).
        max_dist: metres; points of ``a`` with no point of ``b`` closer than this get −1 (the
            truncated Chamfer needs nothing beyond its cut, and a bounded KD-tree search is
            several times faster where the clouds do not overlap). None = unbounded.
    Returns:
        (Na,) int64 tensor on ``a``'s device.
    """
    if b.shape[0] == 0:
        raise InputError("b", "has no points; a nearest neighbour needs at least one",
                         "check the cloud is not empty before the search")
    m = _method(method, a)
    with torch.no_grad():
        if a.shape[0] == 0:
            return torch.zeros(0, dtype=torch.int64, device=a.device)
        if m == "kdtree":
            bn = b.detach().to("cpu", torch.float64).numpy()
            an = a.detach().to("cpu", torch.float64).numpy()
            bound = np.inf if max_dist is None else float(max_dist)
            # sliding-midpoint tree without node compaction: exact, ~2x faster to build and query
            # on LiDAR clouds than SciPy's default (measured: 87k points, 0.15 vs 0.29 s)
            tree = cKDTree(bn, balanced_tree=False, compact_nodes=False)
            _, idx = tree.query(an, k=1, workers=-1, distance_upper_bound=bound)
            idx = np.asarray(idx, np.int64)
            idx[idx >= bn.shape[0]] = -1  # SciPy's "none within the bound"
            return torch.from_numpy(idx).to(a.device)
        # exact differences on CPU (no |a|²+|b|²−2ab cancellation); the matmul form on GPUs
        mode = "donot_use_mm_for_euclid_dist" if a.device.type == "cpu" else "use_mm_for_euclid_dist_if_necessary"
        chunk = max(1, BRUTE_CHUNK_ELEMENTS // max(1, b.shape[0]))
        ad, bd = a.detach(), b.detach()
        out = []
        for s in range(0, ad.shape[0], chunk):
            d, i = torch.cdist(ad[s:s + chunk], bd, compute_mode=mode).min(dim=1)
            if max_dist is not None:
                i = torch.where(d < max_dist, i, torch.full_like(i, -1))
            out.append(i)
        return torch.cat(out)


def nn_sqdist(a: torch.Tensor, b: torch.Tensor, *, method: str = "auto",
              max_dist: Optional[float] = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Squared distance of every point of ``a`` to its nearest point of ``b``, differentiable in
    both clouds (the neighbour is fixed), and that neighbour's index.

    Returns:
        (d2 (Na,) m², idx (Na,) int64); with ``max_dist``, d2 = inf and idx = −1 where no point
        of ``b`` is closer than ``max_dist`` (:func:`nearest_index`).
    """
    idx = nearest_index(a, b, method=method, max_dist=max_dist)
    found = idx >= 0
    d2 = ((a - b[idx.clamp(min=0)]) ** 2).sum(dim=-1)
    if max_dist is not None:
        d2 = torch.where(found, d2, torch.full_like(d2, float("inf")))
    return d2, idx


def _truncated_mean(d2: torch.Tensor, truncate: float) -> torch.Tensor:
    """Mean of the entries ≤ ``truncate``; NaN when there are none (torch.mean of empty)."""
    keep = d2 <= truncate
    if not bool(keep.any()):
        return torch.full((), float("nan"), dtype=d2.dtype, device=d2.device)
    return d2[keep].mean()


def truncated_chamfer(a: torch.Tensor, b: torch.Tensor, *, truncate: float = TRUNCATED_DIST,
                      method: str = "auto") -> torch.Tensor:
    """``mean{d²(a→B) ≤ truncate} + mean{d²(b→A) ≤ truncate}``; a scalar tensor, NaN when a side
    has no entry under the cut (or a cloud is empty). Differentiable in both clouds."""
    if a.shape[0] == 0 or b.shape[0] == 0:
        return torch.full((), float("nan"), dtype=a.dtype, device=a.device)
    # the search only needs to reach the cut (a hair beyond it: the cut itself is applied to the
    # distances recomputed in torch, so d² == truncate stays in, as in the reference)
    reach = math.sqrt(truncate) * (1.0 + 1e-4) + 1e-6
    d_ab, _ = nn_sqdist(a, b, method=method, max_dist=reach)
    d_ba, _ = nn_sqdist(b, a, method=method, max_dist=reach)
    return _truncated_mean(d_ab, truncate) + _truncated_mean(d_ba, truncate)


def _check(name: str, x: torch.Tensor, n: Optional[int], cols: Optional[int]) -> None:
    if not isinstance(x, torch.Tensor):
        raise InputError(name, f"is a {type(x).__name__}; expected a torch tensor", "convert it with torch.as_tensor")
    want = (n if n is not None else x.shape[0],) + ((cols,) if cols else ())
    if tuple(x.shape) != want:
        raise InputError(name, f"has shape {tuple(x.shape)}; expected {want}",
                         "pass one row per point of the matching cloud")


def _cluster_targets(pc0: torch.Tensor, pc1: torch.Tensor, l0: np.ndarray, l1: np.ndarray,
                     raw_idx: np.ndarray, raw_d: np.ndarray) -> tuple[np.ndarray, torch.Tensor]:
    """Rows of pc0 in a cluster that found a target, and each row's target flow (module doc, 4.)."""
    rows = np.nonzero(l0 > 1)[0]
    if rows.size == 0:
        return rows, pc0.new_zeros((0, 3))
    # per cluster, descending raw distance, stable on ties: lexsort's last key is the primary one
    order = rows[np.lexsort((-raw_d[rows], l0[rows]))]
    labs = l0[order]
    starts = np.flatnonzero(np.r_[True, labs[1:] != labs[:-1]])
    ends = np.r_[starts[1:], labs.size]
    hit = l1[raw_idx[order]] > 0
    member_rows, target_rows = [], []
    for s, e in zip(starts, ends):
        h = np.flatnonzero(hit[s:e])
        if h.size:
            member_rows.append(order[s:e])
            target_rows.append(np.full(e - s, order[s + h[0]], np.int64))
    if not member_rows:
        return np.zeros(0, np.int64), pc0.new_zeros((0, 3))
    members = np.concatenate(member_rows)
    src = torch.from_numpy(np.concatenate(target_rows)).to(pc0.device)
    nn = torch.from_numpy(raw_idx).to(pc0.device)[src]
    with torch.no_grad():
        target = pc1[nn] - pc0[src]
    return members, target


def seflowpp_sample_loss(pc0: torch.Tensor, pc1: torch.Tensor, pch1: torch.Tensor, flow: torch.Tensor,
                         label0, label1, labelh, *, method: str = "auto",
                         truncate: float = TRUNCATED_DIST) -> dict[str, torch.Tensor]:
    """The four SeFlow++ terms of one sample (module doc).

    Args:
        pc0: (N0, 3) float tensor, metres, frame t in pc1's ego frame (no gradient needed).
        pc1: (N1, 3) float tensor, frame t+1. pch1: (Nh, 3) float tensor, frame t−1 in pc1's frame.
        flow: (N0, 3) float tensor, the predicted residual flow of pc0 (carries the gradient).
        label0, label1, labelh: (N0,), (N1,), (Nh,) integer labels (tensor or array).
        method: nearest-neighbour search (:func:`nearest_index`).
    Returns:
        ``{term: scalar tensor}`` for every name of :data:`TERMS`; a term may be NaN (module doc).
    """
    _check("pc0", pc0, None, 3)
    n0 = pc0.shape[0]
    _check("pc1", pc1, None, 3)
    _check("pch1", pch1, None, 3)
    _check("flow", flow, n0, 3)
    l0 = np.asarray(label0.cpu() if isinstance(label0, torch.Tensor) else label0).astype(np.int64).reshape(-1)
    l1 = np.asarray(label1.cpu() if isinstance(label1, torch.Tensor) else label1).astype(np.int64).reshape(-1)
    lh = np.asarray(labelh.cpu() if isinstance(labelh, torch.Tensor) else labelh).astype(np.int64).reshape(-1)
    for name, lab, n in (("label0", l0, n0), ("label1", l1, pc1.shape[0]), ("labelh", lh, pch1.shape[0])):
        if lab.shape != (n,):
            raise InputError(name, f"has {lab.shape[0]} entries for a cloud of {n} points",
                             "pass one label per point of the matching cloud")
    dev = flow.device
    zero = flow.sum() * 0.0  # keeps the graph: a sample whose terms are all 0 still back-propagates
    fwd, bwd = pc0 + flow, pc0 - flow
    out: dict[str, torch.Tensor] = {}
    out["chamfer_dis"] = 0.5 * (truncated_chamfer(fwd, pc1, truncate=truncate, method=method)
                                + truncated_chamfer(bwd, pch1, truncate=truncate, method=method))

    dyn0 = torch.from_numpy(np.flatnonzero(l0 > 0)).to(dev)
    dyn1 = torch.from_numpy(np.flatnonzero(l1 > 0)).to(dev)
    dynh = torch.from_numpy(np.flatnonzero(lh > 0)).to(dev)
    have_dynamic = dyn0.numel() > DYNAMIC_MIN_POINTS and dyn1.numel() > DYNAMIC_MIN_POINTS
    dyn = zero
    if have_dynamic:
        dyn = dyn + truncated_chamfer(fwd[dyn0], pc1[dyn1], truncate=truncate, method=method)
        if dynh.numel() > DYNAMIC_MIN_POINTS:
            dyn = dyn + truncated_chamfer(bwd[dyn0], pch1[dynh], truncate=truncate, method=method)
    out["dynamic_chamfer_dis"] = 0.5 * dyn

    static = np.flatnonzero(l0 == 0)
    if static.size:
        out["static_flow_loss"] = torch.linalg.vector_norm(
            flow[torch.from_numpy(static).to(dev)], dim=-1).mean()
    else:
        out["static_flow_loss"] = zero

    cluster = zero
    if have_dynamic and pc1.shape[0]:
        with torch.no_grad():
            raw_d, raw_idx = nn_sqdist(pc0.detach(), pc1.detach(), method=method)
        members, target = _cluster_targets(pc0.detach(), pc1.detach(), l0, l1,
                                           raw_idx.cpu().numpy(), raw_d.cpu().numpy())
        if members.size:
            rows = torch.from_numpy(members).to(dev)
            cluster = torch.linalg.vector_norm(flow[rows] - target, dim=-1).mean()
        else:  # the reference's constant fallback: raw truncated Chamfer, no gradient
            with torch.no_grad():
                raw_back, _ = nn_sqdist(pc1.detach(), pc0.detach(), method=method)
                cluster = zero + (_truncated_mean(raw_d, truncate) + _truncated_mean(raw_back, truncate))
    out["cluster_based_pc0pc1"] = cluster
    return out


@dataclass(frozen=True, eq=False)
class LossSample:
    """One sample's tensors for :class:`SeFlowPPLoss` (shapes as :func:`seflowpp_sample_loss`; the
    labels may be tensors or NumPy arrays, they are only read on the CPU)."""

    pc0: torch.Tensor
    pc1: torch.Tensor
    pch1: torch.Tensor
    label0: Union[torch.Tensor, np.ndarray]
    label1: Union[torch.Tensor, np.ndarray]
    labelh: Union[torch.Tensor, np.ndarray]


@dataclass
class SeFlowPPLoss:
    """The batch loss: Σ weight·(mean over samples of each term, NaN samples skipped).

    Attributes:
        weights: per term of :data:`TERMS` (the reference's 1, 1, 1, 1 by default); a term
            missing from the mapping has weight 0.
        method: nearest-neighbour search (:func:`nearest_index`).
    """

    weights: Mapping[str, float] = field(default_factory=lambda: dict(DEFAULT_WEIGHTS))
    method: str = "auto"

    def __post_init__(self) -> None:
        unknown = sorted(set(self.weights) - set(TERMS))
        if unknown:
            raise ConfigError(f"unknown loss term(s) {unknown}; known: {', '.join(TERMS)}")
        for k, v in self.weights.items():
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v >= 0):
                raise ConfigError(f"loss weight {k}={v!r} must be a finite number >= 0")
        _method(self.method, torch.zeros(0))

    def __call__(self, samples: Sequence[LossSample], flows: Sequence[torch.Tensor]
                 ) -> tuple[torch.Tensor, dict[str, float]]:
        """Loss of a batch.

        Args:
            samples: B samples.
            flows: B (N0_b, 3) predicted residual flows, one per sample.
        Returns:
            (total scalar tensor with the gradient, ``{term: batch value}`` as floats, NaN where
            the term was NaN in every sample).
        """
        if len(samples) != len(flows) or not samples:
            raise InputError("flows", f"{len(flows)} flows for {len(samples)} samples",
                             "pass one predicted flow per sample, and at least one sample")
        per = [seflowpp_sample_loss(s.pc0, s.pc1, s.pch1, f, s.label0, s.label1, s.labelh,
                                    method=self.method) for s, f in zip(samples, flows)]
        total = sum(f.sum() * 0.0 for f in flows)
        values: dict[str, float] = {}
        for term in TERMS:
            finite = [p[term] for p in per if bool(torch.isfinite(p[term]))]
            if not finite:
                values[term] = float("nan")
                continue
            mean = torch.stack(finite).mean()
            values[term] = float(mean.detach())
            w = float(self.weights.get(term, 0.0))
            if w:
                total = total + w * mean
        return total, values
