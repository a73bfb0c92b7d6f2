"""Step 11's static/moving vote from a sample of a large cluster's points (``separate_max_points``)."""

from __future__ import annotations

import numpy as np
import pytest

from himo_lib.estimators import build_estimator, window
from himo_lib.estimators.rigid import _vote_rows
from himo_lib.sim import simulate


def test_no_sample_up_to_the_cap_or_without_one():
    parts = np.repeat(np.arange(3), 100)
    assert _vote_rows(parts, 3, 300, 10) is None
    assert _vote_rows(parts, 3, 0, 10) is None


def test_a_large_part_is_sampled_and_a_small_one_votes_with_all_its_points():
    rng = np.random.default_rng(0)
    parts = rng.permutation(np.r_[np.zeros(20000, np.int64), np.ones(7, np.int64), np.full(300, 2)])
    rows = _vote_rows(parts, 3, 1000, 10)
    assert rows is not None and np.all(np.diff(rows) > 0)
    counts = np.bincount(parts[rows], minlength=3)
    assert counts[1] == 7  # every point of the 7-point part
    assert 900 <= counts[0] <= 1000  # every 21st of the large one
    assert counts[2] >= 10
    step = -(-parts.size // 1000)
    assert set(range(0, parts.size, step)) <= set(rows.tolist())


@pytest.mark.parametrize("scenario", ["highway", "urban"])
def test_sampled_vote_moves_the_same_points_as_the_full_vote(scenario):
    sc = simulate("av2", frames=3, seed=0, scenario=scenario)
    full = build_estimator("rigid", threads=1, separate_max_points=0)
    # half the default: the highway's 30k-point trucks vote with ~7 % of their points. (Far lower
    # caps flip near-tied parts: at 1000, one 1,500-point urban cluster goes static)
    sampled = build_estimator("rigid", threads=1, separate_max_points=2000)
    a = full.estimate(window(sc, 1))
    b = sampled.estimate(window(sc, 1))
    assert a.dynamic.sum() > 1000
    agree = np.mean(a.dynamic == b.dynamic)
    assert agree >= 0.999, agree
    same = a.dynamic & b.dynamic
    assert np.abs(a.residual_flow[same] - b.residual_flow[same]).max() < 0.05


def _car_beside_a_wall(rng):
    """The rear of a 10 m/s car (2,000 points) 0.4 m beside a static plate (3,000 points) in the
    same plane across the motion (one cluster at 0.6 m voxels, two parts at 0.3 m), and the
    neighbour sweep 0.1 s later: the car 1 m on, the plate where it was."""
    car = np.c_[rng.uniform(0, 0.05, 2000), rng.uniform(0, 1.8, 2000), rng.uniform(0, 1.5, 2000)]
    wall = np.c_[rng.uniform(0, 0.05, 3000), rng.uniform(-3, -0.4, 3000), rng.uniform(0, 1.5, 3000)]
    a = np.vstack([car, wall])
    ta = rng.uniform(0, 0.1, a.shape[0])
    nb = a.copy()
    nb[:2000, 0] += 1.0
    return a, ta, nb, ta + 0.1


@pytest.mark.parametrize("cap", [0, 500])
def test_the_car_is_kept_and_the_wall_dropped_with_or_without_a_sample(cap):
    from himo_lib.estimators.rigid import Twist, _Region

    a, ta, nb, tb = _car_beside_a_wall(np.random.default_rng(1))
    est = build_estimator("rigid", threads=1, separate_max_points=cap)
    m = Twist(np.array([10.0, 0.0, 0.0]), 0.0, a.mean(axis=0))
    keep = est._moving_part(m, a, ta, [_Region(nb, tb, np.zeros(len(nb), np.int64), None)], 0)
    assert keep is not None
    kept = np.zeros(len(a), bool)
    kept[keep] = True
    assert kept[:2000].mean() > 0.98 and kept[2000:].mean() < 0.02


def test_tracked_objects_take_the_prior_shortcut_and_move_as_with_the_search():
    """Step 12's shortcut: a cluster its frame t−1 motion explains is refined from it without the
    velocity search; the points it moves are those the full search moves."""
    sc = simulate("truck", frames=4, seed=3, scenario="highway")
    on = build_estimator("rigid", threads=1)
    off = build_estimator("rigid", threads=1, prior_shortcut_cost=0)
    for i in range(len(sc)):  # in order: frame t−1's objects are frame t's priors
        a, b = on.estimate(window(sc, i)), off.estimate(window(sc, i))
    assert on.stats.get("prior_shortcuts", 0) > 0 and "prior_shortcuts" not in off.stats
    assert a.dynamic.sum() > 1000
    assert np.mean(a.dynamic == b.dynamic) >= 0.995
    same = a.dynamic & b.dynamic
    assert np.percentile(np.linalg.norm(a.residual_flow[same] - b.residual_flow[same], axis=1), 95) < 0.05
