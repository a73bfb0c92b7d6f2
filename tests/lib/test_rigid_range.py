"""``rigid``'s search range (``max_range_m``, 70 m) and its index range (``index_range_m``): the
far field is not searched, and the frame's index — whose order decides which points the searches
sample — stays what it was, so the near field's flow does not move by a bit."""

from __future__ import annotations

import numpy as np
import pytest

from himo_lib.errors import ConfigError
from himo_lib.estimators import build_estimator, window
from himo_lib.estimators.rigid import RigidConfig
from himo_lib.sim import simulate
from himo_lib.types import Scene


def test_the_index_reaches_as_far_as_it_did_with_the_80_m_search():
    cfg = RigidConfig()
    assert cfg.max_range_m == 70.0
    assert max(cfg.index_range_m, cfg.max_range_m + cfg.max_speed_mps * 0.3) == 80.0 + cfg.max_speed_mps * 0.3
    with pytest.raises(ConfigError, match="index_range_m"):
        RigidConfig(index_range_m=0.0)


@pytest.fixture(scope="module")
def highway():
    sc = simulate(rig="av2", frames=3, seed=0, scenario="highway")
    return Scene(frames=tuple(f.with_(ground_mask=None) for f in sc.frames), sensor_period_s=sc.sensor_period_s,
                 scene_id=sc.scene_id, attrs=sc.attrs)


def test_nothing_beyond_the_search_range_moves_and_the_near_field_is_unchanged(highway):
    near_est, far_est = build_estimator("rigid", threads=1), build_estimator("rigid", threads=1, max_range_m=80.0)
    far_moved = 0
    for i, f in enumerate(highway.frames):
        near, far = near_est.estimate(window(highway, i)), far_est.estimate(window(highway, i))
        r = np.hypot(f.points[:, 0], f.points[:, 1])
        assert not near.dynamic[r > 70.0].any()  # the search range
        assert not near.residual_flow[r > 70.0].any()
        inside = r < 50.0  # clusters well inside both ranges: the same flow, bit for bit
        assert np.array_equal(near.residual_flow[inside], far.residual_flow[inside]), i
        assert np.array_equal(near.dynamic[inside], far.dynamic[inside]), i
        assert near.dynamic[inside].any()  # (the highway's traffic is found)
        far_moved += int(far.dynamic[r > 70.0].sum())
    assert far_moved > 0  # the 80 m search does move far points here: the comparison can tell them apart


def test_far_clusters_without_motion_evidence_are_not_searched(highway):
    """Beyond ``far_field_m`` (50 m) a cluster with no motion prior needs ``far_evidence_frac`` of
    its points without a neighbour-frame partner; the near field is not touched."""
    on, off = build_estimator("rigid", threads=1), build_estimator("rigid", threads=1, far_field_m=1000.0)
    for i, f in enumerate(highway.frames):
        a, b = on.estimate(window(highway, i)), off.estimate(window(highway, i))
        if i == 0:  # no priors yet: every weak far cluster is skipped, and only those
            assert on.stats["far_weak"] > 0
            assert off.stats["estimated"] - on.stats["estimated"] == on.stats["far_weak"]
        near = np.hypot(f.points[:, 0], f.points[:, 1]) < 35.0
        assert np.array_equal(a.residual_flow[near], b.residual_flow[near]), i
    assert off.stats.get("far_weak", 0) == 0
    with pytest.raises(ConfigError, match="far_evidence_frac"):
        RigidConfig(far_evidence_frac=-0.1)
