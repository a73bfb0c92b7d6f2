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


def test_tracked_objects_skip_the_separation_at_most_n_minus_1_frames_in_a_row(monkeypatch):
    """``tracked_separation_every``: a cluster claiming a frame t−1 object whose separation found
    nothing, of about its size, skips step 11 — at most n − 1 frames in a row per track; 0 and 1
    never skip; the points moved are those of the run that always separates."""
    from himo_lib.estimators import rigid as R

    sc = simulate("truck", frames=6, seed=3, scenario="highway")
    runs = {}
    for every in (0, 1, 2, 3):
        est = build_estimator("rigid", threads=1, tracked_separation_every=every)
        calls = []
        real = R.RigidFlowEstimator._moving_part
        monkeypatch.setattr(R.RigidFlowEstimator, "_moving_part",
                            lambda self, *a, _r=real, _c=calls: _c.append(1) or _r(self, *a))
        flows = [est.estimate(window(sc, i)) for i in range(len(sc))]
        runs[every] = (est.stats.get("separations_skipped", 0), len(calls), flows)
        monkeypatch.setattr(R.RigidFlowEstimator, "_moving_part", real)
    assert runs[0][0] == runs[1][0] == 0 and runs[0][1] == runs[1][1]
    assert 0 < runs[2][0] < runs[3][0]  # every 2nd frame: fewer skips than every 3rd
    for every in (2, 3):  # each skip is one separation fewer
        assert runs[every][0] + runs[every][1] >= runs[0][1] - 5
    for a, b in zip(runs[3][2], runs[0][2]):
        assert np.mean(a.dynamic == b.dynamic) >= 0.995


def test_rigid_state_carries_the_separation_record_and_reads_the_earlier_format():
    from himo_lib.estimators.rigid import RigidFlowEstimator

    sc = simulate("truck", frames=3, seed=3, scenario="highway")
    est = build_estimator("rigid", threads=1)
    for i in range(2):
        est.estimate(window(sc, i))
    state = est.carry_state(sc.frames[1])
    assert state.startswith(RigidFlowEstimator._STATE_MAGIC)
    info = est._cache[id(sc.frames[1])].object_info
    assert info and all(n > 0 and since >= -1 for n, since in info)
    fresh = build_estimator("rigid", threads=1)
    fresh.restore_state(sc.frames[1], state)
    assert fresh._cache[id(sc.frames[1])].object_info == info
    # a state saved by the earlier format (10 fields, no header): the priors, no record
    rows = np.frombuffer(state[len(RigidFlowEstimator._STATE_MAGIC):], "<f8").reshape(-1, 12)
    old = build_estimator("rigid", threads=1)
    old.restore_state(sc.frames[1], np.ascontiguousarray(rows[:, :10]).tobytes())
    d = old._cache[id(sc.frames[1])]
    assert len(d.objects) == len(info) and d.object_info is None
    with pytest.raises(ValueError, match="whole number of objects of 12"):
        old.restore_state(sc.frames[1], RigidFlowEstimator._STATE_MAGIC + b"\0" * 20)


def test_a_cluster_search_scores_no_twist_twice(monkeypatch):
    """Where the prior's shortcut fails and the search runs, static's and the prior's exact scores
    of the shortcut are reused, not computed again (the same sample, regions and motion)."""
    from himo_lib.estimators import _kernels as K
    from himo_lib.estimators import rigid as R

    seen, twice = set(), []
    real = K.exact_costs

    def spy(a, ta, sub, regions, motions, c, *rest):
        for row in np.asarray(motions, np.float64).reshape(-1, 4):
            key = (id(sub), row.tobytes())
            if key in seen:
                twice.append(row)
            seen.add(key)
        return real(a, ta, sub, regions, motions, c, *rest)

    keep = []  # every sample stays alive: ids are not reused within the run
    monkeypatch.setattr(R._k, "exact_costs", spy)
    sc = simulate("truck", frames=4, seed=3, scenario="highway")
    est = build_estimator("rigid", threads=1)
    monkeypatch.setattr(R.RigidFlowEstimator, "_costs", _keeping(R.RigidFlowEstimator._costs, keep))
    for i in range(len(sc)):
        est.estimate(window(sc, i))
    assert est.stats["prior_shortcuts"] > 0 and len(seen) > 100
    assert not twice, f"{len(twice)} twists scored again, e.g. {twice[:2]}"


def _keeping(fn, keep):
    def costs(self, twists, a, ta, regions, split, sub):
        keep.append(sub)
        return fn(self, twists, a, ta, regions, split, sub)
    return costs


def test_vote_candidates_are_real_maxima_strongest_first_ties_in_listed_order():
    """``strongest_peaks``: a maximum below half a vote (the smoothing's rounding residue) is never
    a candidate, even when fewer than k real ones exist; equal votes keep their row-major order."""
    from himo_lib.estimators.rigid import strongest_peaks

    vals = np.array([1e-17, 2 / 9, 5 / 9, 3e-17, 2 / 9, 1 / 9, 2 / 9, 4e-18])
    assert strongest_peaks(vals, 4).tolist() == [2, 1, 4, 6]  # 5/9, then the three 2/9 as listed
    assert strongest_peaks(vals, 10).tolist() == [2, 1, 4, 6, 5]  # no residue even when k is larger
    assert strongest_peaks(vals[[0, 3, 7]], 4).size == 0
    # of equal maxima the first listed are kept, in whatever order they come
    assert strongest_peaks(vals, 3).tolist() == [2, 1, 4]
    assert strongest_peaks(vals[::-1], 3).tolist() == [5, 1, 3]
    big = np.tile([2 / 9, 1e-17], 600)  # 1,200 maxima, 600 tied: still the first listed
    assert strongest_peaks(big, 4).tolist() == [0, 2, 4, 6]


def test_vote_histogram_lists_residue_maxima_that_the_candidates_leave_out():
    """On a real cluster's vote the histogram's maxima include rounding-residue plateaus (values
    ~1e-17); every velocity candidate of ``_vote`` is a bin that votes reached, and the candidates
    are ``strongest_peaks`` of the whole list of maxima."""
    from himo_lib.estimators import _kernels as K
    from himo_lib.estimators.rigid import strongest_peaks

    scene = simulate("av2", frames=2, seed=0, scenario="urban")
    est = build_estimator("rigid", threads=1)
    hists, cands = [], []
    vote = est._vote
    orig = K.vote_candidates

    def spy_vote(*args):
        out = vote(*args)
        cands.append(out)
        return out

    def spy_candidates(hist, nb, k, min_value):
        hists.append(hist.reshape(nb, nb).copy())
        return orig(hist, nb, k, min_value)

    K.vote_candidates = spy_candidates
    est._vote = spy_vote
    try:
        est.estimate(window(scene, 0))
    finally:
        K.vote_candidates = orig
    assert len(hists) > 10 and len(hists) == len(cands)
    vmax, b = est.cfg.max_speed_mps, est.cfg.vote_bin_mps
    residue = 0
    for hist, cs in zip(hists, cands):
        vals, pi, pj = K.vote_peaks(hist.reshape(-1), hist.shape[0])
        residue += int(((vals > 0) & (vals < 1e-9)).sum())
        order = strongest_peaks(vals, est.cfg.vote_peaks)
        assert [(int(np.floor((v[0] + vmax) / b)), int(np.floor((v[1] + vmax) / b))) for v in cs[1:]] == \
            list(zip(pi[order].tolist(), pj[order].tolist()))
        assert np.array_equal(cs[0], np.zeros(3))
        for v in cs[1:]:  # each candidate: a bin centre with at least one vote in its 3×3 window
            i, j = int(np.floor((v[0] + vmax) / b)), int(np.floor((v[1] + vmax) / b))
            assert hist[max(i - 1, 0):i + 2, max(j - 1, 0):j + 2].sum() >= 1
    assert residue > 0
