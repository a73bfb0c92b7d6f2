"""The rigid estimator's compiled kernels against their NumPy/SciPy twins (himo_lib/estimators/_kernels.py).

Each numba kernel must give what the code it replaced gives: the same nearest distances and
indices as a KD-tree, the same votes, the same component numbering as SciPy, scores equal to the
last digits, and the whole estimator the same flow with either backend.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage
from scipy.spatial import cKDTree

from himo_lib.estimators import _kernels as K
from himo_lib.estimators import build_estimator, window
from himo_lib.estimators.rigid import voxel_components
from himo_lib.sim import simulate

pytestmark = pytest.mark.skipif(K.numba is None, reason="numba is not installed")


def _clouds(rng, nq, nr, ext, flat=0.3):
    q = rng.random((nq, 3)) * ext
    r = rng.random((nr, 3)) * ext
    q[:, 2] *= flat
    r[:, 2] *= flat
    return q, r


@pytest.mark.parametrize("nq,nr,ext,gate", [(300, 2000, 3.0, 0.3), (200, 50, 5.0, 1.0), (50, 1, 1.0, 0.6),
                                            (100, 3000, 40.0, 0.3)])
def test_gated_nn_equals_kdtree(nq, nr, ext, gate):
    rng = np.random.default_rng(nq + nr)
    q, r = _clouds(rng, nq, nr, ext)
    q[:5] += 1000.0  # far outside the grid: none within the gate
    d_ref, j_ref = cKDTree(r).query(q, k=1, distance_upper_bound=gate)
    with K.use_backend("numba"):
        d, j = K.gated_nn(q, r, gate)
    assert np.array_equal(np.isfinite(d), np.isfinite(d_ref))
    np.testing.assert_allclose(d[np.isfinite(d)], d_ref[np.isfinite(d_ref)], rtol=0, atol=1e-12)
    assert np.array_equal(j, j_ref)  # len(ref) where none, as SciPy reports it
    assert np.isinf(d[:5]).all() and (j[:5] == nr).all()


@pytest.mark.parametrize("cell,gate", [(0.4, 1.0), (0.4, 0.65), (0.3, 0.3), (0.25, 1.2), (0.4, 0.8)])
def test_shell_search_on_fine_cells_equals_kdtree(cell, gate):
    """The ICP's neighbour search on cells finer than its gate (:func:`_grid_nn_shells`): the
    KD-tree's nearest point within the gate, for dense surfaces, sparse points, queries on cell
    faces (a grid of the cell's multiples) and queries far outside the grid."""
    rng = np.random.default_rng(int(gate * 100 + cell * 10))
    for nq, nr, ext, flat in [(400, 3000, 4.0, 0.3), (300, 60, 6.0, 1.0), (50, 1, 1.0, 1.0), (200, 800, 20.0, 0.05)]:
        q, r = _clouds(rng, nq, nr, ext, flat)
        q[:20] = np.round(q[:20] / cell) * cell  # exactly on cell faces
        r[:20] = np.round(r[:20] / cell) * cell
        q[20:25] += 1000.0
        d_ref, j_ref = cKDTree(r).query(q, k=1, distance_upper_bound=gate)
        d, j = K._nn_cell(q, r, gate, cell)
        assert np.array_equal(np.isfinite(d), np.isfinite(d_ref)), (nq, nr)
        np.testing.assert_allclose(d[np.isfinite(d)], d_ref[np.isfinite(d_ref)], rtol=0, atol=1e-12)
        assert np.array_equal(j, j_ref), (nq, nr)
        assert np.isfinite(d_ref).any() or nr == 1


def test_boxed_distances_equal_the_grid_over_the_box_points_and_the_kdtree():
    """The exact score's sample → region distances (:func:`_nn_dist_boxed`, its own grid over the
    sample's box): bit for bit the distances of the grid built over the points inside that box,
    and the KD-tree's, for surfaces, points on the box's faces, none inside, and a box too large
    for its table (the general path)."""
    rng = np.random.default_rng(17)
    g = 0.3
    for nq, nr, ext, flat in [(80, 4000, 8.0, 0.3), (150, 300, 3.0, 1.0), (1, 50, 1.0, 1.0), (80, 5, 10.0, 1.0)]:
        q, r = _clouds(rng, nq, nr, ext, flat)
        lo, hi = q.min(axis=0) - g, q.max(axis=0) + g
        r[:4] = [lo, hi, [lo[0], hi[1], lo[2]], [hi[0], lo[1], hi[2]]]  # on the box's corners
        got = K._nn_dist_boxed(q, r, g)
        ref = K._nn(q, K._in_box_nb(r, q, g), g)[0]
        assert np.array_equal(got, ref), (nq, nr)
        d_kd = cKDTree(r).query(q, k=1, distance_upper_bound=g)[0]
        assert np.array_equal(np.isfinite(got), np.isfinite(d_kd))
        np.testing.assert_allclose(got[np.isfinite(got)], d_kd[np.isfinite(d_kd)], rtol=0, atol=1e-12)
    q = np.array([[0.0, 0.0, 0.0], [5e5, 5e5, 0.0]])  # ~10^12 cells: the general path
    r = np.array([[0.1, 0.0, 0.0], [5e5, 5e5, 0.2], [3.0, 0.0, 0.0]])
    np.testing.assert_array_equal(K._nn_dist_boxed(q, r, g), [0.1, np.sqrt(0.2 ** 2)])
    assert np.isinf(K._nn_dist_boxed(q, r[2:], g)).all() and K._nn_dist_boxed(q[:0], r, g).size == 0


@pytest.mark.parametrize("nr,ext,flat", [(600, 4.0, 0.4),     # a cluster: a table of every cell (mode 0)
                                         (2000, 25.0, 0.3),   # spread: a table of (x, y) columns (mode 1)
                                         (30000, 60.0, 0.1),  # a whole frame: columns
                                         (200, 5.0, 0.0),     # one z layer: the columns are the cells
                                         (3, 1e6, 1.0)])      # no table (mode 2)
def test_distance_only_grid_queries_equal_the_nearest_neighbour_search(nr, ext, flat):
    """:func:`_grid_dist` (nine column runs per query, read by the scores' region → cluster
    direction and the quick scores) against :func:`_grid_nn`: the same distances bit for bit,
    on every kind of grid, with queries on cell faces, beside and far outside the grid."""
    rng = np.random.default_rng(nr)
    g = 0.3
    q, r = _clouds(rng, 700, nr, ext, flat)
    q[:50] = r[rng.integers(0, nr, 50)] + rng.normal(0, 0.05, (50, 3)).clip(-0.1, 0.1)  # near points
    q[50:60] = np.round(q[50:60] / g) * g
    q[60:65] = r.min(axis=0) - [0.25, 0.0, 0.1]  # just outside the grid, within the gate
    q[65:70] += 1e7
    grid = K._grid_build(r, g)
    d_ref = np.empty(q.shape[0])
    j_ref = np.empty(q.shape[0], np.int64)
    K._grid_nn(q, r, *grid, g, g, d_ref, j_ref)
    d = np.empty(q.shape[0])
    K._grid_dist(q, r, *grid, g, d)
    assert np.array_equal(d, d_ref)
    assert np.isfinite(d).sum() >= 50 and np.isinf(d[65:70]).all()
    mode = K._grid_mode(grid[4], grid[1])
    assert mode == {600: 0, 2000: 1, 30000: 1, 200: 0, 3: 2}[nr]


def test_frame_grid_queries_equal_kdtree_on_both_paths():
    rng = np.random.default_rng(3)
    q, r = _clouds(rng, K._PARALLEL_MIN + 500, 30000, 60.0, flat=0.1)
    d_ref, j_ref = cKDTree(r).query(q, k=1, distance_upper_bound=0.3)
    for n in (700, q.shape[0]):  # one thread, and the two-thread chunked path
        with K.use_backend("numba"):
            grid = K.FrameGrid(r, 0.3)
            d, j = grid.query(q[:n])
            near = grid.has_near(q[:n])
        assert np.array_equal(j, j_ref[:n])
        np.testing.assert_allclose(np.where(np.isfinite(d), d, -1), np.where(np.isfinite(d_ref[:n]), d_ref[:n], -1),
                                   atol=1e-12)
        assert np.array_equal(near, np.isfinite(d_ref[:n]))
    with K.use_backend("numpy"):
        d2, j2 = K.FrameGrid(r, 0.3).query(q[:700])
    assert np.array_equal(j2, j_ref[:700])


@pytest.mark.parametrize("case", ["spread", "frame", "walls"])
def test_grid_build_orders_points_as_a_stable_sort_of_their_cells(case):
    """The grid's column path (a counting sort by (x, y) column, then each column by cell)
    gives the order of a stable sort by cell key, and answers like a KD-tree."""
    rng = np.random.default_rng({"spread": 1, "frame": 2, "walls": 3}[case])
    if case == "spread":  # a region's crop: few points in many cells
        ref = rng.random((400, 3)) * [8.0, 6.0, 3.0]
    elif case == "frame":
        ref = rng.random((K._COLUMNS_MIN + 3000, 3)) * [80.0, 60.0, 4.0]
    else:  # columns of more than 32 points (a wall), duplicates included
        ref = np.concatenate([rng.random((6000, 3)) * [0.2, 30.0, 6.0], rng.random((3000, 3)) * [40.0, 40.0, 0.2]])
        ref[:50] = ref[50:100]
    ref = np.round(ref, 2)  # many equal cell keys
    with K.use_backend("numba"):
        lo, dims, order, skeys, cols, sref = K._grid_build(ref, 0.3)
    ijk = np.floor((ref - lo) / 0.3).astype(np.int64)
    keys = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
    assert np.array_equal(order, np.argsort(keys, kind="stable"))
    assert np.array_equal(skeys, keys[order]) and np.array_equal(sref, ref[order])
    assert cols.shape[0] in (dims[0] * dims[1] + 1, dims.prod() + 1)  # a table, not the bare sort
    q = ref[::7] + rng.normal(scale=0.1, size=ref[::7].shape)
    d_ref, j_ref = cKDTree(ref).query(q, k=1, distance_upper_bound=0.3)
    with K.use_backend("numba"):
        d, _ = K.gated_nn(q, ref, 0.3)
    assert np.array_equal(np.isfinite(d), np.isfinite(d_ref))
    np.testing.assert_allclose(d[np.isfinite(d)], d_ref[np.isfinite(d_ref)], atol=1e-12)


def _region(rng):
    a = rng.normal(size=(300, 3)) * [2.0, 0.8, 0.5] + [10, 5, 0.5]
    ta = rng.random(300) * 0.1
    b = np.concatenate([a + [0.8, 0.1, 0.0], rng.normal(size=(400, 3)) * 3 + [12, 5, 0.5]])
    b += rng.normal(scale=0.03, size=b.shape)
    tb = rng.random(b.shape[0]) * 0.1 + 0.1
    lab = np.concatenate([np.full(300, 7), rng.integers(1, 20, 400)])
    return a, ta, b, tb, lab


@pytest.mark.parametrize("w", [0.0, 0.3])
@pytest.mark.parametrize("margin", [2.0, 0.1])
def test_cost_term_numba_equals_numpy(w, margin):
    rng = np.random.default_rng(11)
    a, ta, b, tb, lab = _region(rng)
    sub = rng.choice(a.shape[0], 150, replace=False)
    c = a.mean(axis=0)
    for v in (np.zeros(3), np.array([8.0, 1.0, 0.0]), np.array([-30.0, 4.0, 0.0])):
        ap = K._at0(a, ta, v, w, c)
        with K.use_backend("numpy"):
            ref = K.cost_term(ap, sub, b, tb, lab, v, w, c, 0.3, margin, 0.1)
        with K.use_backend("numba"):
            got = K.cost_term(ap, sub, b, tb, lab, v, w, c, 0.3, margin, 0.1)
        if ref is None:
            assert got is None
        else:
            assert got == pytest.approx(ref, abs=1e-12)
    # no region point near: None on both
    far = b + 500.0
    with K.use_backend("numba"):
        assert K.cost_term(ap, sub, far, tb, lab, v, w, c, 0.3, margin, 0.1) is None
    with K.use_backend("numpy"):
        assert K.cost_term(ap, sub, far, tb, lab, v, w, c, 0.3, margin, 0.1) is None


def test_sweep_costs_numba_equal_numpy_and_cost_term():
    rng = np.random.default_rng(5)
    a, ta, b, tb, lab = _region(rng)
    sub = rng.choice(a.shape[0], 80, replace=False)
    c = a.mean(axis=0)
    regions = [(b, tb, lab), (b[:350] + [0.3, 0.0, 0.0], tb[:350] - 0.2, lab[:350]),
               (b + 500.0, tb, lab)]  # the last one far away: no point can belong to the object
    vels = np.array([[0.0, 0.0, 0.0], [8.0, 1.0, 0.0], [-12.0, 0.5, 0.0], [3.0, -3.0, 0.0]])
    with K.use_backend("numpy"):
        ref = K.sweep_costs(a, ta, sub, regions, vels, c, 0.3, 2.0, 0.1)
    with K.use_backend("numba"):
        got = K.sweep_costs(a, ta, sub, regions, vels, c, 0.3, 2.0, 0.1)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12)
    # each entry is the mean of the per-region exact scores (1 + tie where none can belong)
    for k, v in enumerate(vels):
        ap = K._at0(a, ta, v, 0.0, c)
        terms = [K.cost_term(ap, sub, rp, rt, rl, v, 0.0, c, 0.3, 2.0, 0.1) for rp, rt, rl in regions]
        assert terms[-1] is None
        assert got[k] == pytest.approx(np.mean([1.1 if t is None else t for t in terms]), abs=1e-12)
    # the region's true shift (b = a + 0.8 m in x over ≈ 0.1 s) scores best of these
    assert int(np.argmin(got)) == 1



@pytest.mark.parametrize("w", [0.0, 0.35])
def test_exact_costs_of_twists_equal_cost_term_bit_for_bit(w):
    """The batched candidate scores of ``rigid`` equal one cost_term call per twist and region,
    averaged, on either backend (the estimator's decisions must not depend on the batching)."""
    rng = np.random.default_rng(9)
    a, ta, b, tb, lab = _region(rng)
    sub = rng.choice(a.shape[0], 150, replace=False)
    c = a.mean(axis=0)
    regions = [(b, tb, lab), (b[::2] - [0.2, 0.1, 0.0], tb[::2] - 0.2, lab[::2])]
    motions = np.array([[0.0, 0.0, 0.0, 0.0], [8.0, 1.0, 0.0, w], [-3.0, 2.0, 0.0, -w]])
    for backend in ("numba", "numpy"):
        with K.use_backend(backend):
            got = K.exact_costs(a, ta, sub, regions, motions, c, 0.3, 2.0, 0.1)
            for k, (vx, vy, vz, wk) in enumerate(motions):
                v = np.array([vx, vy, vz])
                ap = K._at0(a, ta, v, wk, c)
                terms = [K.cost_term(ap, sub, rp, rt, rl, v, wk, c, 0.3, 2.0, 0.1) for rp, rt, rl in regions]
                assert got[k] == float(np.mean([1.1 if t is None else t for t in terms])), (backend, k)
        assert K.exact_costs(a, ta, sub, [], motions, c, 0.3, 2.0, 0.1).tolist() == [1.0, 1.0, 1.0]


@pytest.mark.parametrize("w", [0.0, 0.3])
def test_compiled_icp_loop_equals_the_python_loop(w):
    """``icp_refine`` (the whole ICP, one index of the compensated cluster per iteration shared
    by every neighbour frame) against the estimator's Python loop over ``icp_normal`` with the
    NumPy twin: the same motion to rounding."""
    from himo_lib.estimators.rigid import RigidConfig, RigidFlowEstimator, Twist, _Region, _YAW_RIDGE

    rng = np.random.default_rng(11)
    a, ta, b, tb, lab = _region(rng)
    regions = [_Region(b, tb, lab, None), _Region(b[::2] - [0.7, 0.1, 0.0], tb[::2] - 0.2, lab[::2], None)]
    m0 = Twist(np.array([7.0, 0.5, 0.0]), w, a.mean(axis=0))
    est = RigidFlowEstimator(RigidConfig(threads=1))
    with K.use_backend("numpy"):
        ref = est._refine(m0, a, ta, regions, None)
    with K.use_backend("numba"):
        got = est._refine(m0, a, ta, regions, None)
        locals_ = [(r.points, r.times) for r in regions] + [(b[:0], tb[:0])]  # an empty one too
        v, wk = K.icp_refine(a, ta, locals_, m0.v, m0.w, m0.c, np.linspace(1.0, 0.3, 5), 3, _YAW_RIDGE, 1.2)
    assert np.linalg.norm(ref.v - m0.v) > 0.05  # the ICP moved the motion
    np.testing.assert_allclose(got.v, ref.v, rtol=0, atol=1e-9)
    assert abs(got.w - ref.w) < 1e-9
    assert np.isfinite(v).all() and np.isfinite(wk)


@pytest.mark.parametrize("w", [0.0, -0.4])
def test_icp_normal_numba_equals_numpy(w):
    rng = np.random.default_rng(5)
    a, ta, b, tb, _ = _region(rng)
    c = a.mean(axis=0)
    for gate in (1.0, 0.3):
        v = np.array([7.5, 0.5, 0.0])
        with K.use_backend("numpy"):
            ata_r, atb_r = K.icp_normal(a, ta, b, tb, v, w, c, gate)
        with K.use_backend("numba"):
            ata, atb = K.icp_normal(a, ta, b, tb, v, w, c, gate)
        assert ata_r[0, 0] > 0
        np.testing.assert_allclose(ata, ata_r, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(atb, atb_r, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("cell", [2.0, 0.5])
def test_ball_rows_are_the_kdtrees_rows_in_its_order(cell):
    """The clusters' regions: the same rows as SciPy's ``query_ball_point`` *in the same order*
    (the order decides which points the estimator subsamples), on radii with points exactly on
    the boundary, a centre outside the cloud, an empty answer and a NaN centre."""
    rng = np.random.default_rng(int(cell * 10))
    pts = rng.normal(size=(20000, 3)) * [30, 30, 2]
    pts[:5000] = np.round(pts[:5000], 1)  # points exactly at a radius from rounded centres
    tree = cKDTree(pts)
    with K.use_backend("numba"):
        balls = K.BallIndex(tree, cell=cell)
    checked = unsorted = 0
    for i in range(200):
        c = pts[rng.integers(pts.shape[0])] + rng.normal(size=3) * 3
        r = float(rng.uniform(0.2, 15.0))
        if i % 3 == 0:
            c, r = np.round(c, 1), float(round(r, 1))
        if i == 7:
            c = np.array([500.0, -400.0, 0.0])  # outside the cloud: nothing
        ref = np.asarray(tree.query_ball_point(c, r), np.int64)
        with K.use_backend("numba"):
            got = balls.rows(c, r)
        with K.use_backend("numpy"):
            twin = balls.rows(c, r)
        assert got.dtype == np.int64 and np.array_equal(got, ref) and np.array_equal(twin, ref)
        for backend in ("numba", "numpy"):  # positions in the tree's order, ascending
            with K.use_backend(backend):
                pos = balls.positions(c, r)
            assert np.array_equal(balls.perm[pos], ref) and (np.diff(pos) > 0).all()
            assert np.array_equal(balls.in_tree_order(pts)[pos], pts[ref])
        checked += ref.size
        unsorted += bool(ref.size > 1 and (np.diff(ref) < 0).any())
    assert checked > 10000 and unsorted > 100  # the tree's order is not ascending: it is kept
    with K.use_backend("numba"):
        assert balls.rows(np.array([np.nan, 0.0, 0.0]), 5.0).size == 0
        assert K.BallIndex(cKDTree(np.zeros((0, 3)))).rows(np.zeros(3), 5.0).size == 0


def test_gather_region_numba_equals_numpy():
    rng = np.random.default_rng(31)
    pts, times = rng.normal(size=(500, 3)), rng.random(500)
    labels, near = rng.integers(1, 9, 500), rng.integers(-1, 9, 500)
    pos = np.sort(rng.choice(500, 120, replace=False))
    for own in (None, 3):
        with K.use_backend("numpy"):
            ref = K.gather_region(pos, pts, times, labels, near, own)
        with K.use_backend("numba"):
            got = K.gather_region(pos, pts, times, labels, near, own)
        for r, g in zip(ref[:3], got[:3]):
            assert np.array_equal(r, g) and r.dtype == g.dtype
        assert (ref[3] is None and got[3] is None) if own is None else np.array_equal(ref[3], got[3])
    assert got[3].sum() > 0 and (~got[3]).sum() > 0


def test_ball_index_of_a_huge_extent_widens_its_columns():
    pts = np.array([[0.0, 0.0, 0.0], [1e7, 1e7, 0.0], [1.0, 0.5, 0.0]])
    with K.use_backend("numba"):
        balls = K.BallIndex(cKDTree(pts))
        assert balls.cell >= 1e7 / 1000  # at most ~1e6 columns, not 5e13
        assert sorted(balls.rows(np.zeros(3), 2.0).tolist()) == [0, 2]


@pytest.mark.parametrize("w", [0.0, 0.4])
def test_separation_numba_equals_numpy_bit_for_bit(w):
    rng = np.random.default_rng(5)
    a, ta, b, tb, _ = _region(rng)
    regions = [(b, tb), (b[::3] + [0.2, 0.0, 0.0], tb[::3] - 0.2), (b[:0], tb[:0])]
    v, c = np.array([6.0, 0.4, 0.0]), a.mean(axis=0)
    with K.use_backend("numpy"):
        ref = K.separation(a, ta, regions, v, w, c, 0.6)
    with K.use_backend("numba"):
        got = K.separation(a, ta, regions, v, w, c, 0.6)
        none = K.separation(a, ta, [], v, w, c, 0.6)
    assert np.isfinite(ref[0]).sum() > 50 and np.isfinite(ref[1]).sum() > 50
    assert np.isinf(ref[0]).sum() > 0  # some voters have no partner within the gate
    for r, g in zip(ref, got):
        assert np.array_equal(r, g)
    assert np.isinf(none[0]).all() and np.isinf(none[1]).all()


@pytest.mark.parametrize("margin", [2.0, 0.1])
def test_local_rows_numba_equal_numpy(margin):
    rng = np.random.default_rng(int(margin * 10))
    a, _, b, _, lab = _region(rng)
    for ap, bp in ((a, b), (a + [30.0, 0, 0], b), (a[:1], b), (a, b[:1] + 100.0)):
        with K.use_backend("numpy"):
            ref = K.local_rows(bp, lab, ap, 0.3, margin)
        with K.use_backend("numba"):
            got = K.local_rows(bp, lab, ap, 0.3, margin)
        assert got.dtype == np.int64 and np.array_equal(got, ref)
    with K.use_backend("numpy"):
        assert K.local_rows(b, lab, a, 0.3, margin).size > 300  # the object and its neighbours


def test_pairwise_sum_is_numpys():
    rng = np.random.default_rng(12)
    for n in list(range(0, 300)) + [511, 512, 513, 1025, 8191, 8193, 20000]:
        a = rng.normal(size=n) * rng.uniform(0.01, 100.0)
        assert K._pairwise_sum(a, 0, n) == np.add.reduce(a)
        if n:
            assert K._pairwise_sum(a, 0, n) / n == a.mean()


@pytest.mark.parametrize("with_votable", [False, True])
def test_match_candidates_numba_equal_numpy_bit_for_bit(with_votable):
    """The centre-matching candidates: NumPy's means (pairwise for the times, in row order for the
    points) reproduced, so the same velocities in the same order."""
    rng = np.random.default_rng(13 + with_votable)
    for it in range(20):
        n = int(rng.integers(50, 3000))
        pts = rng.normal(size=(n, 3)) * [8.0, 8.0, 1.0]
        labels = rng.integers(-2 if it % 5 == 0 else 1, 40, n)
        times = rng.uniform(0.1, 0.2, n)
        times[labels == 3] = 0.05  # a cluster fired at the cluster's own mean time: no velocity
        votable = rng.random(n) > 0.3 if with_votable else None
        ca, tca = rng.normal(size=3), 0.05
        args = (pts, times, labels, votable, ca, tca, 10.0, 4.0 * 60, 1.0, 50.0, 4)
        with K.use_backend("numpy"):
            ref = K.match_candidates(*args)
        with K.use_backend("numba"):
            got = K.match_candidates(*args)
        assert len(got) == len(ref)
        for x, y in zip(got, ref):
            assert np.array_equal(x, y)
        if it == 0:
            assert len(ref) == 4
    with K.use_backend("numba"):
        none = np.zeros(5, bool)
        assert K.match_candidates(pts[:5], times[:5], labels[:5], none, ca, tca, 1, 9, 1.0, 50.0, 4) == []


def test_quick_terms_numba_equal_numpy():
    rng = np.random.default_rng(14)
    q, r = _clouds(rng, 150, 30000, 40.0, flat=0.1)
    shifts = np.r_[np.zeros((1, 3)), rng.normal(size=(9, 3)) * 0.4, [[500.0, 0.0, 0.0]]]
    with K.use_backend("numba"):
        got = K.FrameGrid(r, 0.3).quick_terms(q, shifts, 0.1)
    with K.use_backend("numpy"):
        ref = K.FrameGrid(r, 0.3).quick_terms(q, shifts, 0.1)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12)
    assert got[-1] == 1.1  # nothing within the gate: every point out, mean distance = the gate
    assert 0.0 < got.min() < 1.0


def test_vote_histogram_numba_equals_numpy():
    rng = np.random.default_rng(2)
    a, ta, b, tb, _ = _region(rng)
    tb[:20] = ta[:20]  # pairs fired at the same time vote for nothing
    hists = {}
    for name in ("numpy", "numba"):
        h = np.zeros(200 * 200)
        with K.use_backend(name):
            K.vote_hist(a[:48], ta[:48], b, tb, 50.0, 0.5, 200, h)
        hists[name] = h
    assert hists["numpy"].sum() > 1000
    assert np.array_equal(hists["numpy"], hists["numba"])


def test_vote_pairs_at_the_speed_limit_vote_as_in_numpy():
    """The compiled vote leaves pairs clearly beyond vmax before dividing: pairs within a few
    roundings of ±vmax on either axis (and far beyond it) must vote exactly as NumPy's."""
    vmax, b, nb = 50.0, 0.5, 200
    rng = np.random.default_rng(9)
    a = rng.normal(size=(6, 3))
    ta = rng.uniform(0.0, 0.1, 6)
    dt = np.r_[0.1, -0.1, 0.0137, -0.09, 0.2]
    f = np.r_[1 - 1e-15, 1 - 3e-16, 1.0, 1 + 2e-16, 1 + 1e-15, 1 + 1e-10, 1 + 1e-9, 1 + 2e-9, 1.5, 0.999, 0.0]
    pts, t = [], []
    for i in range(a.shape[0]):
        for d in dt:
            for fx in f:
                for fy in (0.0, 0.5, -fx):
                    for sx in (1.0, -1.0):
                        pts.append(a[i] + [sx * vmax * abs(d) * fx, vmax * abs(d) * fy, 0.0])
                        t.append(ta[i] + d)
    pts, t = np.array(pts), np.array(t)
    hists = {}
    for name in ("numpy", "numba"):
        h = np.zeros(nb * nb)
        with K.use_backend(name):
            K.vote_hist(a, ta, pts, t, vmax, b, nb, h)
            h2 = np.zeros(nb * nb)
            K.vote_hist(a, ta, pts, t, vmax, b, nb, h2, rows=np.arange(pts.shape[0])[::-1].copy())
        assert np.array_equal(h, h2), name
        hists[name] = h
    assert hists["numpy"].sum() > 100
    assert np.array_equal(hists["numpy"], hists["numba"])


def test_vote_histogram_of_some_rows_equals_the_histogram_of_their_copies():
    """``rows=``: the votes of pts[rows] read in place, on both backends, rows in any order."""
    rng = np.random.default_rng(5)
    a, ta, b, tb, _ = _region(rng)
    rows = rng.permutation(b.shape[0])[: b.shape[0] // 2]
    ref = np.zeros(200 * 200)
    with K.use_backend("numpy"):
        K.vote_hist(a[:48], ta[:48], b[rows], tb[rows], 50.0, 0.5, 200, ref)
    for name in ("numpy", "numba"):
        h = np.zeros(200 * 200)
        with K.use_backend(name):
            K.vote_hist(a[:48], ta[:48], b, tb, 50.0, 0.5, 200, h, rows=rows)
        assert np.array_equal(h, ref), name
    everything = np.zeros(200 * 200)
    K.vote_hist(a[:48], ta[:48], b, tb, 50.0, 0.5, 200, everything)
    assert 1000 < ref.sum() < everything.sum()


@pytest.mark.parametrize("voxel", [0.6, 0.3, 0.15])
def test_voxel_components_numba_equals_scipy(voxel):
    """Both compiled paths: a table of every cell of the box (0.6 m: ~1,700 cells for 1,600 points)
    and the sorted keys (0.15 m: ~100k cells)."""
    rng = np.random.default_rng(int(voxel * 100))
    pts = np.concatenate([rng.normal(size=(400, 3)) * 0.5 + o for o in ([0, 0, 0], [3, 0, 0], [3.5, 0.4, 0], [0, 9, 1])])
    with K.use_backend("numpy"):
        ref = voxel_components(pts, voxel)
    with K.use_backend("numba"):
        got = voxel_components(pts, voxel)
    assert ref.max() >= 2
    assert np.array_equal(got, ref)  # the same components, numbered the same way


def test_voxel_components_of_a_whole_frame_numba_equal_scipy():
    """A frame's ~90k points in ~8k voxels (the compiled path's hash of distinct keys)."""
    from himo_lib.sim import simulate

    f = simulate(rig="av2", frames=1, seed=2, scenario="urban").frames[0]
    pts = f.points[~f.ground_mask].astype(np.float64)
    with K.use_backend("numpy"):
        ref = voxel_components(pts, 0.6)
    with K.use_backend("numba"):
        got = voxel_components(pts, 0.6)
    assert ref.max() > 100 and np.array_equal(got, ref)


def test_voxel_components_numba_equal_scipy_on_far_and_clipped_points():
    """The compiled keys (floor, clip at ±2**19 voxels, padding) on a cloud with a point 3 km up,
    one beyond the clip, duplicates and negative coordinates: the SciPy path's labels exactly."""
    rng = np.random.default_rng(21)
    pts = np.concatenate([rng.normal(size=(300, 3)) * 0.4 + [-20.0, -7.0, 0.0], rng.normal(size=(300, 3)) * 0.4,
                          [[0.0, 0.0, 3000.0], [1e9, -1e9, 0.0], [0.1, 0.1, 0.1], [0.1, 0.1, 0.1]]])
    with K.use_backend("numpy"):
        ref = voxel_components(pts, 0.6)
    with K.use_backend("numba"):
        got = voxel_components(pts, 0.6)
    assert ref.max() >= 4 and np.array_equal(got, ref)


def test_rigid_estimator_same_flow_with_either_backend(tmp_path):
    """The estimator end to end: the kernels are drop-in (same decisions, same flow)."""
    scene = simulate(rig="av2", frames=3, seed=4, scenario="urban")
    flows = {}
    for name in ("numpy", "numba"):
        with K.use_backend(name):
            est = build_estimator("rigid")
            flows[name] = [est.estimate(window(scene, i)).residual_flow for i in range(len(scene))]
    moving = sum(int((np.abs(f).sum(axis=1) > 0).sum()) for f in flows["numpy"])
    assert moving > 1000  # the scene has movers and the estimator found them
    for f_np, f_nb in zip(flows["numpy"], flows["numba"]):
        np.testing.assert_allclose(f_nb, f_np, atol=1e-4)


def test_backend_names_are_checked():
    with pytest.raises(ValueError, match="numba' or 'numpy"):
        with K.use_backend("cuda"):
            pass


def test_vote_peaks_are_scipys_bits():
    """The 3×3 mean and 5×5 maxima equal scipy.ndimage's exactly (same running sum), so the
    estimator picks the same candidates (ties included)."""
    rng = np.random.default_rng(1)
    for it in range(60):
        h = np.zeros(200 * 200)
        k = int(rng.integers(1, 4000))
        cells = rng.integers(0, 40000, k) if it % 2 else rng.integers(0, 200, k) * 200 + rng.integers(90, 110, k)
        np.add.at(h, cells, 1.0)
        with K.use_backend("numpy"):
            v1, i1, j1 = K.vote_peaks(h, 200)
        with K.use_backend("numba"):
            v2, i2, j2 = K.vote_peaks(h, 200)
        assert v1.size
        assert np.array_equal(v1, v2) and np.array_equal(i1, i2) and np.array_equal(j1, j2)
        sm, peaks, _, _, _ = K._vote_peaks_nb(h, 200)  # and the smoothed histogram itself
        assert np.array_equal(sm, ndimage.uniform_filter(h.reshape(200, 200), size=3, mode="constant"))



def test_box_crop_numba_equals_numpy():
    rng = np.random.default_rng(9)
    p = rng.normal(size=(3000, 3)) * 5
    p[:10] = [[1.0, -1.0, 0.5]] * 10  # points on the box's faces are inside
    t, lab = rng.random(3000), rng.integers(0, 50, 3000)
    lo, hi = np.array([-2.0, -1.0, -3.0]), np.array([1.0, 4.0, 0.5])
    outs = {}
    for name in ("numba", "numpy"):
        with K.use_backend(name):
            outs[name] = K.box_crop(p, t, lab, lo, hi)
    for x, y in zip(outs["numba"], outs["numpy"]):
        assert x.dtype == y.dtype and np.array_equal(x, y)
    assert 10 < len(outs["numba"][0]) < 3000


def test_bounds_are_numpys_min_and_max():
    rng = np.random.default_rng(8)
    for a in (rng.normal(size=(600, 3)) * 30, rng.normal(size=(1, 3)), np.r_[[[1.0, -2.0, 3.0]] * 5]):
        for name in ("numba", "numpy"):
            with K.use_backend(name):
                lo, hi = K.bounds(a)
            assert np.array_equal(lo, a.min(axis=0)) and np.array_equal(hi, a.max(axis=0)), name


@pytest.mark.parametrize("k", [1, 4, 9])
def test_vote_candidates_are_the_strongest_listed_maxima_on_either_backend(k):
    """``vote_candidates`` (one compiled pass) picks what ``strongest_peaks`` picks from
    ``vote_peaks``' whole list: the k largest maxima above the cut, largest first, ties in
    row-major order — on sparse, dense and tied histograms (equal vote counts in separate bins)."""
    rng = np.random.default_rng(k)
    for it in range(40):
        h = np.zeros(200 * 200)
        n = int(rng.integers(1, 3000))
        cells = rng.integers(0, 40000, n) if it % 2 else rng.integers(0, 200, n) * 200 + rng.integers(90, 110, n)
        np.add.at(h, cells, 1.0)
        if it % 5 == 0:  # ten isolated bins with one vote each: ten equal maxima
            h[:] = 0.0
            h[rng.choice(np.arange(0, 40000, 7), 10, replace=False)] = 1.0
        vals, pi, pj = K.vote_peaks(h, 200)
        want = K.strongest_peaks(vals, k, 0.05)
        for name in ("numba", "numpy"):
            with K.use_backend(name):
                gi, gj = K.vote_candidates(h, 200, k, 0.05)
            assert np.array_equal(gi, pi[want]) and np.array_equal(gj, pj[want]), (name, it)
        assert want.size == min(k, int((vals > 0.05).sum()))
    assert K.vote_candidates(np.zeros(200 * 200), 200, 4, 0.05)[0].size == 0
    assert K.vote_candidates(np.ones(200 * 200), 200, 0, 0.05)[0].size == 0


@pytest.mark.skipif(not hasattr(__import__("os"), "fork"), reason="needs os.fork")
def test_whole_frame_queries_work_in_a_forked_child():
    """The two-thread path after a fork (Celery prefork children): the pool the parent made is
    not inherited, so the child's query runs instead of waiting forever."""
    import os

    rng = np.random.default_rng(4)
    pts = rng.random((K._PARALLEL_MIN + 100, 3)) * 50
    with K.use_backend("numba"):
        grid = K.FrameGrid(pts, 0.3)
        ref = grid.has_near(pts).sum()  # creates the pool in the parent
        r, w = os.pipe()
        pid = os.fork()
        if pid == 0:  # child: answer through the pipe, then leave without running pytest's exit
            try:
                os.write(w, str(int(K.FrameGrid(pts, 0.3).has_near(pts).sum())).encode())
            except BaseException as exc:  # noqa: BLE001 - reported to the parent, which fails on it
                os.write(w, f"ERR {exc!r}"[:4000].encode())
            finally:
                os._exit(0)
        os.close(w)
        import select

        ready, _, _ = select.select([r], [], [], 120)
        if not ready:
            os.kill(pid, 9)
            os.waitpid(pid, 0)
        assert ready, "the forked child's whole-frame query hung"
        answer = os.read(r, 4096).decode()
        os.waitpid(pid, 0)
        assert answer and not answer.startswith("ERR"), f"the forked child failed: {answer!r}"
        got = int(answer)
    assert got == ref == pts.shape[0]


def test_rigid_estimator_same_result_on_any_thread_count():
    """Clusters estimated on several threads: the same flow, the same objects in the same order
    (they are the next frame's priors), bit for bit, as on the calling thread alone."""
    from himo_lib.pipeline import estimate_flows

    scene = simulate(rig="av2", frames=4, seed=2, scenario="urban")
    runs = {}
    for threads in (1, 2, 3):
        est = build_estimator("rigid", threads=threads)
        runs[threads] = (est, [ff.estimate for ff in estimate_flows(scene, est)])
    est1, ref = runs[1]
    assert est1.stats["moving"] >= 4 and sum(int(e.dynamic.sum()) for e in ref) > 1000
    for threads in (2, 3):
        est, got = runs[threads]
        assert est.stats == est1.stats
        for a, b in zip(ref, got):
            assert np.array_equal(a.residual_flow, b.residual_flow)
            assert np.array_equal(a.motion.cluster, b.motion.cluster)
            assert np.array_equal(a.motion.transforms, b.motion.transforms)


def test_one_thread_rigid_never_uses_the_kernel_pool(monkeypatch):
    """``threads=1`` means one core: the whole-frame neighbour queries of a one-thread estimator
    run on the calling thread (a Celery worker per core must not take two), with the same answer."""
    scene = simulate(rig="av2", frames=3, seed=1)
    ref = build_estimator("rigid", threads=2).estimate(window(scene, 1))

    def no_pool():
        raise AssertionError("a threads=1 estimator submitted work to the kernel pool")

    monkeypatch.setattr(K, "_pool", no_pool)
    got = build_estimator("rigid", threads=1).estimate(window(scene, 1))
    assert np.array_equal(ref.residual_flow, got.residual_flow)
    pts = np.random.default_rng(0).random((K._PARALLEL_MIN + 10, 3)) * 50
    g1 = K.FrameGrid(pts, 0.5, threads=1)
    d1, j1 = g1.query(pts + 0.01)
    monkeypatch.undo()
    d2, j2 = K.FrameGrid(pts, 0.5, threads=2).query(pts + 0.01)
    assert np.array_equal(j1, j2) and np.array_equal(d1, d2)


@pytest.mark.skipif(not hasattr(__import__("os"), "fork"), reason="needs os.fork")
def test_cluster_pool_works_in_a_forked_child():
    """The cluster threads after a fork (Celery prefork children): a new pool, not the parent's
    (whose threads do not exist in the child)."""
    import os
    import select

    from himo_lib.estimators import rigid

    assert rigid._cluster_pool(2).submit(int, "7").result(timeout=60) == 7  # the parent's pool
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:
        try:
            os.write(w, str(rigid._cluster_pool(2).submit(int, "7").result()).encode())
        except BaseException as exc:  # noqa: BLE001 - reported to the parent, which fails on it
            os.write(w, f"ERR {exc!r}"[:4000].encode())
        finally:
            os._exit(0)
    os.close(w)
    ready, _, _ = select.select([r], [], [], 120)
    if not ready:
        os.kill(pid, 9)
    os.waitpid(pid, 0)
    assert ready, "the forked child's cluster pool hung"
    answer = os.read(r, 4096)
    assert answer == b"7", f"the forked child failed: {answer!r}"


def test_rigid_reuses_each_frame_pairs_partner_query_across_windows(monkeypatch):
    """Window t asks for (t → t+1) and (t+1 → t) partners, window t+1 for the same two pairs:
    a scene in order makes two whole-frame partner queries per frame (the first window two
    more), and the flow equals an estimator that recomputes every one."""
    from himo_lib.estimators import rigid as R

    scene = simulate(rig="av2", frames=5, seed=2, scenario="urban")
    calls = []
    real = K.FrameGrid.any_within

    def counting(self, q):
        calls.append(q.shape[0])
        return real(self, q)

    monkeypatch.setattr(K.FrameGrid, "any_within", counting)
    est = build_estimator("rigid", threads=1)
    flows = [est.estimate(window(scene, i)).residual_flow for i in range(len(scene))]
    whole = [n for n in calls if n > 20000]  # whole frames, not a cluster's points
    # windows: 0 (next only: 2 queries), 1..3 (prev and next: 2 new each), 4 (prev only: 0 new)
    assert len(whole) == 2 + 2 * 3
    monkeypatch.setattr(R.RigidFlowEstimator, "_PARTNERS_KEPT", 0)
    calls.clear()
    fresh = build_estimator("rigid", threads=1)
    again = [fresh.estimate(window(scene, i)).residual_flow for i in range(len(scene))]
    assert len([n for n in calls if n > 20000]) == 2 + 4 * 3 + 2  # every window its own
    for a, b in zip(flows, again):
        assert np.array_equal(a, b)


def test_rigid_reuses_partner_queries_of_an_hdf5_scene(monkeypatch, tmp_path):
    """Read back from HDF5, window t's ``next_T_cur`` (the stored ego motion) and window t+1's
    ``cur_T_prev`` (from the poses) differ by ~3e-8: the same motion, so the queries are still
    made once per pair, and the result is that of recomputing each to all but a few points."""
    from himo_lib.estimators import rigid as R
    from himo_lib.io.h5 import read_scene, write_scene

    scene = read_scene(write_scene(simulate(rig="truck", frames=4, seed=3, scenario="urban"), tmp_path / "s.h5"))
    w1, w2 = window(scene, 1), window(scene, 2)
    assert not np.array_equal(w1.next_T_cur, w2.cur_T_prev)
    assert np.allclose(w1.next_T_cur, w2.cur_T_prev, rtol=0, atol=1e-6)
    calls = []
    real = K.FrameGrid.any_within

    def counting(self, q):
        calls.append(q.shape[0])
        return real(self, q)

    monkeypatch.setattr(K.FrameGrid, "any_within", counting)
    est = build_estimator("rigid", threads=1)
    reused = [est.estimate(window(scene, i)) for i in range(len(scene))]
    assert len([n for n in calls if n > 20000]) == 2 + 2 * 2
    monkeypatch.setattr(R.RigidFlowEstimator, "_PARTNERS_KEPT", 0)
    fresh = build_estimator("rigid", threads=1)
    again = [fresh.estimate(window(scene, i)) for i in range(len(scene))]
    for a, b in zip(reused, again):
        assert a.dynamic.sum() > 100
        assert (a.dynamic == b.dynamic).mean() > 0.999


@pytest.mark.parametrize("w,cap", [(0.0, 600), (0.3, 120), (-0.2, 2)])
def test_icp_from_joined_regions_equals_local_rows_then_the_icp(w, cap):
    """``icp_regions`` (local rows under the starting motion, at most ``cap`` per region evenly
    spaced, then the ICP, in one call) against the steps it replaced: ``local_rows`` on both
    compensated, ``np.linspace`` rows, ``icp_refine``: the same bits. Regions larger than the cap,
    empty, and with no row near the object are all in it."""
    from himo_lib.estimators.rigid import _YAW_RIDGE

    rng = np.random.default_rng(int(cap))
    a, ta, b, tb, lab = _region(rng)
    v0, c = np.array([7.0, 0.5, 0.0]), a.mean(axis=0)
    regions = [(b, tb, lab), (b[:0], tb[:0], lab[:0]), (b + 300.0, tb, lab),
               (b[::2] - [0.7, 0.1, 0.0], tb[::2] - 0.2, lab[::2])]
    gates = np.linspace(1.0, 0.3, 5)
    with K.use_backend("numba"):
        ap = K._at0(a, ta, v0, w, c)
        locals_ = []
        for rp, rt, rl in regions:
            loc = K.local_rows(K._at0(rp, rt, v0, w, c), rl, ap, 0.3, 2.0) if rp.shape[0] else np.zeros(0, np.int64)
            if loc.size > cap:
                loc = loc[np.linspace(0, loc.size - 1, cap).astype(np.int64)]
            if loc.size:
                locals_.append((rp[loc], rt[loc]))
        assert sum(p.shape[0] for p, _ in locals_) > 0
        ref = K.icp_refine(a, ta, locals_, v0, w, c, gates, 3, _YAW_RIDGE, 1.2)
        got = K.icp_regions(a, ta, K.JoinedRegions(regions), v0, w, c, 0.3, 2.0, cap, gates, 3, _YAW_RIDGE, 1.2)
    assert np.array_equal(got[0], ref[0]) and got[1] == ref[1]
    assert np.linalg.norm(got[0] - v0) > 0.05  # the ICP moved the motion


def test_joined_regions_score_and_separate_as_the_lists():
    """A cluster's regions joined once (:class:`JoinedRegions`) give the scores and the
    static/moving separation of the plain lists, bit for bit, whatever the calls before."""
    rng = np.random.default_rng(3)
    a, ta, b, tb, lab = _region(rng)
    sub = rng.choice(a.shape[0], 150, replace=False)
    regions = [(b, tb, lab), (b[::3] + [0.2, 0.0, 0.0], tb[::3] - 0.2, lab[::3])]
    joined = K.JoinedRegions(regions)
    motions = np.array([[0.0, 0.0, 0.0, 0.0], [8.0, 1.0, 0.0, 0.2]])
    c, v = a.mean(axis=0), np.array([6.0, 0.4, 0.0])
    with K.use_backend("numba"):
        for _ in range(2):  # the second call reads the joined arrays kept by the first
            assert np.array_equal(K.exact_costs(a, ta, sub, joined, motions, c, 0.3, 2.0, 0.1),
                                  K.exact_costs(a, ta, sub, regions, motions, c, 0.3, 2.0, 0.1))
        got = K.separation(a, ta, joined, v, 0.1, c, 0.6)
        ref = K.separation(a, ta, [(p, t) for p, t, _ in regions], v, 0.1, c, 0.6)
    with K.use_backend("numpy"):
        twin = K.separation(a, ta, joined, v, 0.1, c, 0.6)
    for g, r, t in zip(got, ref, twin):
        assert np.array_equal(g, r) and np.array_equal(g, t)


def test_cost_term_sample_search_keeps_every_point_within_the_gate():
    """The exact score's cluster → region distances search only the kept region points inside
    the sample's box grown by the gate: a region point just inside that box (and the object's
    cluster reaching 2 m beyond it) must still be found, as by the KD-tree twin."""
    rng = np.random.default_rng(17)
    a = rng.random((60, 3)) * [4.0, 1.8, 1.4]
    ta = np.zeros(60)
    sub = np.arange(60)
    # region: the object shifted by just under the gate along x, and its own cluster's points up
    # to the 2 m margin around it (kept, but too far to be anyone's nearest)
    b = np.concatenate([a + [0.299, 0.0, 0.0], a + [1.9, 0.0, 0.0]])
    tb = np.zeros(b.shape[0])
    lab = np.full(b.shape[0], 3)
    with K.use_backend("numpy"):
        ref = K.cost_term(a, sub, b, tb, lab, np.zeros(3), 0.0, a.mean(axis=0), 0.3, 2.0, 0.1)
    with K.use_backend("numba"):
        got = K.cost_term(a, sub, b, tb, lab, np.zeros(3), 0.0, a.mean(axis=0), 0.3, 2.0, 0.1)
    assert ref is not None and got == pytest.approx(ref, abs=1e-12)
    d_ab, _ = cKDTree(b).query(a, distance_upper_bound=0.3)
    assert np.isfinite(d_ab).all()  # every cluster point has its partner 0.299 m away


def test_extents_equal_the_eigh_twin():
    """The road-user size test's extents (closed-form principal axes) against NumPy's
    ``eigh`` twin, on clusters elongated at any heading, round, tiny and degenerate."""
    rng = np.random.default_rng(2)
    clouds = []
    for k in range(40):
        th = rng.uniform(-np.pi, np.pi)
        rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
        p = rng.normal(size=(int(rng.integers(2, 500)), 3)) * [rng.uniform(0.1, 10), rng.uniform(0.05, 2), 0.5]
        p[:, :2] = p[:, :2] @ rot.T + rng.uniform(-60, 60, 2)
        clouds.append(p)
    clouds += [np.array([[1.0, 2.0, 0.0]] * 3), np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 1.0]]),
               np.array([[0.0, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 1.0, 4.0]])]
    for p in clouds:
        with K.use_backend("numpy"):
            ref = K.extents(p)
        with K.use_backend("numba"):
            got = K.extents(p)
        np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-9)
    # the major extent is along the elongation: a 20 m × 1 m strip at 30°
    s = np.c_[np.linspace(-10, 10, 200), np.tile([-0.5, 0.5], 100)]
    th = np.pi / 6
    s = s @ np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]]).T
    major, minor, _ = K.extents(np.c_[s, np.zeros(200)])
    assert major == pytest.approx(20.0, abs=0.01) and minor == pytest.approx(1.0, abs=0.03)


def test_region_arrays_in_tree_order_numba_equal_numpy():
    rng = np.random.default_rng(8)
    pts = rng.random((500, 3)) * 30
    times, labels, near = rng.random(500) * 0.1, rng.integers(0, 9, 500), rng.integers(-1, 9, 500)
    balls = K.BallIndex(cKDTree(pts))
    with K.use_backend("numpy"):
        ref = balls.region_arrays(pts, times, 0.1, labels, near)
    with K.use_backend("numba"):
        got = balls.region_arrays(pts, times, 0.1, labels, near)
    for r, g in zip(ref, got):
        assert np.array_equal(r, g)
    assert np.array_equal(got[0], pts[cKDTree(pts).indices])


def test_search_profile_benchmark_splits_kernels_from_the_interpreter():
    """``benchmarks/search_profile.py`` (issue 13's profile): a table per method whose kernel
    and interpreter parts add up to its total, the search's row first among the per-cluster ones."""
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    out = subprocess.run([sys.executable, str(root / "benchmarks" / "search_profile.py"), "--scenario", "highway",
                          "--rig", "av2", "--frames", "3"], capture_output=True, text=True, timeout=600, cwd=root)
    assert out.returncode == 0, out.stderr[-3000:]
    rows = {}
    for line in out.stdout.splitlines():
        cells = [c.strip() for c in line.strip("|").split("|")]
        if len(cells) == 5 and cells[0].startswith("`_"):
            rows[cells[0].strip("`")] = [float(c) for c in cells[1:]]
    assert {"_cluster_velocity", "_accept", "_refine", "_costs", "_vote", "_regions", "_data"} <= set(rows)
    for name, (total, kernels, interp, calls) in rows.items():
        assert kernels >= 0 and interp >= -0.05 and abs(kernels + interp - total) <= 0.15, name
    assert rows["_cluster_velocity"][0] >= rows["_accept"][0] >= rows["_refine"][0] > 0
    assert rows["_refine"][1] > 0.5 * rows["_refine"][0]  # the ICP is compiled: mostly kernel time
    kernels = {}
    for line in out.stdout.splitlines():  # the per-kernel table: ms/frame, calls/frame, µs/call
        cells = [c.strip() for c in line.strip("|").split("|")]
        if len(cells) == 4 and cells[0].startswith("`_"):
            kernels[cells[0].strip("`")] = [float(c) for c in cells[1:]]
    assert "_icp_regions_nb" in kernels and "_exact_costs_nb" in kernels, sorted(kernels)
    for name, (ms, calls, us) in kernels.items():
        assert ms >= 0 and calls >= 0, name
        if calls >= 5 and ms > 0:  # µs/call is printed from unrounded figures: allow the rounding
            # of ms/frame (to 0.1) and calls/frame (to 1) it is recomputed from here
            assert abs(us - 1e3 * ms / calls) <= us * (0.5 / calls + 0.05 / ms) * 1.2 + 2, name
    assert sum(ms for ms, _, _ in kernels.values()) <= sum(r[1] for n, r in rows.items()
                                                           if n in ("_cluster_velocity", "_data", "_partners",
                                                                    "_neighbour", "_resplit", "_moving_part")) + 1.0
    outcomes = {}  # how the searches ended: searches/frame, ms/frame, ms/search, share
    for line in out.stdout.splitlines():
        cells = [c.strip() for c in line.strip("|").split("|")]
        if len(cells) == 5 and cells[0].startswith(("moving", "static")):
            outcomes[cells[0]] = [float(c.rstrip(" %")) for c in cells[1:]]
    assert any(k.startswith("moving") for k in outcomes) and any(k.startswith("static") for k in outcomes), outcomes
    assert abs(sum(r[3] for r in outcomes.values()) - 100) <= 3
    for kind, (per_frame, ms, per_search, _) in outcomes.items():
        assert per_frame > 0 and ms >= 0, kind
        assert abs(per_search * per_frame - ms) <= 0.05 * ms + 0.2, kind
    # the searches' time is the search method's (both timers wrap the same calls)
    assert abs(sum(r[1] for r in outcomes.values()) - rows["_cluster_velocity"][0]) <= 0.1 * rows["_cluster_velocity"][0] + 1


def test_ab_benchmark_compares_a_commit_with_the_working_tree():
    """``benchmarks/ab_estimator.py``: HEAD's estimator against the working tree's in one process
    (the NumPy twin, one short scene); the same flow exactly when the tree's himo_lib is HEAD's."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    if subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True).returncode:
        pytest.skip("not a git checkout: the benchmark extracts a commit with git archive")
    env = dict(os.environ, HIMO_KERNELS="numpy")
    out = subprocess.run([sys.executable, str(root / "benchmarks" / "ab_estimator.py"), "--base", "HEAD", "--reps", "1",
                          "--frames", "2", "--scenes", "highway av2"], capture_output=True, text=True, timeout=600,
                         cwd=root, env=env)
    assert out.returncode == 0, out.stderr[-3000:]
    rows = [[c.strip() for c in line.strip("|").split("|")] for line in out.stdout.splitlines()
            if line.startswith("| sim")]
    assert len(rows) == 1 and rows[0][0] == "sim highway av2", out.stdout
    base, new, ratio = (float(x) for x in rows[0][1:4])
    assert base > 0 and new > 0 and ratio > 0
    clean = subprocess.run(["git", "-C", str(root), "diff", "--quiet", "HEAD", "--", "himo_lib"]).returncode == 0
    assert rows[0][4] == ("yes" if clean else rows[0][4]) and rows[0][4] in ("yes", "no")


def test_ball_index_is_safe_to_share_between_cluster_threads():
    """Clusters run on several threads and share their neighbour frames' ball indexes, whose
    lookup tables are made lazily by the first query: a table must be whole before another thread
    can see it (a rank table published before it was filled gave garbage rows: CI, 2026-12-24)."""
    import sys
    import threading

    rng = np.random.default_rng(12)
    pts = rng.random((60000, 3)) * [80.0, 80.0, 3.0]
    centres = pts[rng.choice(pts.shape[0], 16, replace=False)]
    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)  # switch threads as often as the interpreter can
    try:
        for backend in ("numpy", "numba"):
            with K.use_backend(backend):
                ref = [K.BallIndex(cKDTree(pts)).positions(c, 3.0) for c in centres]
                for _ in range(12):
                    balls = K.BallIndex(cKDTree(pts))
                    got: dict[int, np.ndarray] = {}
                    errors: list[BaseException] = []
                    start = threading.Barrier(len(centres))

                    def query(i):
                        try:
                            start.wait(timeout=60)
                            got[i] = balls.positions(centres[i], 3.0)
                        except BaseException as exc:  # noqa: BLE001 - reported below
                            errors.append(exc)

                    threads = [threading.Thread(target=query, args=(i,)) for i in range(len(centres))]
                    for t in threads:
                        t.start()
                    for t in threads:
                        t.join(timeout=120)
                    assert not errors, (backend, errors[:1])
                    for i, r in enumerate(ref):
                        assert np.array_equal(got[i], r), (backend, i)
    finally:
        sys.setswitchinterval(old)
