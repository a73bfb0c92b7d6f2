"""Compiled inner loops of the ``rigid`` estimator, each beside its NumPy/SciPy twin.

The estimator spends its time in three small computations repeated a few thousand times per
frame: the exact two-directional outlier score of one motion against one neighbour-frame region
(:func:`cost_term`), the time-aware ICP's normal equations (:func:`icp_normal`) and gated
nearest-neighbour distances between small point sets (:func:`gated_nn`). In NumPy each is a
dozen array calls on a few hundred points plus a KD-tree build, so Python overhead dominates; the
numba versions fuse them into one call (a sorted-cell hash with the gate as the cell edge instead
of a KD-tree; the ICP's wide gates on finer cells searched in shells, and distance-only queries where
no index is read). Around them, the steps that were still a dozen NumPy calls per cluster are single
calls too (issue 13): the regions' ball queries (:class:`BallIndex`, in the KD-tree's own order),
the centre-matching candidates (:func:`match_candidates`, NumPy's pairwise means reproduced), the
quick scores (:meth:`FrameGrid.quick_terms`), the static/moving separation (:func:`separation`),
the local rows (:func:`local_rows`) and the voxel components (:func:`voxel_labels`); each gives the
bits of the code it replaced (tests), so the estimator's flow did not change.

Why numba: it is already installed with ``fast-hdbscan`` (the auto-labeller's option), compiles
plain loops without a build step, and ``cache=True`` keeps the machine code on disk, so only a
process that finds no cache pays the compile (about 10 s, once per installation).

Backends: ``HIMO_KERNELS=numba`` (the default when numba imports) or ``numpy`` (the twin: the
exact code these kernels replaced, KD-trees from SciPy). Both give the same nearest distances and
the same scores up to floating-point summation order (last-digit differences; the tests compare
them). :func:`use_backend` switches for tests and benchmarks.
"""

from __future__ import annotations

import contextlib
import logging
import os

import numpy as np
from scipy.spatial import cKDTree

log = logging.getLogger(__name__)

__all__ = ["BACKEND", "BallIndex", "FrameGrid", "bounds", "box_crop", "components", "cost_term", "gated_nn", "icp_normal", "icp_refine", "gather_region", "local_rows",
           "match_candidates", "separation", "use_backend", "vote_candidates", "vote_hist", "vote_peaks", "voxel_labels"]

try:  # numba is optional: the NumPy twin serves everything without it
    import numba
except ImportError:  # pragma: no cover - numba comes with fast-hdbscan, a dependency
    numba = None


def _default_backend() -> str:
    want = os.environ.get("HIMO_KERNELS", "").strip().lower()
    if want in ("numpy", "numba"):
        if want == "numba" and numba is None:
            log.warning("HIMO_KERNELS=numba but numba does not import; using the NumPy twin")
            return "numpy"
        return want
    if want:
        log.warning("HIMO_KERNELS=%r is not 'numba' or 'numpy'; using the default", want)
    return "numba" if numba is not None else "numpy"


#: "numba" or "numpy": which implementation the functions below run.
BACKEND = _default_backend()


@contextlib.contextmanager
def use_backend(name: str):
    """Run the block with the ``name`` backend ("numba" or "numpy")."""
    global BACKEND
    if name not in ("numba", "numpy"):
        raise ValueError(f"backend must be 'numba' or 'numpy', not {name!r}")
    if name == "numba" and numba is None:
        raise RuntimeError("numba is not installed")
    old, BACKEND = BACKEND, name
    try:
        yield
    finally:
        BACKEND = old


def _jit(fn):
    if numba is None:
        return fn
    try:
        return numba.njit(cache=True, nogil=True)(fn)
    except RuntimeError:  # no writable cache location (read-only install and home): no disk cache
        return numba.njit(nogil=True)(fn)


def _jit_inline(fn):
    """A helper inlined into its callers at numba's IR level: a call that passes arrays costs
    reference counting on every call (measured: a grid query 20× slower as calls than inlined)."""
    if numba is None:
        return fn
    try:
        return numba.njit(cache=True, nogil=True, inline="always")(fn)
    except RuntimeError:
        return numba.njit(nogil=True, inline="always")(fn)


# --------------------------------------------------------------------------------- NumPy twins
def _tree(points: np.ndarray) -> cKDTree:
    """A KD-tree for a few queries of a small point set (a cluster, its local region): the
    unbalanced, uncompacted build costs about half and finds the same nearest distances."""
    return cKDTree(points, balanced_tree=False, compact_nodes=False)


def _at0(p: np.ndarray, t: np.ndarray, v: np.ndarray, w: float, c: np.ndarray) -> np.ndarray:
    """``Twist.at0``: points seen at times t moved back to time 0 under the twist (v, w, c)."""
    u = np.broadcast_to(v, p.shape).copy()
    if w:
        u[:, 0] -= w * (p[:, 1] - c[1])
        u[:, 1] += w * (p[:, 0] - c[0])
    return p - t[:, None] * u


def local_rows(bp: np.ndarray, labels: np.ndarray, ap: np.ndarray, g: float,
               margin: float) -> np.ndarray:
    """Rows of the (compensated) neighbour-frame points ``bp`` that can belong to the object at
    ``ap``: the whole neighbour-frame clusters touching its box (grown by ``g``), cropped to the
    box grown by ``margin``. Whole clusters keep the object's *ends*, which fix its motion along a
    long side."""
    if BACKEND == "numba" and ap.shape[0] and bp.shape[0]:
        return _local_rows_nb(_f64(bp), np.ascontiguousarray(labels, np.int64), _f64(ap), float(g), float(margin))
    return _local_rows_numpy(bp, labels, ap, g, margin)


def _local_rows_numpy(bp, labels, ap, g, margin):
    lo, hi = ap.min(axis=0), ap.max(axis=0)
    # crop once to the larger box, then test the smaller one on the crop only
    big = max(g, margin)
    rows = np.nonzero(((bp >= lo - big) & (bp <= hi + big)).all(axis=1))[0]
    crop = bp[rows]
    touch = ((crop >= lo - g) & (crop <= hi + g)).all(axis=1)
    if not touch.any():
        return np.zeros(0, np.int64)
    lab = labels[rows]
    hit = np.zeros(int(lab.max()) + 1, bool)  # the labels touching the box, as a lookup table
    hit[lab[touch]] = True
    keep = hit[lab]
    if margin < g:
        keep &= ((crop >= lo - margin) & (crop <= hi + margin)).all(axis=1)
    return rows[keep]


def _score(d_list, g: float, tie: float) -> float:
    n = len(d_list)
    out = sum((d.size - np.count_nonzero(np.isfinite(d))) / d.size for d in d_list) / n
    dist = sum(float(np.minimum(d, g).mean()) for d in d_list) / n / g
    return float(out + tie * dist)


def _cost_term_numpy(ap, sub, rp, rt, rl, v, w, c, g, margin, tie):
    bp = _at0(rp, rt, v, w, c)
    loc = local_rows(bp, rl, ap, g, margin)
    if loc.size == 0:
        return None
    bl = bp[loc]
    d_ab, _ = _tree(bl).query(ap[sub], k=1, distance_upper_bound=g)
    if bl.shape[0] > sub.size:
        bl = bl[np.linspace(0, bl.shape[0] - 1, sub.size).astype(np.int64)]
    d_ba, _ = _tree(ap).query(bl, k=1, distance_upper_bound=g)
    return _score([d_ab, d_ba], g, tie)


def _icp_normal_numpy(a, ta, pb, tb, v, w, c, gate):
    ap = _at0(a, ta, v, w, c)
    bp = _at0(pb, tb, v, w, c)
    ata, atb = np.zeros((3, 3)), np.zeros(3)
    d, j = _tree(bp).query(ap, k=1, distance_upper_bound=gate)
    ok = np.isfinite(d)
    pairs = [(a[ok], ta[ok], pb[j[ok]], tb[j[ok]])]
    d, j = _tree(ap).query(bp, k=1, distance_upper_bound=gate)
    ok = np.isfinite(d)
    pairs.append((pb[ok], tb[ok], a[j[ok]], ta[j[ok]]))
    for p, tp, q, tq in pairs:
        if not p.shape[0]:
            continue
        s = tp - tq
        wv = tp[:, None] * (p[:, :2] - c[:2]) - tq[:, None] * (q[:, :2] - c[:2])
        b = p[:, :2] - q[:, :2]
        # rows: x → [s, 0, −w_y], y → [0, s, w_x]
        ata[0, 0] += float(s @ s)
        ata[1, 1] += float(s @ s)
        ata[0, 2] += float(-(s @ wv[:, 1]))
        ata[1, 2] += float(s @ wv[:, 0])
        ata[2, 2] += float((wv * wv).sum())
        atb[0] += float(s @ b[:, 0])
        atb[1] += float(s @ b[:, 1])
        atb[2] += float(-(wv[:, 1] @ b[:, 0]) + wv[:, 0] @ b[:, 1])
    return ata, atb


# ------------------------------------------------------------------------------ numba kernels
#: Grids with more (x, y) columns than this skip the column index (8 M columns: 64 MB).
_MAX_COLUMNS = 8_000_000
_COLUMNS_MIN = 5000


@_jit
def _grid_build(ref, cell):
    n = ref.shape[0]
    lo = np.empty(3)
    for k in range(3):
        lo[k] = ref[0, k]
    for i in range(1, n):
        for k in range(3):
            if ref[i, k] < lo[k]:
                lo[k] = ref[i, k]
    ijk = np.empty((n, 3), np.int64)
    dims = np.ones(3, np.int64)
    for i in range(n):
        for k in range(3):
            q = np.int64(np.floor((ref[i, k] - lo[k]) / cell))
            ijk[i, k] = q
            if q + 1 > dims[k]:
                dims[k] = q + 1
    keys = np.empty(n, np.int64)
    for i in range(n):
        keys[i] = (ijk[i, 0] * dims[1] + ijk[i, 1]) * dims[2] + ijk[i, 2]
    n_cells = dims[0] * dims[1] * dims[2]
    n_cols = dims[0] * dims[1]
    if n_cells <= max(4 * n, 4096):
        # compact grid (a cluster and its surroundings): a stable counting sort, and every cell's
        # start in a table: lookups are O(1)
        cols = np.zeros(n_cells + 1, np.int64)
        for i in range(n):
            cols[keys[i] + 1] += 1
        for c in range(n_cells):
            cols[c + 1] += cols[c]
        nxt = cols[:-1].copy()
        order = np.empty(n, np.int64)
        for i in range(n):
            order[nxt[keys[i]]] = i
            nxt[keys[i]] += 1
        skeys = keys[order]
    elif n_cols <= (_MAX_COLUMNS if n >= _COLUMNS_MIN else max(4 * n, 4096)):
        # a whole frame, or a small set spread over many cells (a region's crop around a
        # cluster: 300–1000 points in 5–10k cells of 0.3 m): a stable counting sort by (x, y)
        # column, then each column stably by its cells — the order of a stable sort by key, so
        # the same answers — and every column's start in a table: a cell's points are found by a
        # short binary search inside its column, not in the whole array
        cols = np.zeros(n_cols + 1, np.int64)
        for i in range(n):
            cols[keys[i] // dims[2] + 1] += 1
        for c in range(n_cols):
            cols[c + 1] += cols[c]
        nxt = cols[:-1].copy()
        order = np.empty(n, np.int64)
        for i in range(n):
            c = keys[i] // dims[2]
            order[nxt[c]] = i
            nxt[c] += 1
        for c in range(n_cols):
            s0, e0 = cols[c], cols[c + 1]
            if e0 - s0 <= 1:
                continue
            if e0 - s0 <= 32:  # insertion sort: stable, and short columns are the rule
                for p in range(s0 + 1, e0):
                    cur = order[p]
                    kc = keys[cur]
                    q = p - 1
                    while q >= s0 and keys[order[q]] > kc:
                        order[q + 1] = order[q]
                        q -= 1
                    order[q + 1] = cur
            else:
                seg = order[s0:e0].copy()
                sub = np.argsort(keys[seg], kind="mergesort")
                for p in range(e0 - s0):
                    order[s0 + p] = seg[sub[p]]
        skeys = keys[order]
    else:
        order = np.argsort(keys, kind="mergesort")  # stable: the same order as the table's
        skeys = keys[order]
        cols = np.zeros(0, np.int64)
    # the points themselves in cell order: a cell's scan reads consecutive memory
    sref = np.empty((n, 3))
    for i in range(n):
        sref[i] = ref[order[i]]
    return lo, dims, order, skeys, cols, sref


@_jit_inline
def _grid_mode(cols, dims):
    """0: ``cols`` holds every cell's start; 1: every (x, y) column's start; 2: nothing."""
    if cols.shape[0] == dims[0] * dims[1] * dims[2] + 1:  # (one z layer: columns are cells)
        return 0
    return 2 if cols.shape[0] == 0 else 1


@_jit_inline
def _column(cols, mode, n1, n2, x, y):
    """Rows [s, e) of the sorted keys that can hold column (x, y): the column's own range with a
    column table, else everything (the cell search then bisects it)."""
    if mode == 1:
        c = x * n1 + y
        return cols[c], cols[c + 1]
    if mode == 0:
        c = (x * n1 + y) * n2
        return cols[c], cols[c + n2]
    return 0, -1  # no table: the whole array (see _cell_in)


@_jit_inline
def _cell_in(skeys, cols, mode, cs, ce, key):
    """Rows [s, e) of the sorted keys equal to ``key``, inside the column range [cs, ce)."""
    if mode == 0:
        return cols[key], cols[key + 1]
    if ce < 0:
        cs, ce = 0, skeys.shape[0]
    s, e = cs, ce
    while s < e:  # lower bound of key
        mid = (s + e) >> 1
        if skeys[mid] < key:
            s = mid + 1
        else:
            e = mid
    e = s
    while e < ce and skeys[e] == key:
        e += 1
    return s, e


@_jit
def _grid_nn(q, ref, lo, dims, order, skeys, cols, sref, cell, gate, d, j):
    """Nearest ``ref`` point of every ``q`` point closer than ``gate`` (≤ cell): d (inf where
    none) and j (``len(ref)`` where none), as ``cKDTree.query(k=1, distance_upper_bound=gate)``.

    The query's own cell is scanned first; a neighbour cell only when its box is closer than the
    best distance so far (in dense clouds the nearest point is almost always in the own cell, so
    most of the 26 neighbours are skipped)."""
    g2 = gate * gate
    n_ref = ref.shape[0]
    mode = _grid_mode(cols, dims)
    n0, n1, n2 = dims[0], dims[1], dims[2]
    for i in range(q.shape[0]):
        best = g2
        bj = -1
        qx, qy, qz = q[i, 0], q[i, 1], q[i, 2]
        f0 = (qx - lo[0]) / cell
        f1 = (qy - lo[1]) / cell
        f2 = (qz - lo[2]) / cell
        c0, c1, c2 = np.floor(f0), np.floor(f1), np.floor(f2)
        # far outside the grid (also guards the integer conversion below)
        if c0 < -1 or c1 < -1 or c2 < -1 or c0 > n0 or c1 > n1 or c2 > n2:
            d[i] = np.inf
            j[i] = n_ref
            continue
        i0, i1, i2 = np.int64(c0), np.int64(c1), np.int64(c2)
        # squared distances from the query to its cell's lower / upper faces, per axis
        lo0, hi0 = ((f0 - c0) * cell) ** 2, ((c0 + 1 - f0) * cell) ** 2
        lo1, hi1 = ((f1 - c1) * cell) ** 2, ((c1 + 1 - f1) * cell) ** 2
        lo2, hi2 = ((f2 - c2) * cell) ** 2, ((c2 + 1 - f2) * cell) ** 2
        for rnd in range(2):  # round 0: the own cell only; round 1: the other 26
            for a in range(-1, 2):
                x = i0 + a
                if x < 0 or x >= n0:
                    continue
                b0 = lo0 if a < 0 else (hi0 if a > 0 else 0.0)
                if rnd == 1 and b0 >= best:
                    continue
                for b in range(-1, 2):
                    if rnd == 0 and (a != 0 or b != 0):
                        continue
                    y = i1 + b
                    if y < 0 or y >= n1:
                        continue
                    b1 = b0 + (lo1 if b < 0 else (hi1 if b > 0 else 0.0))
                    if rnd == 1 and b1 >= best:
                        continue
                    cs, ce = _column(cols, mode, n1, n2, x, y)
                    if cs == ce:
                        continue
                    for c in range(-1, 2):
                        if (rnd == 0) != (a == 0 and b == 0 and c == 0):
                            continue
                        z = i2 + c
                        if z < 0 or z >= n2:
                            continue
                        if rnd == 1 and b1 + (lo2 if c < 0 else (hi2 if c > 0 else 0.0)) >= best:
                            continue
                        s, e = _cell_in(skeys, cols, mode, cs, ce, (x * n1 + y) * n2 + z)
                        for p in range(s, e):
                            dx = qx - sref[p, 0]
                            dy = qy - sref[p, 1]
                            dz = qz - sref[p, 2]
                            dd = dx * dx + dy * dy + dz * dz
                            if dd < best:
                                best = dd
                                bj = order[p]
        if bj >= 0:
            d[i] = np.sqrt(best)
            j[i] = bj
        else:
            d[i] = np.inf
            j[i] = n_ref


@_jit
def _grid_dist(q, ref, lo, dims, order, skeys, cols, sref, gate, d):
    """The distances of :func:`_grid_nn` alone (cell = gate; inf where none within the gate),
    for callers that read no index: each (x, y) column's three cells around the query's z are
    one run of consecutive sorted rows (with a cell table: two lookups; with a column table: two
    bisections inside the column), so a query reads nine runs instead of 27 cells, the own
    column first and the others only when their box is closer than the best so far. The minimum
    of the same expression over the same points within the gate: the same distances. Grids
    without a table (2) go through :func:`_grid_nn`."""
    mode = _grid_mode(cols, dims)
    if mode == 2:
        j = np.empty(q.shape[0], np.int64)
        _grid_nn(q, ref, lo, dims, order, skeys, cols, sref, gate, gate, d, j)
        return
    g2 = gate * gate
    n0, n1, n2 = dims[0], dims[1], dims[2]
    for i in range(q.shape[0]):
        best = g2
        qx, qy, qz = q[i, 0], q[i, 1], q[i, 2]
        f0 = (qx - lo[0]) / gate
        f1 = (qy - lo[1]) / gate
        f2 = (qz - lo[2]) / gate
        c0, c1, c2 = np.floor(f0), np.floor(f1), np.floor(f2)
        if c0 < -1 or c1 < -1 or c2 < -1 or c0 > n0 or c1 > n1 or c2 > n2:
            d[i] = np.inf
            continue
        i0, i1, i2 = np.int64(c0), np.int64(c1), np.int64(c2)
        zs = max(i2 - 1, 0)
        ze = min(i2 + 1, n2 - 1)
        if zs > ze:
            d[i] = np.inf
            continue
        lo0, hi0 = ((f0 - c0) * gate) ** 2, ((c0 + 1 - f0) * gate) ** 2
        lo1, hi1 = ((f1 - c1) * gate) ** 2, ((c1 + 1 - f1) * gate) ** 2
        for rnd in range(2):
            for a in range(-1, 2):
                x = i0 + a
                if x < 0 or x >= n0:
                    continue
                b0 = lo0 if a < 0 else (hi0 if a > 0 else 0.0)
                if rnd == 1 and b0 >= best:
                    continue
                for b in range(-1, 2):
                    if (rnd == 0) != (a == 0 and b == 0):
                        continue
                    y = i1 + b
                    if y < 0 or y >= n1:
                        continue
                    if rnd == 1 and b0 + (lo1 if b < 0 else (hi1 if b > 0 else 0.0)) >= best:
                        continue
                    base = (x * n1 + y) * n2
                    if mode == 0:
                        s, e = cols[base + zs], cols[base + ze + 1]
                    else:
                        cs, ce = cols[x * n1 + y], cols[x * n1 + y + 1]
                        if cs == ce:
                            continue
                        k_lo, k_hi = base + zs, base + ze
                        s, e = cs, ce
                        while s < e:  # first row with key >= k_lo
                            mid = (s + e) >> 1
                            if skeys[mid] < k_lo:
                                s = mid + 1
                            else:
                                e = mid
                        e = ce
                        lo_e = s
                        while lo_e < e:  # first row with key > k_hi
                            mid = (lo_e + e) >> 1
                            if skeys[mid] <= k_hi:
                                lo_e = mid + 1
                            else:
                                e = mid
                        e = lo_e
                    for r in range(s, e):
                        dx = qx - sref[r, 0]
                        dy = qy - sref[r, 1]
                        dz = qz - sref[r, 2]
                        dd = dx * dx + dy * dy + dz * dz
                        if dd < best:
                            best = dd
        d[i] = np.sqrt(best) if best < g2 else np.inf


@_jit
def _grid_any(q, ref, lo, dims, order, skeys, cols, sref, cell, gate, out):
    """out[i] = the index of *a* ``ref`` point closer than ``gate`` (≤ cell) to ``q[i]``, the
    first one found (own column first), or ``len(ref)`` when there is none."""
    g2 = gate * gate
    n_ref = ref.shape[0]
    mode = _grid_mode(cols, dims)
    n0, n1, n2 = dims[0], dims[1], dims[2]
    for i in range(q.shape[0]):
        out[i] = n_ref
        qx, qy, qz = q[i, 0], q[i, 1], q[i, 2]
        c0 = np.floor((qx - lo[0]) / cell)
        c1 = np.floor((qy - lo[1]) / cell)
        c2 = np.floor((qz - lo[2]) / cell)
        if c0 < -1 or c1 < -1 or c2 < -1 or c0 > n0 or c1 > n1 or c2 > n2:
            continue
        i0, i1, i2 = np.int64(c0), np.int64(c1), np.int64(c2)
        found = -1
        for a in (0, -1, 1):
            x = i0 + a
            if found >= 0 or x < 0 or x >= n0:
                continue
            for b in (0, -1, 1):
                y = i1 + b
                if found >= 0 or y < 0 or y >= n1:
                    continue
                cs, ce = _column(cols, mode, n1, n2, x, y)
                if cs == ce:
                    continue
                for c in (0, -1, 1):
                    z = i2 + c
                    if found >= 0 or z < 0 or z >= n2:
                        continue
                    s, e = _cell_in(skeys, cols, mode, cs, ce, (x * n1 + y) * n2 + z)
                    for p in range(s, e):
                        dx = qx - sref[p, 0]
                        dy = qy - sref[p, 1]
                        dz = qz - sref[p, 2]
                        if dx * dx + dy * dy + dz * dz < g2:
                            found = order[p]
                            break
        if found >= 0:
            out[i] = found


@_jit
def _grid_nn_shells(q, ref, lo, dims, order, skeys, cols, sref, cell, gate, d, j):
    """:func:`_grid_nn` on a grid of cells smaller than the gate (``cell`` < ``gate``): the same
    nearest point within ``gate`` (the same distances; among points at exactly equal distance
    another may be taken, as the cells are visited in another order), found in shells of cells
    around the query's own — shell k holds the cells k steps away — and stopped once the best
    distance is below the nearest any later shell can hold ((k − 1)·cell); inside a shell a cell
    is read only when its box is closer than the best so far.

    Why: at a wide gate (the ICP's first, 1 m) on a dense surface a gate-sized cell holds tens of
    points, and each query reads its own cell whole although its nearest point is a few
    centimetres away; at 0.4 m cells it reads a few small cells instead (the ICP −18 %)."""
    g2 = gate * gate
    n_ref = ref.shape[0]
    mode = _grid_mode(cols, dims)
    n0, n1, n2 = dims[0], dims[1], dims[2]
    reach = np.int64(np.ceil(gate / cell))
    for i in range(q.shape[0]):
        best = g2
        bj = -1
        qx, qy, qz = q[i, 0], q[i, 1], q[i, 2]
        f0 = (qx - lo[0]) / cell
        f1 = (qy - lo[1]) / cell
        f2 = (qz - lo[2]) / cell
        c0, c1, c2 = np.floor(f0), np.floor(f1), np.floor(f2)
        if (c0 < -reach or c1 < -reach or c2 < -reach or c0 > n0 - 1 + reach or c1 > n1 - 1 + reach
                or c2 > n2 - 1 + reach):
            d[i] = np.inf
            j[i] = n_ref
            continue
        i0, i1, i2 = np.int64(c0), np.int64(c1), np.int64(c2)
        # distances from the query to its cell's lower / upper faces, per axis
        lo0, hi0 = (f0 - c0) * cell, (c0 + 1 - f0) * cell
        lo1, hi1 = (f1 - c1) * cell, (c1 + 1 - f1) * cell
        lo2, hi2 = (f2 - c2) * cell, (c2 + 1 - f2) * cell
        for k in range(reach + 1):
            if k >= 2 and best <= ((k - 1) * cell) ** 2:
                break  # every cell of shell k and beyond is farther than the best
            for a in range(-k, k + 1):
                x = i0 + a
                if x < 0 or x >= n0:
                    continue
                ga = 0.0 if a == 0 else ((-a - 1) * cell + lo0 if a < 0 else (a - 1) * cell + hi0)
                b0 = ga * ga
                if b0 >= best:
                    continue
                for b in range(-k, k + 1):
                    y = i1 + b
                    if y < 0 or y >= n1:
                        continue
                    gb = 0.0 if b == 0 else ((-b - 1) * cell + lo1 if b < 0 else (b - 1) * cell + hi1)
                    b1 = b0 + gb * gb
                    if b1 >= best:
                        continue
                    cs, ce = _column(cols, mode, n1, n2, x, y)
                    if cs == ce:
                        continue
                    # inside the shell's (x, y) square only its two z faces belong to shell k
                    zstep = 2 * k if (k > 0 and abs(a) < k and abs(b) < k) else 1
                    c = -k
                    while c <= k:
                        z = i2 + c
                        if z >= 0 and z < n2:
                            gc = 0.0 if c == 0 else ((-c - 1) * cell + lo2 if c < 0 else (c - 1) * cell + hi2)
                            if b1 + gc * gc < best:
                                s, e = _cell_in(skeys, cols, mode, cs, ce, (x * n1 + y) * n2 + z)
                                for p in range(s, e):
                                    dx = qx - sref[p, 0]
                                    dy = qy - sref[p, 1]
                                    dz = qz - sref[p, 2]
                                    dd = dx * dx + dy * dy + dz * dz
                                    if dd < best:
                                        best = dd
                                        bj = order[p]
                        c += zstep
        if bj >= 0:
            d[i] = np.sqrt(best)
            j[i] = bj
        else:
            d[i] = np.inf
            j[i] = n_ref


@_jit_inline
def _grid_nn_cell(q, ref, ag, cell, gate, d, j):
    """Nearest ``ref`` point within ``gate`` of every ``q`` point on the grid ``ag`` of ``ref``
    built with edge ``cell`` (≤ gate): :func:`_grid_nn` when the two are equal, else the shells."""
    if cell >= gate:
        _grid_nn(q, ref, ag[0], ag[1], ag[2], ag[3], ag[4], ag[5], gate, gate, d, j)
    else:
        _grid_nn_shells(q, ref, ag[0], ag[1], ag[2], ag[3], ag[4], ag[5], cell, gate, d, j)


@_jit
def _nn_cell(q, ref, gate, cell):
    """:func:`_nn` on a grid of ``min(cell, gate)`` cells (:func:`_grid_nn_shells`)."""
    d = np.empty(q.shape[0])
    j = np.empty(q.shape[0], np.int64)
    if ref.shape[0] == 0:
        d[:] = np.inf
        j[:] = 0
        return d, j
    cell = min(cell, gate)
    _grid_nn_cell(q, ref, _grid_build(ref, cell), cell, gate, d, j)
    return d, j


#: Cell edge of the ICP's nearest-neighbour grids (metres; gates above it are searched in shells of
#: cells, :func:`_grid_nn_shells`): 0.4 m was the fastest of 0.25–1.0 m on 646 ICPs of city and
#: highway frames (0.5 m and 0.3 m within 3 %)
ICP_CELL = 0.4


@_jit
def _nn(q, ref, gate):
    d = np.empty(q.shape[0])
    j = np.empty(q.shape[0], np.int64)
    if ref.shape[0] == 0:
        d[:] = np.inf
        j[:] = 0
        return d, j
    lo, dims, order, skeys, cols, sref = _grid_build(ref, gate)
    _grid_nn(q, ref, lo, dims, order, skeys, cols, sref, gate, gate, d, j)
    return d, j


@_jit_inline
def _at0_nb(p, t, vx, vy, vz, w, cx, cy):
    out = np.empty_like(p)
    for i in range(p.shape[0]):
        ux = vx - w * (p[i, 1] - cy)
        uy = vy + w * (p[i, 0] - cx)
        out[i, 0] = p[i, 0] - t[i] * ux
        out[i, 1] = p[i, 1] - t[i] * uy
        out[i, 2] = p[i, 2] - t[i] * vz
    return out


@_jit
def _cost_term_nb(ap, sub, rp, rt, rl, vx, vy, vz, w, cx, cy, g, margin, tie):
    return _cost_term_core(ap, _grid_build(ap, g), sub, rp, rt, rl, vx, vy, vz, w, cx, cy, g, margin, tie)


@_jit
def _cost_term_core(ap, ag, sub, rp, rt, rl, vx, vy, vz, w, cx, cy, g, margin, tie):
    """:func:`_cost_term_nb` with the index of ``ap`` (``_grid_build(ap, g)``) given: one index
    per motion serves every neighbour frame."""
    lo = np.empty(3)
    hi = np.empty(3)
    for k in range(3):
        lo[k] = ap[0, k]
        hi[k] = ap[0, k]
    for i in range(1, ap.shape[0]):
        for k in range(3):
            lo[k] = min(lo[k], ap[i, k])
            hi[k] = max(hi[k], ap[i, k])
    big = max(g, margin)
    m = rp.shape[0]
    # one pass: the rows inside the box grown by max(g, margin) (their compensated points are not
    # stored: the keep pass below computes them again, the same arithmetic, for the rows it keeps)
    # and the clusters touching the box grown by g
    rows = np.empty(m, np.int64)
    n = 0
    max_lab = 0
    any_touch = False
    touched = np.empty(m, np.int64)
    n_t = 0
    for i in range(m):
        ux = vx - w * (rp[i, 1] - cy)
        uy = vy + w * (rp[i, 0] - cx)
        bx = rp[i, 0] - rt[i] * ux
        by = rp[i, 1] - rt[i] * uy
        bz = rp[i, 2] - rt[i] * vz
        if (bx < lo[0] - big or bx > hi[0] + big or by < lo[1] - big or by > hi[1] + big
                or bz < lo[2] - big or bz > hi[2] + big):
            continue
        rows[n] = i
        li = rl[i]
        if li > max_lab:
            max_lab = li
        if not (bx < lo[0] - g or bx > hi[0] + g or by < lo[1] - g or by > hi[1] + g
                or bz < lo[2] - g or bz > hi[2] + g):
            touched[n_t] = li
            n_t += 1
            any_touch = True
        n += 1
    if not any_touch:
        return -1.0
    hit = np.zeros(max_lab + 1, np.bool_)
    for t in range(n_t):
        hit[touched[t]] = True
    bl = np.empty((n, 3))
    n_keep = 0
    for r in range(n):
        i = rows[r]
        if not hit[rl[i]]:
            continue
        ux = vx - w * (rp[i, 1] - cy)
        uy = vy + w * (rp[i, 0] - cx)
        bx = rp[i, 0] - rt[i] * ux
        by = rp[i, 1] - rt[i] * uy
        bz = rp[i, 2] - rt[i] * vz
        if margin < g:
            if (bx < lo[0] - margin or bx > hi[0] + margin or by < lo[1] - margin
                    or by > hi[1] + margin or bz < lo[2] - margin or bz > hi[2] + margin):
                continue
        bl[n_keep, 0], bl[n_keep, 1], bl[n_keep, 2] = bx, by, bz
        n_keep += 1
    bl = bl[:n_keep]
    qa = np.empty((sub.shape[0], 3))
    for i in range(sub.shape[0]):
        qa[i] = ap[sub[i]]
    # the sample's nearest kept points within g: only kept points inside the sample's box grown
    # by g can be one, so the grid is laid over that box (the same distances, a minimum over the
    # same candidates; the kept box is up to 2 m wider on every side)
    d_ab = _nn_dist_boxed(qa, bl, g)
    s = sub.shape[0]
    if n_keep > s:
        step = (n_keep - 1) / (s - 1) if s > 1 else 0.0
        bs = np.empty((s, 3))
        for k in range(s):
            idx = n_keep - 1 if k == s - 1 else np.int64(k * step)
            bs[k] = bl[idx]
        bl = bs
    d_ba = np.empty(bl.shape[0])
    _grid_dist(bl, ap, ag[0], ag[1], ag[2], ag[3], ag[4], ag[5], g, d_ba)
    out = 0.0
    dist = 0.0
    for d in (d_ab, d_ba):
        n_out = 0
        tot = 0.0
        for x in d:
            if not np.isfinite(x):
                n_out += 1
                tot += g
            else:
                tot += min(x, g)
        out += n_out / d.shape[0]
        dist += tot / d.shape[0]
    return out / 2 + tie * (dist / 2 / g)


#: :func:`_nn_dist_boxed` lays its own table over at most this many cells (else the general grid)
_BOXED_MAX_CELLS = 1 << 21


@_jit
def _nn_dist_boxed(q, p, g):
    """Distance from each ``q`` point to its nearest ``p`` point closer than ``g`` (inf where
    none): :func:`_nn` to the ``p`` inside the box of ``q`` grown by ``g`` (:func:`_in_box_nb`),
    with the grid laid over that box — known before ``p`` is read — and filled by a counting sort
    in one pass over ``p``: no copy of the box's points and no bounds pass over them. Only the
    distances: each is the minimum of the same expression over the points within ``g``, which
    the query's 3×3×3 cells hold (read as nine (x, y) columns, each one run of consecutive rows),
    whichever grid holds them and in whatever order. The exact score's sample → region
    direction, ~40 % of a score before (city sweeps)."""
    nq = q.shape[0]
    d = np.full(nq, np.inf)
    if nq == 0 or p.shape[0] == 0:
        return d
    lo = np.empty(3)
    hi = np.empty(3)
    for k in range(3):
        lo[k] = q[0, k]
        hi[k] = q[0, k]
    for i in range(1, nq):
        for k in range(3):
            lo[k] = min(lo[k], q[i, k])
            hi[k] = max(hi[k], q[i, k])
    for k in range(3):  # the arithmetic of _in_box_nb: the same box
        lo[k] = lo[k] - g
        hi[k] = hi[k] + g
    dims = np.empty(3, np.int64)
    n_cells = 1
    for k in range(3):
        span = (hi[k] - lo[k]) / g
        if not span < 4.0 * _BOXED_MAX_CELLS:  # (also a non-finite box)
            return _nn(q, _in_box_nb(p, q, g), g)[0]
        dims[k] = np.int64(np.floor(span)) + 1
        n_cells *= dims[k]
        if n_cells > _BOXED_MAX_CELLS:
            return _nn(q, _in_box_nb(p, q, g), g)[0]
    n1, n2 = dims[1], dims[2]
    m = p.shape[0]
    key = np.empty(m, np.int64)
    cols = np.zeros(n_cells + 1, np.int64)
    n = 0
    for i in range(m):
        x, y, z = p[i, 0], p[i, 1], p[i, 2]
        if x >= lo[0] and x <= hi[0] and y >= lo[1] and y <= hi[1] and z >= lo[2] and z <= hi[2]:
            # (x − lo) ≤ (hi − lo) in floating point too (rounding is monotonic): inside dims
            kk = ((np.int64(np.floor((x - lo[0]) / g)) * n1 + np.int64(np.floor((y - lo[1]) / g))) * n2
                  + np.int64(np.floor((z - lo[2]) / g)))
            key[i] = kk
            cols[kk + 1] += 1
            n += 1
        else:
            key[i] = -1
    if n == 0:
        return d
    for c in range(n_cells):
        cols[c + 1] += cols[c]
    nxt = cols[:-1].copy()
    sp = np.empty((n, 3))
    for i in range(m):
        kk = key[i]
        if kk >= 0:
            r = nxt[kk]
            sp[r, 0], sp[r, 1], sp[r, 2] = p[i, 0], p[i, 1], p[i, 2]
            nxt[kk] = r + 1
    g2 = g * g
    n0 = dims[0]
    for i in range(nq):
        qx, qy, qz = q[i, 0], q[i, 1], q[i, 2]
        f0 = (qx - lo[0]) / g
        f1 = (qy - lo[1]) / g
        f2 = (qz - lo[2]) / g
        c0, c1, c2 = np.floor(f0), np.floor(f1), np.floor(f2)
        i0, i1, i2 = np.int64(c0), np.int64(c1), np.int64(c2)
        lo0, hi0 = ((f0 - c0) * g) ** 2, ((c0 + 1 - f0) * g) ** 2
        lo1, hi1 = ((f1 - c1) * g) ** 2, ((c1 + 1 - f1) * g) ** 2
        best = g2
        # a column's three cells around the query's z are consecutive rows of the sorted points:
        # one run per (x, y) column, the query's own first, the other 8 when closer than the best
        zs = max(i2 - 1, 0)
        ze = min(i2 + 1, n2 - 1)
        for rnd in range(2):
            for a in range(-1, 2):
                x = i0 + a
                if x < 0 or x >= n0:
                    continue
                b0 = lo0 if a < 0 else (hi0 if a > 0 else 0.0)
                if rnd == 1 and b0 >= best:
                    continue
                for b in range(-1, 2):
                    if (rnd == 0) != (a == 0 and b == 0):
                        continue
                    y = i1 + b
                    if y < 0 or y >= n1:
                        continue
                    if rnd == 1 and b0 + (lo1 if b < 0 else (hi1 if b > 0 else 0.0)) >= best:
                        continue
                    base = (x * n1 + y) * n2
                    for r in range(cols[base + zs], cols[base + ze + 1]):
                        dx = qx - sp[r, 0]
                        dy = qy - sp[r, 1]
                        dz = qz - sp[r, 2]
                        dd = dx * dx + dy * dy + dz * dz
                        if dd < best:
                            best = dd
        if best < g2:
            d[i] = np.sqrt(best)
    return d


@_jit
def _in_box_nb(p, q, g):
    """The rows of ``p`` inside the box of ``q`` grown by ``g`` (bounds included), in their order."""
    if q.shape[0] == 0:
        return p[:0].copy()
    lo0, lo1, lo2 = q[0, 0], q[0, 1], q[0, 2]
    hi0, hi1, hi2 = lo0, lo1, lo2
    for i in range(1, q.shape[0]):
        lo0, hi0 = min(lo0, q[i, 0]), max(hi0, q[i, 0])
        lo1, hi1 = min(lo1, q[i, 1]), max(hi1, q[i, 1])
        lo2, hi2 = min(lo2, q[i, 2]), max(hi2, q[i, 2])
    lo0, lo1, lo2, hi0, hi1, hi2 = lo0 - g, lo1 - g, lo2 - g, hi0 + g, hi1 + g, hi2 + g
    out = np.empty_like(p)
    n = 0
    for i in range(p.shape[0]):
        x, y, z = p[i, 0], p[i, 1], p[i, 2]
        if x >= lo0 and x <= hi0 and y >= lo1 and y <= hi1 and z >= lo2 and z <= hi2:
            out[n, 0], out[n, 1], out[n, 2] = x, y, z
            n += 1
    return out[:n]


@_jit
def _exact_costs_nb(a, ta, sub, rp, rt, rl, seg, motions, cx, cy, g, margin, tie, empty):
    """:func:`_cost_term_nb` of every twist ``motions[k]`` = (vx, vy, vz, ω) about (cx, cy),
    averaged over the neighbour-frame segments ``seg`` of (rp, rt, rl); a segment no point of which
    can belong to the object scores ``empty``."""
    out = np.empty(motions.shape[0])
    n_seg = seg.shape[0] - 1
    for k in range(motions.shape[0]):
        vx, vy, vz, w = motions[k, 0], motions[k, 1], motions[k, 2], motions[k, 3]
        ap = _at0_nb(a, ta, vx, vy, vz, w, cx, cy)
        ag = _grid_build(ap, g)
        tot = 0.0
        for r in range(n_seg):
            s0, e0 = seg[r], seg[r + 1]
            term = _cost_term_core(ap, ag, sub, rp[s0:e0], rt[s0:e0], rl[s0:e0], vx, vy, vz, w, cx, cy,
                                   g, margin, tie)
            tot += empty if term < 0 else term
        out[k] = tot / n_seg if n_seg else 1.0
    return out


@_jit
def _icp_normal_nb(a, ta, pb, tb, vx, vy, vz, w, cx, cy, gate):
    if a.shape[0] == 0 or pb.shape[0] == 0:
        return np.zeros((3, 3)), np.zeros(3)
    ap = _at0_nb(a, ta, vx, vy, vz, w, cx, cy)
    cell = min(gate, ICP_CELL)
    return _icp_normal_core(a, ta, ap, _grid_build(ap, cell), cell, pb, tb, vx, vy, vz, w, cx, cy, gate)


@_jit
def _icp_normal_core(a, ta, ap, ag, cell, pb, tb, vx, vy, vz, w, cx, cy, gate):
    """:func:`_icp_normal_nb` with the compensated cluster ``ap`` and its index given (one per
    iteration for every neighbour frame; cells of ``cell`` ≤ gate); ``a`` and ``pb`` non-empty."""
    bp = _at0_nb(pb, tb, vx, vy, vz, w, cx, cy)
    ata = np.zeros((3, 3))
    atb = np.zeros(3)
    d1, j1 = _nn_cell(ap, bp, gate, cell)
    d2 = np.empty(bp.shape[0])
    j2 = np.empty(bp.shape[0], np.int64)
    _grid_nn_cell(bp, ap, ag, cell, gate, d2, j2)
    for direction in range(2):
        if direction == 0:
            n, P, tP, Q, tQ, dd, jj = a.shape[0], a, ta, pb, tb, d1, j1
        else:
            n, P, tP, Q, tQ, dd, jj = pb.shape[0], pb, tb, a, ta, d2, j2
        for i in range(n):
            if not np.isfinite(dd[i]):
                continue
            k = jj[i]
            s = tP[i] - tQ[k]
            wx = tP[i] * (P[i, 0] - cx) - tQ[k] * (Q[k, 0] - cx)
            wy = tP[i] * (P[i, 1] - cy) - tQ[k] * (Q[k, 1] - cy)
            bx = P[i, 0] - Q[k, 0]
            by = P[i, 1] - Q[k, 1]
            ata[0, 0] += s * s
            ata[0, 2] -= s * wy
            ata[1, 2] += s * wx
            ata[2, 2] += wx * wx + wy * wy
            atb[0] += s * bx
            atb[1] += s * by
            atb[2] += -wy * bx + wx * by
    ata[1, 1] = ata[0, 0]
    return ata, atb


#: a vote pair is left before its divisions beyond this factor of vmax·|Δt| (:func:`_vote_hist_nb`)
_VOTE_REACH = 1.0 + 1e-9


@_jit
def _vote_hist_nb(a, ta, pts, t, vmax, b, nb, hist):
    """Each (sample, point) pair votes for the velocity (Δx, Δy) / Δt when it is below vmax on
    both axes. A pair clearly beyond vmax on one axis (|Δ| > vmax·|Δt|·(1 + 1e-9)) is left before
    the divisions: its quotient, rounded, is beyond vmax too (the margin is ~10⁷ roundings), so
    the same pairs vote (a third to a half of a city region's pairs are that far)."""
    for i in range(a.shape[0]):
        for k in range(pts.shape[0]):
            dt = t[k] - ta[i]
            if not abs(dt) > 0.01:
                continue
            lim = vmax * abs(dt) * _VOTE_REACH
            dx = pts[k, 0] - a[i, 0]
            if abs(dx) > lim:
                continue
            dy = pts[k, 1] - a[i, 1]
            if abs(dy) > lim:
                continue
            ux = dx / dt
            uy = dy / dt
            if abs(ux) < vmax and abs(uy) < vmax:
                ix = min(max(np.int64(np.floor((ux + vmax) / b)), 0), nb - 1)
                iy = min(max(np.int64(np.floor((uy + vmax) / b)), 0), nb - 1)
                hist[ix * nb + iy] += 1.0


@_jit
def _vote_hist_rows_nb(a, ta, pts, t, rows, vmax, b, nb, hist):
    """:func:`_vote_hist_nb` against the region points ``rows`` (in that order), read in place."""
    for i in range(a.shape[0]):
        for r in range(rows.shape[0]):
            k = rows[r]
            dt = t[k] - ta[i]
            if not abs(dt) > 0.01:
                continue
            lim = vmax * abs(dt) * _VOTE_REACH
            dx = pts[k, 0] - a[i, 0]
            if abs(dx) > lim:
                continue
            dy = pts[k, 1] - a[i, 1]
            if abs(dy) > lim:
                continue
            ux = dx / dt
            uy = dy / dt
            if abs(ux) < vmax and abs(uy) < vmax:
                ix = min(max(np.int64(np.floor((ux + vmax) / b)), 0), nb - 1)
                iy = min(max(np.int64(np.floor((uy + vmax) / b)), 0), nb - 1)
                hist[ix * nb + iy] += 1.0


def _vote_hist_numpy(a, ta, pts, t, vmax, b, nb, hist):
    dt = t[None, :] - ta[:, None]
    ok = np.abs(dt) > 0.01
    dt = np.where(ok, dt, 1.0)
    # x and y separately and one mask: no (S, M, 2) temporaries (3× faster, same bins)
    ux = (pts[None, :, 0] - a[:, None, 0]) / dt
    uy = (pts[None, :, 1] - a[:, None, 1]) / dt
    ok &= (np.abs(ux) < vmax) & (np.abs(uy) < vmax)
    if ok.any():
        ix = np.floor((ux[ok] + vmax) / b).astype(np.int64).clip(0, nb - 1)
        iy = np.floor((uy[ok] + vmax) / b).astype(np.int64).clip(0, nb - 1)
        hist += np.bincount(ix * nb + iy, minlength=nb * nb)


@_jit
def _uniform3_lines(a, out):
    """``scipy.ndimage.uniform_filter1d(size=3, mode="constant")`` along each row of ``a``, with
    SciPy's running sum (the same floating-point operations, so the same bits)."""
    n, m = a.shape
    for i in range(n):
        tmp = 0.0 + a[i, 0] + (a[i, 1] if m > 1 else 0.0)
        out[i, 0] = tmp / 3.0
        for k in range(1, m):
            tmp += (a[i, k + 1] if k + 1 < m else 0.0) - (a[i, k - 2] if k >= 2 else 0.0)
            out[i, k] = tmp / 3.0


@_jit
def _vote_smooth_nb(hist, nb):
    """The vote histogram smoothed by a 3×3 mean, padded by two zeros each side, and its 5×5
    window maxima along axis 1 (``rmax``), exactly as ``scipy.ndimage.uniform_filter`` /
    ``maximum_filter`` give them: the same running sums per axis (axis 0 first), and a separable
    maximum (exact). :func:`_vote_peaks_nb` and :func:`_vote_top_nb` read them."""
    # zero-padded copy (two cells each side): the running sums need no branches
    e = np.zeros((nb + 4, nb + 4))
    for i in range(nb):
        for j in range(nb):
            e[i + 2, j + 2] = hist[i * nb + j]
    # axis 0: one running sum per column, rows in order (SciPy's line filter, column-parallel);
    # with e[k] = h[k − 2]: sum(0) = (0 + h[0]) + h[1], then += h[i + 1] − h[i − 2]
    t = np.zeros((nb, nb + 4))
    tmp = np.empty(nb + 4)
    for j in range(nb + 4):
        tmp[j] = (0.0 + e[2, j]) + e[3, j]
        t[0, j] = tmp[j] / 3.0
    for i in range(1, nb):
        for j in range(nb + 4):
            tmp[j] += e[i + 3, j] - e[i, j]
            t[i, j] = tmp[j] / 3.0
    # axis 1 the same way along each row of t (its columns 2 .. nb+1 are the data), into a copy
    # with a ring of two zeros (the maximum filter's outside values)
    smp = np.zeros((nb + 4, nb + 4))
    for i in range(nb):
        acc = (0.0 + t[i, 2]) + t[i, 3]
        smp[i + 2, 2] = acc / 3.0
        for j in range(1, nb):
            acc += t[i, j + 3] - t[i, j]
            smp[i + 2, j + 2] = acc / 3.0
    # 5×5 maxima, separable and branch-free over the padded grid: along axis 1, then axis 0. Only
    # bins above zero can be peaks, so a window maximum below zero (rounding residue of the sums)
    # counting as the zeros outside changes nothing
    rmax = np.zeros((nb + 4, nb))
    for i in range(nb):
        r = smp[i + 2]
        out = rmax[i + 2]
        for j in range(nb):
            out[j] = max(max(max(r[j], r[j + 1]), max(r[j + 2], r[j + 3])), r[j + 4])
    return smp, rmax


@_jit
def _vote_peaks_nb(hist, nb):
    """The vote histogram smoothed by a 3×3 mean and its local maxima over 5×5 bins (both with
    zeros outside), exactly as ``scipy.ndimage.uniform_filter`` / ``maximum_filter`` give them."""
    smp, rmax = _vote_smooth_nb(hist, nb)
    peaks = np.zeros((nb, nb), np.bool_)
    n_peaks = 0
    for i in range(nb):
        r0, r1, r2, r3, r4 = rmax[i], rmax[i + 1], rmax[i + 2], rmax[i + 3], rmax[i + 4]
        row = smp[i + 2]
        for j in range(nb):
            v = row[j + 2]
            top = v > 0 and v >= max(max(max(r0[j], r1[j]), max(r2[j], r3[j])), r4[j])
            peaks[i, j] = top
            n_peaks += top
    # the peaks in row-major order (as np.nonzero lists them) and their smoothed values
    pi = np.empty(n_peaks, np.int64)
    pj = np.empty(n_peaks, np.int64)
    vals = np.empty(n_peaks)
    k = 0
    for i in range(nb):
        for j in range(nb):
            if peaks[i, j]:
                pi[k], pj[k], vals[k] = i, j, smp[i + 2, j + 2]
                k += 1
    return smp[2:nb + 2, 2:nb + 2], peaks, vals, pi, pj


@_jit
def _vote_top_nb(hist, nb, k, min_value):
    """Rows and columns of the ``k`` largest local maxima of :func:`_vote_peaks_nb` whose value
    exceeds ``min_value``, largest first, equal values in row-major order — what
    :func:`strongest_peaks` picks from its list — without listing the other maxima (a city vote
    lists ~2,200, most of them rounding residue)."""
    if k <= 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    smp, rmax = _vote_smooth_nb(hist, nb)
    topv = np.empty(k)
    topi = np.empty(k, np.int64)
    topj = np.empty(k, np.int64)
    n = 0
    for i in range(nb):
        r0, r1, r2, r3, r4 = rmax[i], rmax[i + 1], rmax[i + 2], rmax[i + 3], rmax[i + 4]
        row = smp[i + 2]
        for j in range(nb):
            v = row[j + 2]
            if not v > min_value or (n == k and not v > topv[k - 1]):
                continue
            if v < max(max(max(r0[j], r1[j]), max(r2[j], r3[j])), r4[j]):
                continue
            p = n if n < k else k - 1  # the slot it takes (the last one dropped when full), moved
            while p > 0 and topv[p - 1] < v:  # up past every smaller value, not past an equal one
                topv[p], topi[p], topj[p] = topv[p - 1], topi[p - 1], topj[p - 1]
                p -= 1
            topv[p], topi[p], topj[p] = v, i, j
            if n < k:
                n += 1
    return topi[:n].copy(), topj[:n].copy()


@_jit_inline
def _find(parent, x):
    while parent[x] != x:
        parent[x] = parent[parent[x]]
        x = parent[x]
    return x


@_jit
def _components_nb(occupied, offsets):
    """Connected components of the sorted voxel keys ``occupied`` joined along ``offsets`` (key
    differences): labels 0..K−1 numbered in order of each component's first voxel, as
    ``scipy.sparse.csgraph.connected_components`` numbers them."""
    n = occupied.shape[0]
    parent = np.arange(n)
    for i in range(n):
        for o in offsets:
            key = occupied[i] + o
            p = np.searchsorted(occupied, key)
            if p < n and occupied[p] == key:
                ri, rp = _find(parent, i), _find(parent, p)
                if ri != rp:
                    if ri < rp:
                        parent[rp] = ri
                    else:
                        parent[ri] = rp
    return _numbered(parent)


@_jit_inline
def _numbered(parent):
    """Labels 0..K−1 of the union-find forest ``parent``, in order of each tree's root (unions
    keep the smaller index as the root, so the root is the component's first voxel)."""
    n = parent.shape[0]
    labels = np.empty(n, np.int64)
    count = 0
    for i in range(n):
        r = _find(parent, i)
        if r == i:
            labels[i] = count
            count += 1
        else:
            labels[i] = labels[r]
    return labels


@_jit
def _components_table_nb(occupied, offsets, slot):
    """:func:`_components_nb` with each key's voxel index in the table ``slot`` (−1: empty), the
    keys' neighbours inside the table (the keys carry a voxel of padding on every side)."""
    n = occupied.shape[0]
    parent = np.arange(n)
    for i in range(n):
        for o in offsets:
            p = slot[occupied[i] + o]
            if p >= 0:
                ri, rp = _find(parent, i), _find(parent, p)
                if ri != rp:
                    if ri < rp:
                        parent[rp] = ri
                    else:
                        parent[ri] = rp
    return _numbered(parent)


@_jit
def _voxel_labels_nb(pts, voxel_m, limit, half_offsets):
    """``rigid.voxel_components`` in one compiled call: the voxel keys (floor, clip to ±limit,
    shifted to start at 0, one voxel of padding), their sorted unique values, the components of
    :func:`_components_nb`, and each point's label 1..K."""
    n = pts.shape[0]
    ijk = np.empty((n, 3), np.int64)
    for i in range(n):
        for k in range(3):
            f = np.floor(pts[i, k] / voxel_m)
            ijk[i, k] = np.int64(min(max(f, -limit), limit))
    lo = np.empty(3, np.int64)
    dims = np.empty(3, np.int64)
    for k in range(3):
        m0, m1 = ijk[0, k], ijk[0, k]
        for i in range(1, n):
            m0 = min(m0, ijk[i, k])
            m1 = max(m1, ijk[i, k])
        lo[k] = m0
        dims[k] = m1 - m0 + 3
    key = np.empty(n, np.int64)
    for i in range(n):
        key[i] = ((ijk[i, 0] - lo[0] + 1) * dims[1] + (ijk[i, 1] - lo[1] + 1)) * dims[2] + (ijk[i, 2] - lo[2] + 1)
    offsets = np.empty(half_offsets.shape[0], np.int64)
    for o in range(half_offsets.shape[0]):
        offsets[o] = (half_offsets[o, 0] * dims[1] + half_offsets[o, 1]) * dims[2] + half_offsets[o, 2]
    n_cells = dims[0] * dims[1] * dims[2]
    inverse = np.empty(n, np.int64)
    if n_cells <= max(8 * n, 4096):
        # a compact box (a cluster's parts): a table of every cell, its occupied voxels numbered
        # in key order — the same sorted unique keys, the same unions in the same order (every
        # neighbour found by one lookup instead of a binary search), so the same labels
        slot = np.full(n_cells, -1, np.int64)
        for i in range(n):
            slot[key[i]] = 0
        occupied = np.empty(n, np.int64)
        m = 0
        for c in range(n_cells):
            if slot[c] == 0:
                slot[c] = m
                occupied[m] = c
                m += 1
        for i in range(n):
            inverse[i] = slot[key[i]]
        labels = _components_table_nb(occupied[:m], offsets, slot)
    else:
        # a whole frame (~7k voxels of ~90k points at 0.6 m): the distinct keys through a hash
        # table, then only those sorted — the same sorted unique keys and each point's index in
        # them as an argsort of every point's key (which took 4–7 ms of a frame), so the same labels
        bits = 4
        while (1 << bits) < 2 * n:
            bits += 1
        cap = 1 << bits
        mask = cap - 1
        shift = np.uint64(64 - bits)
        table_key = np.full(cap, -1, np.int64)
        table_id = np.empty(cap, np.int64)
        first = np.empty(n, np.int64)  # the distinct keys in order of first appearance
        ids = np.empty(n, np.int64)
        m = 0
        for i in range(n):
            kk = key[i]
            h = np.int64((np.uint64(kk) * np.uint64(0x9E3779B97F4A7C15)) >> shift)
            while table_key[h] != -1 and table_key[h] != kk:
                h = (h + 1) & mask
            if table_key[h] == -1:
                table_key[h] = kk
                table_id[h] = m
                first[m] = kk
                m += 1
            ids[i] = table_id[h]
        order = np.argsort(first[:m])
        rank = np.empty(m, np.int64)
        occupied = np.empty(m, np.int64)
        for r in range(m):
            rank[order[r]] = r
            occupied[r] = first[order[r]]
        for i in range(n):
            inverse[i] = rank[ids[i]]
        labels = _components_nb(occupied, offsets)
    out = np.empty(n, np.int64)
    for i in range(n):
        out[i] = labels[inverse[i]] + 1
    return out


def voxel_labels(pts: np.ndarray, voxel_m: float, limit: int, half_offsets: np.ndarray) -> np.ndarray | None:
    """Labels of :func:`_voxel_labels_nb` (numba backend; ``pts`` non-empty), or None: the
    caller's NumPy/SciPy path."""
    if BACKEND == "numba":
        return _voxel_labels_nb(_f64(pts), float(voxel_m), float(limit), np.ascontiguousarray(half_offsets, np.int64))
    return None


#: Whole-frame queries (≥ this many points) run on this many threads: the kernels release the GIL.
_PARALLEL_MIN = 20000

_THREADS = 2
_POOL = None


def _pool():
    global _POOL
    if _POOL is None:
        import concurrent.futures
        _POOL = concurrent.futures.ThreadPoolExecutor(_THREADS, thread_name_prefix="himo-kernels")
    return _POOL


def _forget_pool() -> None:
    """In a forked child (a Celery prefork worker): the parent's threads do not exist here, so a
    pool inherited from it would take work and never run it."""
    global _POOL
    _POOL = None


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_pool)


class FrameGrid:
    """Gated nearest-neighbour queries against one whole frame's points, the index built once
    (numba backend: a sorted-cell hash with cell = gate; NumPy twin: the frame's KD-tree)."""

    def __init__(self, points: np.ndarray, gate: float, tree: cKDTree | None = None, threads: int = _THREADS) -> None:
        self.points = _f64(points)
        self.gate = float(gate)
        self._tree = tree
        self._grid = None
        #: threads of a whole-frame query (1: the calling thread only — a worker given one core)
        self.threads = max(1, min(int(threads), _THREADS))

    def _chunks(self, kernel, q, *outs) -> None:
        """Run a nogil kernel over ``q`` in chunks on ``threads`` threads when q is a whole frame."""
        if self._grid is None:
            self._grid = _grid_build(self.points, self.gate)
        args = (self.points, *self._grid, self.gate, self.gate)
        n = q.shape[0]
        if n < _PARALLEL_MIN or self.threads == 1:
            kernel(q, *args, *outs)
            return
        cuts = np.linspace(0, n, self.threads + 1).astype(np.int64)
        futures = [_pool().submit(kernel, q[a:b], *args, *(o[a:b] for o in outs))
                   for a, b in zip(cuts[:-1], cuts[1:])]
        for f in futures:
            f.result()

    def query(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distance (inf where none within the gate) and index of each q's nearest point."""
        if BACKEND == "numba" and self.points.shape[0]:
            q = _f64(q)
            d = np.empty(q.shape[0])
            j = np.empty(q.shape[0], np.int64)
            self._chunks(_grid_nn, q, d, j)
            return d, j
        if self._tree is None:
            self._tree = cKDTree(self.points)
        return self._tree.query(q, k=1, distance_upper_bound=self.gate, workers=self.threads)

    def any_within(self, q: np.ndarray) -> np.ndarray:
        """Index of *a* point within the gate of each q (``len(points)`` where none): the first
        one found, not necessarily the nearest (the NumPy twin returns the nearest)."""
        if BACKEND == "numba" and self.points.shape[0]:
            q = _f64(q)
            out = np.empty(q.shape[0], np.int64)
            self._chunks(_grid_any, q, out)
            return out
        return self.query(q)[1]

    def quick_terms(self, base: np.ndarray, shifts: np.ndarray, tie: float) -> np.ndarray:
        """(C,) one-directional scores of the points ``base + shifts[c]`` against this grid: the
        fraction without a point within the gate plus ``tie`` times their mean distance (capped
        at the gate) over the gate — ``rigid``'s quick candidate score, one call for all C."""
        base, shifts = _f64(base), _f64(shifts)
        g = self.gate
        if BACKEND == "numba" and self.points.shape[0] and base.shape[0]:
            if self._grid is None:
                self._grid = _grid_build(self.points, self.gate)
            return _quick_terms_nb(base, shifts, self.points, *self._grid, g, tie)
        pred = base[None] + shifts[:, None, :]
        d, _ = self.query(pred.reshape(-1, 3))
        d = d.reshape(shifts.shape[0], -1)
        out = (d.shape[1] - np.count_nonzero(np.isfinite(d), axis=1)) / d.shape[1]
        return out + tie * (np.minimum(d, g).mean(axis=1) / g)

    def has_near(self, q: np.ndarray) -> np.ndarray:
        """Whether each q has a point within the gate (stops at the first one found)."""
        return self.any_within(q) < self.points.shape[0]


@_jit
def _local_rows_nb(bp, labels, ap, g, margin):
    """:func:`local_rows`, compiled (the same comparisons, so the same rows)."""
    lo = np.empty(3)
    hi = np.empty(3)
    for k in range(3):
        lo[k] = ap[0, k]
        hi[k] = ap[0, k]
    for i in range(1, ap.shape[0]):
        for k in range(3):
            lo[k] = min(lo[k], ap[i, k])
            hi[k] = max(hi[k], ap[i, k])
    big = max(g, margin)
    lb = np.empty(3)
    hb = np.empty(3)
    lg = np.empty(3)
    hg = np.empty(3)
    lm = np.empty(3)
    hm = np.empty(3)
    for k in range(3):
        lb[k], hb[k] = lo[k] - big, hi[k] + big
        lg[k], hg[k] = lo[k] - g, hi[k] + g
        lm[k], hm[k] = lo[k] - margin, hi[k] + margin
    m = bp.shape[0]
    rows = np.empty(m, np.int64)
    touch = np.empty(m, np.bool_)
    n = 0
    max_lab = -1
    any_touch = False
    for i in range(m):
        x, y, z = bp[i, 0], bp[i, 1], bp[i, 2]
        if not (x >= lb[0] and x <= hb[0] and y >= lb[1] and y <= hb[1] and z >= lb[2] and z <= hb[2]):
            continue
        rows[n] = i
        t = x >= lg[0] and x <= hg[0] and y >= lg[1] and y <= hg[1] and z >= lg[2] and z <= hg[2]
        touch[n] = t
        if t:
            any_touch = True
            if labels[i] > max_lab:
                max_lab = labels[i]
        n += 1
    if not any_touch:
        return np.zeros(0, np.int64)
    hit = np.zeros(max_lab + 1, np.bool_)
    for k in range(n):
        if touch[k]:
            hit[labels[rows[k]]] = True
    out = np.empty(n, np.int64)
    n_out = 0
    for k in range(n):
        i = rows[k]
        lab = labels[i]
        if lab > max_lab or lab < 0 or not hit[lab]:
            continue
        if margin < g:
            x, y, z = bp[i, 0], bp[i, 1], bp[i, 2]
            if not (x >= lm[0] and x <= hm[0] and y >= lm[1] and y <= hm[1] and z >= lm[2] and z <= hm[2]):
                continue
        out[n_out] = i
        n_out += 1
    return out[:n_out].copy()


@_jit_inline
def _pairwise_leaf(a, s, n):
    """NumPy's pairwise-summation leaf (n ≤ 128): 8 accumulators, then the rest in order."""
    if n < 8:
        res = 0.0
        for i in range(n):
            res += a[s + i]
        return res
    r0, r1, r2, r3 = a[s], a[s + 1], a[s + 2], a[s + 3]
    r4, r5, r6, r7 = a[s + 4], a[s + 5], a[s + 6], a[s + 7]
    i = 8
    while i < n - (n % 8):
        r0 += a[s + i]
        r1 += a[s + i + 1]
        r2 += a[s + i + 2]
        r3 += a[s + i + 3]
        r4 += a[s + i + 4]
        r5 += a[s + i + 5]
        r6 += a[s + i + 6]
        r7 += a[s + i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[s + i]
        i += 1
    return res


@_jit
def _pairwise_sum(a, s, n):
    """NumPy's pairwise summation of ``a[s:s + n]`` (``np.add.reduce`` of a contiguous float64
    array: leaves of up to 128 values, halves above at a multiple of 8), so that a compiled mean
    has the same bits as ``ndarray.mean()`` (tests). The halving runs on an explicit stack: numba's
    disk cache does not load self-recursive functions safely (it crashed the process)."""
    if n <= 128:
        return _pairwise_leaf(a, s, n)
    st_s = np.empty(128, np.int64)  # nodes: start, length, state (0 new, 1 left done, 2 both)
    st_n = np.empty(128, np.int64)
    st_k = np.empty(128, np.int64)
    vals = np.empty(128)
    top, nv = 0, 0
    st_s[0], st_n[0], st_k[0] = s, n, 0
    while top >= 0:
        ns, nn, k = st_s[top], st_n[top], st_k[top]
        if nn <= 128:
            vals[nv] = _pairwise_leaf(a, ns, nn)
            nv += 1
            top -= 1
            continue
        half = nn // 2
        half -= half % 8
        if k == 0:
            st_k[top] = 1
            top += 1
            st_s[top], st_n[top], st_k[top] = ns, half, 0
        elif k == 1:
            st_k[top] = 2
            top += 1
            st_s[top], st_n[top], st_k[top] = ns + half, nn - half, 0
        else:
            vals[nv - 2] = vals[nv - 2] + vals[nv - 1]
            nv -= 1
            top -= 1
    return vals[0]


@_jit
def _match_candidates_nb(points, times, labels, votable, ca, tca, lo_count, hi_count, vmin, vmax, keep):
    """:func:`match_candidates` of one region, compiled: (K, 3) velocities, slowest first."""
    n = labels.shape[0]
    lo_lab, hi_lab = np.int64(0), np.int64(-1)
    first = True
    for i in range(n):
        if votable[i]:
            if first:
                lo_lab, hi_lab, first = labels[i], labels[i], False
            lo_lab = min(lo_lab, labels[i])
            hi_lab = max(hi_lab, labels[i])
    if first:
        return np.zeros((0, 3))
    max_lab = hi_lab - lo_lab  # labels shifted to 0 .. max_lab (their order kept)
    cnt = np.zeros(max_lab + 2, np.int64)  # per label, then its start in the label-sorted rows
    for i in range(n):
        if votable[i]:
            cnt[labels[i] - lo_lab + 1] += 1
    start = cnt.copy()
    for k in range(max_lab + 1):
        start[k + 1] += start[k]
    rows = np.empty(start[max_lab + 1], np.int64)
    nxt = start[:-1].copy()
    for i in range(n):  # a stable counting sort: each label's rows in their order
        if votable[i]:
            rows[nxt[labels[i] - lo_lab]] = i
            nxt[labels[i] - lo_lab] += 1
    vel = np.empty((max_lab + 1, 3))
    speed = np.empty(max_lab + 1)
    m = 0
    tbuf = np.empty(rows.shape[0])
    for lab in range(max_lab + 1):
        c = cnt[lab + 1]
        if c == 0 or not (c >= lo_count and c <= hi_count):
            continue
        s0 = start[lab]
        for k in range(c):
            tbuf[k] = times[rows[s0 + k]]
        dt = _pairwise_sum(tbuf, 0, c) / c - tca
        if abs(dt) < 0.01:
            continue
        v = np.empty(3)
        for d in range(2):
            acc = points[rows[s0], d]
            for k in range(1, c):
                acc += points[rows[s0 + k], d]
            v[d] = (acc / c - ca[d]) / dt
        v[2] = 0.0
        sp = np.sqrt(v[0] * v[0] + v[1] * v[1])
        if vmin <= sp <= vmax:
            vel[m] = v
            speed[m] = sp
            m += 1
    order = np.argsort(speed[:m], kind="mergesort")  # stable, as Python's sort
    out = np.empty((min(m, keep), 3))
    for k in range(out.shape[0]):
        out[k] = vel[order[k]]
    return out


def match_candidates(points, times, labels, votable, ca, tca: float, lo_count: float, hi_count: float,
                     vmin: float, vmax: float, keep: int) -> list[np.ndarray]:
    """Velocities that carry a cluster's centre ``ca`` (mean firing time ``tca``) onto the centre
    of a neighbour-frame cluster of one region (``labels``; only rows ``votable``, all when None)
    with between ``lo_count`` and ``hi_count`` points, at ``vmin``–``vmax`` m/s (horizontal; the
    ``keep`` slowest, slowest first). Centres and mean times are NumPy's means bit for bit."""
    if BACKEND == "numba":
        vis = np.ones(labels.shape[0], np.bool_) if votable is None else np.ascontiguousarray(votable, np.bool_)
        out = _match_candidates_nb(_f64(points), _f64(times), np.ascontiguousarray(labels, np.int64), vis,
                                   _f64(ca), float(tca), float(lo_count), float(hi_count), float(vmin),
                                   float(vmax), int(keep))
        return list(out)
    if votable is not None:
        labels, times, points = labels[votable], times[votable], points[votable]
    labs, counts = np.unique(labels, return_counts=True)
    good = (counts >= lo_count) & (counts <= hi_count)
    cand = []
    for lab in labs[good]:
        sel = labels == lab
        dt = float(times[sel].mean()) - tca
        if abs(dt) < 0.01:
            continue
        v = (points[sel].mean(axis=0) - ca) / dt
        v[2] = 0.0
        sp = float(np.linalg.norm(v))
        if vmin <= sp <= vmax:
            cand.append((sp, v))
    cand.sort(key=lambda c: c[0])
    return [v for _, v in cand[:keep]]


@_jit
def _quick_terms_nb(base, shifts, ref, lo, dims, order, skeys, cols, sref, g, tie):
    """:meth:`FrameGrid.quick_terms`, compiled: the same distances (:func:`_grid_dist`) and NumPy's
    pairwise mean of them, so the same bits."""
    s = base.shape[0]
    out = np.empty(shifts.shape[0])
    q = np.empty((s, 3))
    d = np.empty(s)
    for c in range(shifts.shape[0]):
        for i in range(s):
            for k in range(3):
                q[i, k] = base[i, k] + shifts[c, k]
        _grid_dist(q, ref, lo, dims, order, skeys, cols, sref, g, d)
        n_in = 0
        for i in range(s):
            if np.isfinite(d[i]):
                n_in += 1
            d[i] = min(d[i], g)
        out[c] = (s - n_in) / s + tie * ((_pairwise_sum(d, 0, s) / s) / g)
    return out


@_jit
def _separation_nb(q, qm, rp, rt, seg, vx, vy, vz, w, cx, cy, gate):
    """:func:`separation`, compiled: per segment of (rp, rt), the points inside the box of q
    (resp. of qm, once compensated) grown by ``gate``, in their order, and their nearest distances
    on a grid of half-gate cells (:func:`_nn_cell`: the same distances, −22 % against gate-sized
    cells on 217 separations of city and highway frames)."""
    nq = q.shape[0]
    ds = np.full(nq, np.inf)
    dm = np.full(nq, np.inf)
    if nq == 0:
        return ds, dm
    lo_s = np.empty(3)
    hi_s = np.empty(3)
    lo_m = np.empty(3)
    hi_m = np.empty(3)
    for k in range(3):
        a0, a1, b0, b1 = q[0, k], q[0, k], qm[0, k], qm[0, k]
        for i in range(1, nq):
            a0 = min(a0, q[i, k])
            a1 = max(a1, q[i, k])
            b0 = min(b0, qm[i, k])
            b1 = max(b1, qm[i, k])
        lo_s[k], hi_s[k], lo_m[k], hi_m[k] = a0 - gate, a1 + gate, b0 - gate, b1 + gate
    for r in range(seg.shape[0] - 1):
        s0, e0 = seg[r], seg[r + 1]
        near = np.empty((e0 - s0, 3))
        n = 0
        for i in range(s0, e0):
            if (rp[i, 0] >= lo_s[0] and rp[i, 0] <= hi_s[0] and rp[i, 1] >= lo_s[1] and rp[i, 1] <= hi_s[1]
                    and rp[i, 2] >= lo_s[2] and rp[i, 2] <= hi_s[2]):
                near[n] = rp[i]
                n += 1
        if n:
            d, _ = _nn_cell(q, near[:n], gate, 0.5 * gate)
            for i in range(nq):
                if d[i] < ds[i]:
                    ds[i] = d[i]
        # compensated and tested in one pass (the arithmetic of _at0_nb), not the whole region
        # compensated into a new array first
        n = 0
        for i in range(s0, e0):
            ux = vx - w * (rp[i, 1] - cy)
            uy = vy + w * (rp[i, 0] - cx)
            bx = rp[i, 0] - rt[i] * ux
            by = rp[i, 1] - rt[i] * uy
            bz = rp[i, 2] - rt[i] * vz
            if (bx >= lo_m[0] and bx <= hi_m[0] and by >= lo_m[1] and by <= hi_m[1]
                    and bz >= lo_m[2] and bz <= hi_m[2]):
                near[n, 0], near[n, 1], near[n, 2] = bx, by, bz
                n += 1
        if n:
            d, _ = _nn_cell(qm, near[:n], gate, 0.5 * gate)
            for i in range(nq):
                if d[i] < dm[i]:
                    dm[i] = d[i]
    return ds, dm


#: de Bruijn bit scan: ``_DEBRUIJN_INDEX[(b * _DEBRUIJN) >> 58]`` is i for the one-bit word b = 2**i
_DEBRUIJN = np.uint64(0x03F79D71B4CB0A89)
_DEBRUIJN_INDEX = np.zeros(64, np.int64)
for _i in range(64):
    _DEBRUIJN_INDEX[(((1 << _i) * 0x03F79D71B4CB0A89) % (1 << 64)) >> 58] = _i
del _i


@_jit
def _columns_build(data, perm, cell):
    """(x, y) columns of edge ``cell`` over the points ``data[perm]``: lower corner, dims, every
    column's start in the column-sorted order (a stable counting sort, so a column's positions
    stay ascending), those positions, and the points in that order."""
    n = perm.shape[0]
    lo = np.empty(2)
    hi = np.empty(2)
    for k in range(2):
        lo[k] = data[0, k]
        hi[k] = data[0, k]
    for i in range(1, n):
        for k in range(2):
            lo[k] = min(lo[k], data[i, k])
            hi[k] = max(hi[k], data[i, k])
    dims = np.empty(2, np.int64)
    for k in range(2):
        dims[k] = np.int64(np.floor((hi[k] - lo[k]) / cell)) + 1
    keys = np.empty(n, np.int64)
    for i in range(n):
        p = perm[i]
        x = min(np.int64(np.floor((data[p, 0] - lo[0]) / cell)), dims[0] - 1)
        y = min(np.int64(np.floor((data[p, 1] - lo[1]) / cell)), dims[1] - 1)
        keys[i] = x * dims[1] + y
    n_cols = dims[0] * dims[1]
    start = np.zeros(n_cols + 1, np.int64)
    for i in range(n):
        start[keys[i] + 1] += 1
    for c in range(n_cols):
        start[c + 1] += start[c]
    nxt = start[:-1].copy()
    order = np.empty(n, np.int64)
    for i in range(n):
        order[nxt[keys[i]]] = i
        nxt[keys[i]] += 1
    spts = np.empty((n, 3))
    for i in range(n):
        spts[i] = data[perm[order[i]]]
    return lo, dims, start, order, spts


@_jit
def _ball_positions_nb(cx, cy, cz, r, cell, lo, dims, start, order, spts):
    """Positions (in ``perm``, the tree's order) of the points within ``r`` of (cx, cy, cz)
    (squared distance summed x, y, z and compared with r², as SciPy's ``query_ball_point``),
    ascending: the columns were built over ``points[perm]``, so ``order`` holds positions."""
    r2 = r * r
    fx0 = np.floor((cx - r - lo[0]) / cell)
    fx1 = np.floor((cx + r - lo[0]) / cell)
    fy0 = np.floor((cy - r - lo[1]) / cell)
    fy1 = np.floor((cy + r - lo[1]) / cell)
    if not (fx1 >= 0 and fy1 >= 0 and fx0 < dims[0] and fy0 < dims[1]):  # also NaN
        return np.zeros(0, np.int64)
    x0, x1 = np.int64(max(fx0, 0.0)), np.int64(min(fx1, dims[0] - 1.0))
    y0, y1 = np.int64(max(fy0, 0.0)), np.int64(min(fy1, dims[1] - 1.0))
    # the matches as bits of a bitmap over all positions, read back in ascending order: a region
    # is thousands of positions in ~100 ascending runs (one per column), and sorting them cost
    # more than finding them
    n_words = (spts.shape[0] + 63) >> 6
    bits = np.zeros(n_words, np.uint64)
    n = 0
    w_lo, w_hi = n_words, -1
    for x in range(x0, x1 + 1):
        for p in range(start[x * dims[1] + y0], start[x * dims[1] + y1 + 1]):
            dx = spts[p, 0] - cx
            dy = spts[p, 1] - cy
            dz = spts[p, 2] - cz
            if dx * dx + dy * dy + dz * dz <= r2:
                pos = order[p]
                w = pos >> 6
                bits[w] |= np.uint64(1) << np.uint64(pos & 63)
                w_lo = min(w_lo, w)
                w_hi = max(w_hi, w)
                n += 1
    out = np.empty(n, np.int64)
    k = 0
    one = np.uint64(1)
    for w in range(w_lo, w_hi + 1):
        x = bits[w]
        while x != 0:
            low = x & (~x + one)  # the lowest set bit
            out[k] = (w << 6) + _DEBRUIJN_INDEX[(low * _DEBRUIJN) >> np.uint64(58)]
            k += 1
            x ^= low
    return out


@_jit
def _gather_region_nb(pos, pts, times, labels, near, own):
    """The region's rows ``pos`` of per-point arrays in the tree's order, in one pass: points,
    times, labels and (with ``own`` ≥ 0) the votable mask ``near < 0 | near == own``."""
    n = pos.shape[0]
    p = np.empty((n, 3))
    t = np.empty(n)
    lab = np.empty(n, labels.dtype)
    vot = np.empty(n if own >= 0 else 0, np.bool_)
    for k in range(n):
        i = pos[k]
        p[k, 0], p[k, 1], p[k, 2] = pts[i, 0], pts[i, 1], pts[i, 2]
        t[k] = times[i]
        lab[k] = labels[i]
        if own >= 0:
            vot[k] = near[i] < 0 or near[i] == own
    return p, t, lab, vot


def gather_region(pos: np.ndarray, pts: np.ndarray, times: np.ndarray, labels: np.ndarray,
                  near: np.ndarray, own: int | None):
    """``(pts[pos], times[pos], labels[pos], votable)``, votable = ``(near[pos] < 0) |
    (near[pos] == own)`` or None without ``own``: one compiled pass (numba backend)."""
    if BACKEND == "numba" and pts.dtype == np.float64 and times.dtype == np.float64 and pts.flags.c_contiguous:
        p, t, lab, vot = _gather_region_nb(np.ascontiguousarray(pos, np.int64), pts, times, labels,
                                           np.ascontiguousarray(near, np.int64), -1 if own is None else int(own))
        return p, t, lab, (vot if own is not None else None)
    votable = None
    if own is not None:
        nr = near[pos]
        votable = (nr < 0) | (nr == own)
    return pts[pos], times[pos], labels[pos], votable


class BallIndex:
    """Fixed-radius queries ("every point within r of c") against one frame's points, in the
    order SciPy's ``cKDTree.query_ball_point`` returns them, the index built once.

    That order is the tree's own: its depth-first traversal visits the leaves lesser side first,
    and the leaves partition ``tree.indices`` in that order, so the rows come sorted by their
    position in ``tree.indices`` whatever the pruning. The order matters (it decides which points
    the vote and the ICP subsample; any other moved single 5 Hz city seeds by up to 11 points), so
    the numba backend reproduces it: (x, y) columns of ``cell`` metres over the points taken in
    tree order, every column's start in a table, and the positions found sorted. The NumPy twin
    asks the tree."""

    #: at most this many columns: a frame of a huge extent gets wider columns, not a huge table
    MAX_COLUMNS = 1_000_000

    def __init__(self, tree: cKDTree, cell: float = 2.0) -> None:
        self.tree = tree
        self.perm = np.ascontiguousarray(tree.indices, np.int64)
        self.points = _f64(tree.data).reshape(-1, 3)
        self.cell = float(cell)
        if self.points.shape[0]:
            x, y = self.points[:, 0], self.points[:, 1]
            ext = np.array([x.max() - x.min(), y.max() - y.min()])  # (per column: ptp along axis 0 is slow)
            if np.isfinite(ext).all():
                self.cell = max(self.cell, float(np.sqrt(ext[0] * ext[1] / self.MAX_COLUMNS)),
                                float(ext.max()) / self.MAX_COLUMNS)
        self._cols = None
        self._rank = None

    def rows(self, centre: np.ndarray, r: float) -> np.ndarray:
        """(K,) int64 rows of the points within ``r`` of ``centre`` (3,), in the tree's order."""
        return self.perm[self.positions(centre, r)]

    def positions(self, centre: np.ndarray, r: float) -> np.ndarray:
        """The same points as their positions in ``tree.indices``, ascending (``rows`` =
        ``perm[positions]``): per-point arrays kept in that order (:meth:`in_tree_order`) are
        read front to back, not at random rows of a frame-sized array."""
        if not self.points.shape[0]:
            return np.zeros(0, np.int64)
        if BACKEND == "numba":
            if self._cols is None:
                self._cols = _columns_build(self.points, self.perm, self.cell)
            lo, dims, start, order, spts = self._cols
            return _ball_positions_nb(float(centre[0]), float(centre[1]), float(centre[2]), float(r),
                                      self.cell, lo, dims, start, order, spts)
        if self._rank is None:  # filled before it is published: clusters query on several threads
            rank = np.empty(self.perm.size, np.int64)
            rank[self.perm] = np.arange(self.perm.size)
            self._rank = rank
        rows = np.asarray(self.tree.query_ball_point(centre, r), np.int64).reshape(-1)
        return self._rank[rows]  # ascending: the tree lists its points in this order

    def in_tree_order(self, values: np.ndarray) -> np.ndarray:
        """``values`` (one per point) reordered to the tree's order: ``values[rows] ==
        in_tree_order(values)[positions]``."""
        return values[self.perm]

    def region_arrays(self, pts: np.ndarray, times: np.ndarray, offset: float, labels: np.ndarray,
                      near: np.ndarray) -> tuple:
        """:meth:`in_tree_order` of a neighbour frame's (points, times + offset, labels, near
        labels) — what :func:`gather_region` reads — in one compiled pass (numba backend)."""
        if BACKEND == "numba" and pts.dtype == np.float64 and times.dtype == np.float64:
            return _tree_order_nb(self.perm, _f64(pts), _f64(times), float(offset),
                                  np.ascontiguousarray(labels, np.int64), np.ascontiguousarray(near, np.int64))
        return (self.in_tree_order(pts), self.in_tree_order(times) + offset, self.in_tree_order(labels),
                self.in_tree_order(near))


@_jit
def _tree_order_nb(perm, pts, times, offset, labels, near):
    n = perm.shape[0]
    p = np.empty((n, 3))
    t = np.empty(n)
    lab = np.empty(n, np.int64)
    nr = np.empty(n, np.int64)
    for i in range(n):
        j = perm[i]
        p[i, 0], p[i, 1], p[i, 2] = pts[j, 0], pts[j, 1], pts[j, 2]
        t[i] = times[j] + offset
        lab[i] = labels[j]
        nr[i] = near[j]
    return p, t, lab, nr


@_jit
def _icp_refine_nb(a, ta, pb, tb, seg, vx, vy, vz, w, cx, cy, gates, n_par, ridge, max_w):
    """The whole time-aware ICP loop of ``RigidFlowEstimator._refine`` (no intra-frame pairs):
    per gate, the normal equations of every neighbour-frame segment, a ridge on ω, the solve,
    the clip, and the stop when the motion changes by less than 1 mm/s and 1 mrad/s."""
    for g_i in range(gates.shape[0]):
        gate = gates[g_i]
        ata = np.zeros((3, 3))
        atb = np.zeros(3)
        if a.shape[0]:
            ap = _at0_nb(a, ta, vx, vy, vz, w, cx, cy)
            cell = min(gate, ICP_CELL)
            ag = _grid_build(ap, cell)
            for r in range(seg.shape[0] - 1):
                s, e = seg[r], seg[r + 1]
                if e == s:
                    continue
                ata_r, atb_r = _icp_normal_core(a, ta, ap, ag, cell, pb[s:e], tb[s:e], vx, vy, vz, w, cx, cy,
                                                gate)
                ata += ata_r
                atb += atb_r
        if ata[0, 0] <= 1e-12:
            break
        ata[2, 0], ata[2, 1] = ata[0, 2], ata[1, 2]
        if n_par == 3:
            ata[2, 2] += ridge * ata[0, 0]
            sol = np.linalg.solve(ata, atb)
            nvx, nvy = sol[0], sol[1]
            w_new = min(max(sol[2], -max_w), max_w)
        else:
            nvx, nvy = atb[0] / ata[0, 0], atb[1] / ata[0, 0]
            w_new = 0.0
        dv = np.sqrt((nvx - vx) ** 2 + (nvy - vy) ** 2 + vz ** 2)
        done = dv < 1e-3 and abs(w_new - w) < 1e-3
        vx, vy, vz, w = nvx, nvy, 0.0, w_new
        if done:
            break
    return vx, vy, vz, w


@_jit
def _icp_regions_nb(a, ta, rp, rt, rl, seg, vx, vy, vz, w, cx, cy, g, margin, cap, gates, n_par, ridge,
                    max_w):
    """``RigidFlowEstimator._refine`` from the joined regions in one call: per region the rows
    that can belong to the object under the starting motion (:func:`_local_rows_nb` on both
    compensated), at most ``cap`` of them evenly spaced (NumPy's ``linspace(0, n − 1, cap)``
    truncated: ``i·step + 0``, the last one ``n − 1``), then :func:`_icp_refine_nb` on them."""
    ap = _at0_nb(a, ta, vx, vy, vz, w, cx, cy)
    n_seg = seg.shape[0] - 1
    pb = np.empty((rp.shape[0], 3))
    tb = np.empty(rp.shape[0])
    out_seg = np.zeros(n_seg + 1, np.int64)
    n = 0
    for r in range(n_seg):
        s0, e0 = seg[r], seg[r + 1]
        if ap.shape[0] and e0 > s0:
            bp = _at0_nb(rp[s0:e0], rt[s0:e0], vx, vy, vz, w, cx, cy)
            loc = _local_rows_nb(bp, rl[s0:e0], ap, g, margin)
            k = loc.shape[0]
            if k > cap:
                step = (k - 1) / (cap - 1) if cap > 1 else 0.0
                for i in range(cap):
                    j = loc[k - 1] if (i == cap - 1 and cap > 1) else loc[np.int64(i * step + 0.0)]
                    pb[n] = rp[s0 + j]
                    tb[n] = rt[s0 + j]
                    n += 1
            else:
                for i in range(k):
                    pb[n] = rp[s0 + loc[i]]
                    tb[n] = rt[s0 + loc[i]]
                    n += 1
        out_seg[r + 1] = n
    return _icp_refine_nb(a, ta, pb[:n], tb[:n], out_seg, vx, vy, vz, w, cx, cy, gates, n_par, ridge, max_w)


@_jit
def _extents_nb(a):
    """(extent along the xy axis of largest variance, extent across it, z extent) of the points
    ``a``: the principal axes of the 2×2 xy covariance in closed form (the angle of
    ``atan2(2·sxy, sxx − syy) / 2``), where NumPy's twin asks ``np.linalg.eigh``."""
    n = a.shape[0]
    mx = 0.0
    my = 0.0
    for i in range(n):
        mx += a[i, 0]
        my += a[i, 1]
    mx /= n
    my /= n
    sxx = 0.0
    sxy = 0.0
    syy = 0.0
    for i in range(n):
        dx, dy = a[i, 0] - mx, a[i, 1] - my
        sxx += dx * dx
        sxy += dx * dy
        syy += dy * dy
    th = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)
    c, s = np.cos(th), np.sin(th)
    lo1 = hi1 = lo2 = hi2 = 0.0
    zlo = zhi = a[0, 2]
    for i in range(n):
        dx, dy = a[i, 0] - mx, a[i, 1] - my
        p1 = c * dx + s * dy
        p2 = -s * dx + c * dy
        if i == 0:
            lo1 = hi1 = p1
            lo2 = hi2 = p2
        else:
            lo1, hi1 = min(lo1, p1), max(hi1, p1)
            lo2, hi2 = min(lo2, p2), max(hi2, p2)
        zlo, zhi = min(zlo, a[i, 2]), max(zhi, a[i, 2])
    return hi1 - lo1, hi2 - lo2, zhi - zlo


def extents(a: np.ndarray) -> tuple[float, float, float]:
    """(major, minor, height) extents of a non-empty cluster (``rigid``'s road-user size test):
    along and across the xy axis of largest variance, and in z."""
    if BACKEND == "numba":
        return _extents_nb(_f64(a))
    xy = a[:, :2] - a[:, :2].mean(axis=0)
    _, vecs = np.linalg.eigh(xy.T @ xy)  # ascending: the last column is the axis of largest variance
    minor, major = np.ptp(xy @ vecs, axis=0)
    return float(major), float(minor), float(np.ptp(a[:, 2]))


# ---------------------------------------------------------------------------------- dispatch
def _f64(x: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(x, dtype=np.float64)


def gated_nn(query: np.ndarray, ref: np.ndarray, gate: float) -> tuple[np.ndarray, np.ndarray]:
    """Nearest ``ref`` point of each ``query`` point closer than ``gate``: distances (inf where
    none) and indices (``len(ref)`` where none), like ``cKDTree(ref).query(query, k=1,
    distance_upper_bound=gate)``."""
    if BACKEND == "numba" and ref.shape[0]:
        return _nn(_f64(query), _f64(ref), float(gate))
    return _tree(ref).query(query, k=1, distance_upper_bound=gate)


def separation(q, tq, regions, v, w, c, gate: float) -> tuple[np.ndarray, np.ndarray]:
    """For each cluster point q (fired at tq): the distance to its nearest neighbour-frame point
    within ``gate`` as seen ("static", inf where none) and with both compensated under the twist
    (v, w, c) ("moving"); ``regions`` = [(points, times), ...] or a :class:`JoinedRegions` of
    (points, times, labels). Only region points inside the
    cluster's box grown by ``gate`` are searched (the same answer: nothing else is that near)."""
    qm = _at0(q, tq, np.asarray(v, np.float64), float(w), c)
    if BACKEND == "numba":
        if isinstance(regions, JoinedRegions) and regions:
            rp, rt, _, seg = regions.joined()
        elif regions:
            rp = np.concatenate([r[0] for r in regions])
            rt = np.concatenate([r[1] for r in regions])
            seg = np.cumsum([0] + [r[0].shape[0] for r in regions]).astype(np.int64)
        else:
            rp, rt, seg = np.zeros((0, 3)), np.zeros(0), np.zeros(1, np.int64)
        return _separation_nb(_f64(q), _f64(qm), _f64(rp), _f64(rt), seg, float(v[0]), float(v[1]),
                              float(v[2]), float(w), float(c[0]), float(c[1]), float(gate))
    ds = np.full(q.shape[0], np.inf)
    dm = np.full(q.shape[0], np.inf)
    for rp, rt, *_ in regions:
        near = rp[_in_box(rp, q, gate)]
        if near.shape[0]:
            ds = np.minimum(ds, _tree(near).query(q, k=1, distance_upper_bound=gate)[0])
        bm = _at0(rp, rt, np.asarray(v, np.float64), float(w), c)
        near = bm[_in_box(bm, qm, gate)]
        if near.shape[0]:
            dm = np.minimum(dm, _tree(near).query(qm, k=1, distance_upper_bound=gate)[0])
    return ds, dm


def _in_box(points: np.ndarray, ref: np.ndarray, margin: float) -> np.ndarray:
    """Points inside the axis-aligned bounding box of ``ref`` grown by ``margin``."""
    lo = ref.min(axis=0) - margin
    hi = ref.max(axis=0) + margin
    return np.all((points >= lo) & (points <= hi), axis=1)


def cost_term(ap, sub, rp, rt, rl, v, w, c, g, margin, tie) -> float | None:
    """Exact two-directional outlier score of one region (module doc of ``rigid``, step 5):
    cluster points ``ap`` (already at time 0), the sample ``sub`` of them, neighbour-frame points
    ``rp`` fired at ``rt`` with cluster labels ``rl``, under the twist (v, w, c). None when no
    region point can belong to the object."""
    if BACKEND == "numba":
        out = _cost_term_nb(_f64(ap), np.ascontiguousarray(sub, np.int64), _f64(rp), _f64(rt),
                            np.ascontiguousarray(rl, np.int64), float(v[0]), float(v[1]),
                            float(v[2]), float(w), float(c[0]), float(c[1]), float(g),
                            float(margin), float(tie))
        return None if out < 0 else float(out)
    return _cost_term_numpy(ap, sub, rp, rt, rl, v, w, c, g, margin, tie)


def join_regions(regions) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """[(points, times, labels), ...] as one (points, times, labels, segment starts) of float64 /
    int64 contiguous arrays: the compiled kernels' form of a cluster's neighbour-frame regions."""
    rp = _f64(np.concatenate([r[0] for r in regions]))
    rt = _f64(np.concatenate([r[1] for r in regions]))
    rl = np.ascontiguousarray(np.concatenate([r[2] for r in regions]), np.int64)
    seg = np.cumsum([0] + [r[0].shape[0] for r in regions]).astype(np.int64)
    return rp, rt, rl, seg


class JoinedRegions(list):
    """A cluster's regions [(points, times, labels), ...] that joins them (:func:`join_regions`)
    once: every exact score of the cluster's search reads the same regions."""

    _joined = None

    def joined(self):
        if self._joined is None:
            self._joined = join_regions(self)
        return self._joined


def exact_costs(a, ta, sub, regions, motions, c, g, margin, tie) -> np.ndarray:
    """(K,) exact scores of the twists ``motions`` (K, 4) = (vx, vy, vz, ω) about the centre c of
    the cluster (a, ta): :func:`cost_term` per region, averaged (``1 + tie`` for a region none of
    whose points can belong to the object; 1 with no region). ``regions`` = [(points, times,
    labels), ...] (a :class:`JoinedRegions` is joined once for all its calls). The candidates'
    scores of ``rigid`` and its axis sweep, in one call."""
    motions = np.asarray(motions, np.float64).reshape(-1, 4)
    empty = 1.0 + tie
    if BACKEND == "numba" and regions:
        rp, rt, rl, seg = regions.joined() if isinstance(regions, JoinedRegions) else join_regions(regions)
        return _exact_costs_nb(_f64(a), _f64(ta), np.ascontiguousarray(sub, np.int64), rp, rt, rl, seg,
                               _f64(motions), float(c[0]), float(c[1]), float(g), float(margin),
                               float(tie), empty)
    out = np.empty(motions.shape[0])
    for k, (vx, vy, vz, w) in enumerate(motions):
        v = np.array([vx, vy, vz])
        ap = _at0(a, ta, v, float(w), c)
        terms = [cost_term(ap, sub, rp, rt, rl, v, float(w), c, g, margin, tie) for rp, rt, rl in regions]
        out[k] = float(np.mean([empty if t is None else t for t in terms])) if terms else 1.0
    return out


def sweep_costs(a, ta, sub, regions, vels, c, g, margin, tie) -> np.ndarray:
    """:func:`exact_costs` of translations ``vels`` (K, 3)."""
    vels = np.asarray(vels, np.float64).reshape(-1, 3)
    return exact_costs(a, ta, sub, regions, np.c_[vels, np.zeros(len(vels))], c, g, margin, tie)

def icp_normal(a, ta, pb, tb, v, w, c, gate) -> tuple[np.ndarray, np.ndarray]:
    """The time-aware ICP's normal equations (3×3, 3) from the nearest pairs within ``gate``,
    both directions, between the cluster (a, ta) and neighbour-frame points (pb, tb), each
    compensated under the twist (v, w, c); rows (vx, vy, ω)."""
    if BACKEND == "numba":
        ata, atb = _icp_normal_nb(_f64(a), _f64(ta), _f64(pb), _f64(tb), float(v[0]), float(v[1]),
                                  float(v[2]), float(w), float(c[0]), float(c[1]), float(gate))
        return ata, atb
    return _icp_normal_numpy(a, ta, pb, tb, v, w, c, gate)


def vote_hist(a, ta, pts, t, vmax: float, b: float, nb: int, hist: np.ndarray, rows=None) -> None:
    """Add the time-aware velocity votes of every pair (cluster point, region point) to the
    (nb·nb,) float histogram ``hist`` of bin ``b`` m/s over ±``vmax`` (module doc, step 4).
    ``rows``: vote with the region points ``pts[rows], t[rows]`` only (read in place: no copies)."""
    if BACKEND == "numba":
        if rows is None:
            _vote_hist_nb(_f64(a), _f64(ta), _f64(pts), _f64(t), float(vmax), float(b), int(nb), hist)
        else:
            _vote_hist_rows_nb(_f64(a), _f64(ta), _f64(pts), _f64(t), np.ascontiguousarray(rows, np.int64),
                               float(vmax), float(b), int(nb), hist)
    elif rows is None:
        _vote_hist_numpy(a, ta, pts, t, vmax, b, nb, hist)
    else:
        _vote_hist_numpy(a, ta, pts[rows], t[rows], vmax, b, nb, hist)


def components(occupied: np.ndarray, offsets: np.ndarray) -> np.ndarray | None:
    """Labels of :func:`_components_nb` (numba backend), or None: the caller's SciPy path."""
    if BACKEND == "numba":
        return _components_nb(np.ascontiguousarray(occupied, np.int64),
                              np.ascontiguousarray(offsets, np.int64))
    return None


@_jit
def _bounds_nb(a):
    lo = a[0].copy()
    hi = a[0].copy()
    for i in range(1, a.shape[0]):
        for k in range(a.shape[1]):
            x = a[i, k]
            if x < lo[k]:
                lo[k] = x
            if x > hi[k]:
                hi[k] = x
    return lo, hi


@_jit
def _box_crop_nb(points, times, labels, lo, hi):
    n = 0
    keep = np.empty(points.shape[0], np.int64)
    for i in range(points.shape[0]):
        x, y, z = points[i, 0], points[i, 1], points[i, 2]
        if x >= lo[0] and x <= hi[0] and y >= lo[1] and y <= hi[1] and z >= lo[2] and z <= hi[2]:
            keep[n] = i
            n += 1
    p = np.empty((n, 3))
    t = np.empty(n)
    lab = np.empty(n, labels.dtype)
    for k in range(n):
        i = keep[k]
        p[k, 0], p[k, 1], p[k, 2] = points[i, 0], points[i, 1], points[i, 2]
        t[k] = times[i]
        lab[k] = labels[i]
    return p, t, lab


def box_crop(points: np.ndarray, times: np.ndarray, labels: np.ndarray, lo: np.ndarray, hi: np.ndarray):
    """(points, times, labels) of the points inside the box [lo, hi] (bounds included), in their
    order: one compiled pass instead of a mask over a whole region and three gathers."""
    if BACKEND == "numba" and points.dtype == np.float64 and times.dtype == np.float64:
        return _box_crop_nb(np.ascontiguousarray(points), np.ascontiguousarray(times), np.ascontiguousarray(labels),
                            _f64(lo), _f64(hi))
    keep = np.all((points >= lo) & (points <= hi), axis=1)
    return points[keep], times[keep], labels[keep]


def bounds(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(``a.min(axis=0)``, ``a.max(axis=0)``) of a non-empty float64 (N, D) array of finite values,
    in one compiled pass (NumPy's axis-0 reductions over (N, 3) rows are strided: ~10 µs each)."""
    if BACKEND == "numba" and a.dtype == np.float64 and a.shape[0]:
        return _bounds_nb(np.ascontiguousarray(a))
    return a.min(axis=0), a.max(axis=0)


def strongest_peaks(vals: np.ndarray, k: int, min_value: float) -> np.ndarray:
    """Positions in ``vals`` of its ``k`` largest values above ``min_value``, largest first, equal
    values in their listed order (a stable sort)."""
    real = np.nonzero(vals > min_value)[0]
    return real[np.argsort(-vals[real], kind="stable")[:k]]


def vote_candidates(hist: np.ndarray, nb: int, k: int, min_value: float) -> tuple[np.ndarray, np.ndarray]:
    """(rows, columns) of the ``k`` strongest maxima of :func:`vote_peaks` above ``min_value``
    (:func:`strongest_peaks` of its list), in one compiled pass with the numba backend."""
    if BACKEND == "numba":
        return _vote_top_nb(np.ascontiguousarray(hist, np.float64), int(nb), int(k), float(min_value))
    vals, pi, pj = vote_peaks(hist, nb)
    order = strongest_peaks(vals, k, min_value)
    return pi[order], pj[order]


def vote_peaks(hist: np.ndarray, nb: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Local maxima of the flat vote histogram smoothed by a 3×3 mean: the bins equal to the
    maximum of their 5×5 window and above zero, as (smoothed values, rows, columns) in row-major
    order."""
    if BACKEND == "numba":
        _, _, vals, pi, pj = _vote_peaks_nb(np.ascontiguousarray(hist, np.float64), int(nb))
        return vals, pi, pj
    from scipy import ndimage

    sm = ndimage.uniform_filter(hist.reshape(nb, nb), size=3, mode="constant")
    pi, pj = np.nonzero((sm == ndimage.maximum_filter(sm, size=5, mode="constant")) & (sm > 0))
    return sm[pi, pj], pi, pj



def icp_refine(a, ta, locals_, v, w, c, gates, n_par: int, ridge: float, max_w: float):
    """The time-aware ICP loop, compiled (numba backend only): ``locals_`` = [(pb, tb), ...] the
    fixed neighbour-frame points per neighbour frame. Returns (v (3,), ω)."""
    if locals_:
        pb = np.concatenate([p for p, _ in locals_])
        tb = np.concatenate([t for _, t in locals_])
        seg = np.cumsum([0] + [p.shape[0] for p, _ in locals_]).astype(np.int64)
    else:
        pb, tb, seg = np.zeros((0, 3)), np.zeros(0), np.zeros(1, np.int64)
    vx, vy, vz, w = _icp_refine_nb(_f64(a), _f64(ta), _f64(pb), _f64(tb), seg, float(v[0]), float(v[1]),
                                   float(v[2]), float(w), float(c[0]), float(c[1]),
                                   np.ascontiguousarray(gates, np.float64), int(n_par), float(ridge),
                                   float(max_w))
    return np.array([vx, vy, vz]), float(w)

def icp_regions(a, ta, regions: "JoinedRegions", v, w, c, g: float, margin: float, cap: int, gates,
                n_par: int, ridge: float, max_w: float):
    """:func:`local_rows` of every region under the twist (v, w, c), at most ``cap`` rows each
    (evenly spaced), then :func:`icp_refine` (numba backend only): one call for the whole
    refinement. Returns (v (3,), ω)."""
    rp, rt, rl, seg = regions.joined()
    vx, vy, vz, w = _icp_regions_nb(_f64(a), _f64(ta), rp, rt, rl, seg, float(v[0]), float(v[1]),
                                    float(v[2]), float(w), float(c[0]), float(c[1]), float(g),
                                    float(margin), int(cap), np.ascontiguousarray(gates, np.float64),
                                    int(n_par), float(ridge), float(max_w))
    return np.array([vx, vy, vz]), float(w)


# ------------------------------------------------------------------------------ ground fit
@_jit
def _ground_raster_nb(p, max_range, cell):
    """Steps 1 of :func:`himo_lib.ground.height_above_ground` in two passes over the points: the
    rows within ``max_range`` (xy) with a finite z, their raster cells (i, j) from the lowest x
    and y among them, and the raster of lowest z (inf where no return), flat. The same
    arithmetic as the NumPy code (``hypot``, ``floor((x − lo) / cell)``, minima), so the same
    values."""
    n = p.shape[0]
    rows = np.empty(n, np.int64)
    m = 0
    lo0 = np.inf
    lo1 = np.inf
    for i in range(n):
        if np.hypot(p[i, 0], p[i, 1]) <= max_range and np.isfinite(p[i, 2]):
            rows[m] = i
            m += 1
            lo0 = min(lo0, p[i, 0])
            lo1 = min(lo1, p[i, 1])
    gi = np.empty(m, np.int64)
    gj = np.empty(m, np.int64)
    s0 = 0
    s1 = 0
    for k in range(m):
        r = rows[k]
        a = np.int64(np.floor((p[r, 0] - lo0) / cell))
        b = np.int64(np.floor((p[r, 1] - lo1) / cell))
        gi[k] = a
        gj[k] = b
        s0 = max(s0, a + 1)
        s1 = max(s1, b + 1)
    zmin = np.full(s0 * s1, np.inf)
    for k in range(m):
        c = gi[k] * s1 + gj[k]
        z = p[rows[k], 2]
        if z < zmin[c]:
            zmin[c] = z
    return rows[:m].copy(), gi, gj, s0, s1, zmin


@_jit
def _coarse_min_nb(z, f):
    """The minimum of every f×f block of the raster z (blocks past its edge padded with inf):
    ``np.pad(z, inf)`` then two reshaped minima, in one pass."""
    c0 = (z.shape[0] + f - 1) // f
    c1 = (z.shape[1] + f - 1) // f
    out = np.full((c0, c1), np.inf)
    for i in range(z.shape[0]):
        for j in range(z.shape[1]):
            v = z[i, j]
            if v < out[i // f, j // f]:
                out[i // f, j // f] = v
    return out


@_jit
def _ground_heights_nb(p, rows, gi, gj, surface, wide, f, step, n):
    """Steps 4–5: each raster point's height above the fine surface at its cell, or above the
    coarse one where the fine one stands more than ``step`` above it; inf for the other rows."""
    out = np.full(n, np.inf)
    for k in range(rows.shape[0]):
        fine = surface[gi[k], gj[k]]
        if f > 0:
            w = wide[gi[k] // f, gj[k] // f]
            at = w if fine - w > step else fine
        else:
            at = fine
        out[rows[k]] = p[rows[k], 2] - at
    return out


def warmup() -> float:
    """Compile (or load from the disk cache) every kernel with the argument types the estimator
    passes; returns the seconds it took. Installs and images run it once so that no request pays
    the compile (``python -m himo_lib.estimators._kernels``)."""
    import time

    t0 = time.perf_counter()
    if BACKEND != "numba":
        return 0.0
    rng = np.random.default_rng(0)
    a, b = rng.random((40, 3)), rng.random((60, 3))
    ta, tb = rng.random(40) * 0.1, rng.random(60) * 0.1 + 0.1
    gated_nn(a, b, 0.3)
    cost_term(a, np.arange(10), b, tb, np.ones(60, np.int64), np.zeros(3), 0.1, a[0], 0.3, 2.0, 0.1)
    icp_normal(a, ta, b, tb, np.zeros(3), 0.1, a[0], 1.0)
    exact_costs(a, ta, np.arange(10), [(b, tb, np.ones(60, np.int64))], np.ones((3, 4)), a[0], 0.3, 2.0, 0.1)
    icp_refine(a, ta, [(b, tb), (b[:30], tb[:30])], np.ones(3), 0.1, a[0], np.linspace(1.0, 0.3, 5), 3, 0.05, 1.2)
    icp_regions(a, ta, JoinedRegions([(b, tb, np.ones(60, np.int64))]), np.ones(3), 0.1, a[0], 0.3, 2.0, 20,
                np.linspace(1.0, 0.3, 5), 3, 0.05, 1.2)
    vote_hist(a, ta, b, tb, 50.0, 0.5, 200, np.zeros(200 * 200))
    vote_hist(a, ta, b, tb, 50.0, 0.5, 200, np.zeros(200 * 200), rows=np.arange(tb.shape[0]))
    vote_peaks(np.zeros(200 * 200), 200)
    vote_candidates(np.zeros(200 * 200), 200, 4, 0.05)
    bounds(a)
    box_crop(a, ta, np.arange(a.shape[0]), np.zeros(3), np.ones(3))
    components(np.array([0, 1, 5], np.int64), np.array([1, 2], np.int64))
    voxel_labels(a, 0.6, 2**19, np.array([[0, 0, 1], [1, 1, 1]], np.int64))
    grid = FrameGrid(rng.random((_PARALLEL_MIN + 10, 3)) * 50, 0.3)
    grid.query(a)
    grid.has_near(a)
    separation(a, ta, [(b, tb)], np.ones(3), 0.1, a[0], 0.6)
    match_candidates(b, tb, np.ones(60, np.int64), None, a[0], 0.05, 10, 100, 1.0, 50.0, 4)
    grid.query(grid.points)  # the two-thread path
    grid.has_near(grid.points)
    grid.quick_terms(a, np.ones((3, 3)), 0.1)
    balls = BallIndex(cKDTree(grid.points))
    balls.rows(grid.points[0], 5.0)
    n = grid.points.shape[0]
    balls.region_arrays(grid.points, np.zeros(n), 0.1, np.ones(n, np.int64), np.ones(n, np.int64))
    gather_region(np.arange(3), b, tb, np.ones(60, np.int64), np.zeros(60, np.int64), 1)
    extents(a)
    rows, gi, gj, s0, s1, zmin = _ground_raster_nb(a * 10.0, 150.0, 0.5)  # the ground fit's kernels
    z2 = zmin.reshape(s0, s1)
    _ground_heights_nb(a, rows, gi, gj, z2, np.ascontiguousarray(_coarse_min_nb(z2, 4)), 4, 0.8, a.shape[0])
    return time.perf_counter() - t0


if __name__ == "__main__":  # pragma: no cover - used by the Makefile and the images
    logging.basicConfig(level=logging.INFO)
    print(f"himo kernels ({BACKEND}): ready in {warmup():.1f} s")
