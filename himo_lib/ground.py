"""Ground removal for inputs without a ground mask (reference-method.md §3.1 step 2).

The reference runs ``linefit`` on sensor-centred points. We use a grid fit instead, which needs no
compiled dependency (its loops run compiled when numba is there — ``himo_lib.estimators._kernels``,
the same heights as the NumPy code, its twin) and is robust to the large vehicles of highway scenes:

1. rasterise the points on an xy grid (``cell_m``), keeping each cell's lowest z;
2. a grey-scale **opening** of that raster (min filter, then max filter, window ``window_m``)
   removes everything narrower than the window that stands above its surroundings — cars and
   trucks (≤ 3 m wide), poles, rails — and keeps the smooth ground surface, slopes included;
3. cells without returns take the height of the nearest filled cell;
4. **occlusion check** (added for city scenes): where no ground is visible within the window —
   a car behind parked cars, a bus beside a building — the opening's minimum is the object itself.
   A second, coarse opening over ``wide_window_m`` (on 4×-coarser cells) sees the ground farther
   away; where the fine surface stands more than ``step_m`` above the coarse one, the coarse one
   is used. ``step_m`` (0.8 m) exceeds what a slope shifts the coarse surface (a 5 % grade moves
   it by ≤ 0.75 m at a 30 m half-window), so hills keep the fine surface;
5. a point is ground when it is less than ``height_m`` above that surface (or below it).

Tested against AV2's map-based ground labels (see ``benchmarks/`` and ``tests/test_ground.py``).
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

__all__ = ["ground_mask_grid", "height_above_ground", "ensure_ground_mask"]


def _opening(zmin: np.ndarray, k: int) -> np.ndarray:
    """Grey opening of the lowest-z raster (inf = no return), read only at cells with returns.

    At such a cell the erosion (a minimum over a window holding the cell) is finite, and so is the
    dilation of the eroded raster (a maximum over a window holding it); cells without returns may
    hold ±inf, and are never read (:func:`height_above_ground` reads the cells of its points and,
    for the coarse raster, the coarse cells holding them, which hold returns too). Filling those
    cells from the nearest surface cell (a Euclidean distance transform, 6 ms of a 20 ms fit on a
    highway frame) changed no value that is read, and is no longer done."""
    eroded = ndimage.minimum_filter(zmin, size=k, mode="nearest")
    return ndimage.maximum_filter(np.where(np.isfinite(eroded), eroded, -np.inf), size=k, mode="nearest")


def ground_mask_grid(points: np.ndarray, *, cell_m: float = 0.5, window_m: float = 10.0,
                     height_m: float = 0.2, max_range_m: float = 150.0, wide_window_m: float = 40.0,
                     step_m: float = 0.8) -> np.ndarray:
    """(N,) bool ground mask of ``points`` (N, 3) metres in a frame with z up (ego or world).

    Args:
        cell_m: grid resolution, metres.
        window_m: opening window; must exceed the width of the widest object to be removed.
        height_m: points less than this above the fitted surface are ground.
        max_range_m: points farther than this in xy are never ground (and ignored by the fit).
        wide_window_m, step_m: the occlusion check (module doc, step 4); ``wide_window_m=0`` turns
            it off.
    """
    return height_above_ground(points, cell_m=cell_m, window_m=window_m, max_range_m=max_range_m,
                               wide_window_m=wide_window_m, step_m=step_m) < height_m


def height_above_ground(points: np.ndarray, *, cell_m: float = 0.5, window_m: float = 10.0,
                        max_range_m: float = 150.0, wide_window_m: float = 40.0,
                        step_m: float = 0.8) -> np.ndarray:
    """(N,) float64 height of each point above the fitted ground surface (steps 1–4 of the module
    doc), metres; +inf for points farther than ``max_range_m`` or with a non-finite z (never
    ground). :func:`ground_mask_grid` is ``height < height_m``."""
    p = np.ascontiguousarray(points, dtype=np.float64)
    from .estimators import _kernels as _k  # (here: the estimators package imports this module)

    if _k.BACKEND == "numba" and p.shape[0]:
        return _height_compiled(_k, p, cell_m, window_m, max_range_m, wide_window_m, step_m)
    return _height_numpy(p, cell_m, window_m, max_range_m, wide_window_m, step_m)


#: coarse cells of the occlusion check: 4×4 fine cells
_COARSE = 4


def _height_compiled(_k, p, cell_m, window_m, max_range_m, wide_window_m, step_m) -> np.ndarray:
    """:func:`_height_numpy` with the rasterisation, the coarse raster and the per-point lookups
    compiled (``himo_lib.estimators._kernels``; the openings stay SciPy's): the same arithmetic,
    so the same heights (tests); 22.8 → 10.4 ms on a 118k-point highway frame (one run)."""
    rows, gi, gj, s0, s1, zmin = _k._ground_raster_nb(p, float(max_range_m), float(cell_m))
    if not rows.size:
        return np.full(p.shape[0], np.inf)
    zmin = zmin.reshape(s0, s1)
    surface = _opening(zmin, max(3, int(round(window_m / cell_m)) | 1))
    f = 0
    wide = surface[:1, :1]
    if wide_window_m > 0:
        f = _COARSE
        wide = _opening(_k._coarse_min_nb(zmin, f), max(3, int(round(wide_window_m / (f * cell_m))) | 1))
    return _k._ground_heights_nb(p, rows, gi, gj, surface, np.ascontiguousarray(wide), f, float(step_m),
                                 p.shape[0])


def _height_numpy(p, cell_m, window_m, max_range_m, wide_window_m, step_m) -> np.ndarray:
    """:func:`height_above_ground` in NumPy (the twin of the compiled path, and its test oracle)."""
    n = p.shape[0]
    out = np.full(n, np.inf)
    if n == 0:
        return out
    # the raster spans at most (2·max_range_m / cell_m + 1)² cells whatever the input's extent
    # (601² = 361k cells with the defaults): far or non-finite points never enter it
    near = (np.hypot(p[:, 0], p[:, 1]) <= max_range_m) & np.isfinite(p[:, 2])
    if not near.any():
        return out
    q = p[near]
    # per column, not along axis 0 of the (N, 2) view: the same values, a few times faster
    lo = np.array([q[:, 0].min(), q[:, 1].min()])
    ij = np.floor((q[:, :2] - lo) / cell_m).astype(np.int64)
    shape = (int(ij[:, 0].max()) + 1, int(ij[:, 1].max()) + 1)
    flat = ij[:, 0] * shape[1] + ij[:, 1]
    zmin = np.full(shape[0] * shape[1], np.inf)
    np.minimum.at(zmin, flat, q[:, 2])
    zmin = zmin.reshape(shape)
    k = max(3, int(round(window_m / cell_m)) | 1)
    surface = _opening(zmin, k)
    if wide_window_m > 0:
        f = _COARSE
        pad = (-shape[0] % f, -shape[1] % f)
        z = np.pad(zmin, ((0, pad[0]), (0, pad[1])), constant_values=np.inf)
        coarse = z.reshape(z.shape[0] // f, f, z.shape[1] // f, f).min(axis=3).min(axis=1)
        wide = _opening(coarse, max(3, int(round(wide_window_m / (f * cell_m))) | 1))
        # at the points' cells only (the raster elsewhere may hold ±inf, module doc of _opening)
        fine = surface.reshape(-1)[flat]
        wide = wide[ij[:, 0] // f, ij[:, 1] // f]
        at = np.where(fine - wide > step_m, wide, fine)
    else:
        at = surface.reshape(-1)[flat]
    out[np.nonzero(near)[0]] = q[:, 2] - at
    return out


def ensure_ground_mask(frame, **kw) -> np.ndarray:
    """The frame's own ground mask, or one fitted with :func:`ground_mask_grid`."""
    if frame.ground_mask is not None:
        return frame.ground_mask
    return ground_mask_grid(frame.points, **kw)
