"""``seflowpp``'s fill of the points outside the network's range (module doc of
:mod:`himo_lib.estimators.seflowpp`): hand-built clouds with known answers, and the shipped model on
a simulated truck-rig highway frame, where the tops of tall vehicles lie above the range's z = 3 m."""

from __future__ import annotations

import numpy as np
import pytest

from himo_lib.errors import ConfigError
from himo_lib.estimators.seflowpp import check_options, fill_outside


def _wall(x0: float, x1: float, z0: float, z1: float, y: float = 5.0, step: float = 0.05) -> np.ndarray:
    xs, zs = np.meshgrid(np.arange(x0, x1, step), np.arange(z0, z1, step))
    return np.stack([xs.ravel(), np.full(xs.size, y), zs.ravel()], axis=1)


def _scene():
    """A truck side (z 0.5-4 m, 8 m long) moving 3 m per period, a static gantry 1.5 m above its top,
    and a far static wall; rows with z < 3 are 'predicted'."""
    truck = _wall(0.0, 8.0, 0.5, 4.0)
    gantry = _wall(-2.0, 10.0, 5.5, 6.0)
    far = _wall(40.0, 42.0, 3.5, 5.0)
    pts = np.concatenate([truck, gantry, far])
    kind = np.concatenate([np.zeros(len(truck)), np.ones(len(gantry)), np.full(len(far), 2)]).astype(int)
    res = np.zeros((len(pts), 3), np.float32)
    pred = np.flatnonzero(pts[:, 2] < 3.0)
    res[pred[kind[pred] == 0]] = (3.0, 0.0, 0.0)
    fill = np.flatnonzero(pts[:, 2] >= 3.0)
    return pts, res, pred, fill, kind


def test_a_tall_vehicles_top_takes_the_motion_of_the_part_below():
    pts, res, pred, fill, kind = _scene()
    out = fill_outside(pts, res, pred, fill, 0.5)
    top = fill[kind[fill] == 0]
    assert top.size > 500
    np.testing.assert_allclose(out[top], np.tile([3.0, 0.0, 0.0], (top.size, 1)))
    # the gantry is 1.5 m above the truck's top and the far wall touches nothing: both keep zero
    assert np.all(out[kind == 1] == 0) and np.all(out[kind == 2] == 0)
    # predicted rows are never changed; the input is not modified
    np.testing.assert_array_equal(out[pred], res[pred])
    assert np.all(res[fill] == 0)


def test_radius_zero_is_the_references_zero_flow_and_a_short_chain_does_not_bridge_a_gap():
    pts, res, pred, fill, kind = _scene()
    np.testing.assert_array_equal(fill_outside(pts, res, pred, fill, 0.0), res)
    # a chain of 0.04 m cannot climb a wall sampled every 0.05 m: nothing joins
    np.testing.assert_array_equal(fill_outside(pts, res, pred, fill, 0.04, cell_m=0.01), res)


def test_a_group_takes_the_median_of_the_predicted_flows_it_touches():
    pts, res, pred, fill, kind = _scene()
    res = res.copy()
    lower = pred[kind[pred] == 0]
    # the truck's predicted part: 3 m/period at the front half, 4 m at the rear, and a fifth of the
    # points that touch the top (z ≥ 2.5 m) wrong by 30 m: a mean would move by ~5 m, a median not
    res[lower[pts[lower, 0] >= 4.0]] = (4.0, 0.0, 0.0)
    touching = lower[pts[lower, 2] >= 2.5]
    res[touching[::5]] = (30.0, 0.0, 0.0)
    out = fill_outside(pts, res, pred, fill, 0.5)
    top = fill[kind[fill] == 0]
    assert np.unique(out[top], axis=0).shape[0] == 1  # one group, one flow
    assert 3.0 <= out[top[0], 0] <= 4.0


def test_the_option_is_checked():
    check_options({"fill_outside_m": 0.0})
    for bad in (-0.1, float("nan"), 6.0, "far"):
        with pytest.raises(ConfigError, match="fill_outside_m"):
            check_options({"fill_outside_m": bad})


@pytest.mark.slow
def test_shipped_model_moves_the_tops_of_tall_vehicles_on_the_truck_rig():
    pytest.importorskip("onnxruntime")
    from himo_lib.estimators import build_estimator, window
    from himo_lib.motion import residual_from_full_flow
    from himo_lib.sim import simulate

    scene = simulate("truck", frames=3, seed=0, scenario="highway")
    w = window(scene, 1)
    f = scene.frames[1]
    g = residual_from_full_flow(f, f.gt.flow, f.ego_next_T_ego).astype(np.float64)
    n = np.linalg.norm(g, axis=1)
    high = (n > 0.5) & f.gt.flow_is_valid & (f.points[:, 2] >= 3.0) & (np.linalg.norm(f.points[:, :2], axis=1) < 35)
    assert high.sum() > 1000, "the scene should hold tall movers above the network's z range"
    ref = build_estimator("seflowpp", fill_outside_m=0.0).estimate(w).residual_flow
    ours = build_estimator("seflowpp").estimate(w).residual_flow
    assert np.all(ref[high] == 0)  # the reference's behaviour: no motion outside the range
    ratio = (ours[high].astype(np.float64) * g[high]).sum(1) / n[high] ** 2
    assert np.median(ratio) > 0.6
    predicted = np.any(ref != 0, axis=1)  # (points outside the range, x/y too, are 0 in ref)
    assert predicted.sum() > 10000
    np.testing.assert_array_equal(ours[predicted], ref[predicted])  # the network's own flow is untouched
