"""The ``nsfp`` estimator (runtime-optimised Neural Scene Flow Prior).

Kept fast on a 2-core CPU: small clouds (``max_points``) and few iterations (``max_iters``).
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("torch")

from himo_lib.errors import ConfigError
from himo_lib.estimators import (
    DESCRIPTIONS,
    REGISTRY,
    available,
    build_estimator,
    window,
)
from himo_lib.estimators import nsfp as nsfp_mod
from himo_lib.geometry import se3, yaw_matrix
from himo_lib.types import Frame, Scene

STEP = 1.5  # object motion per frame, metres (15 m/s at 10 Hz)
FAST = {"max_points": 2000, "max_iters": 150, "patience": 150, "seed": 0}


def nsfp(**cfg):
    """The estimator on one CPU thread: with 2 cores shared with other jobs, 2 OpenMP threads run
    tens of times slower than 1 (each parallel region waits for a descheduled thread)."""
    return build_estimator("nsfp", **{"device": "cpu", "num_threads": 1, **cfg})


def _box_surface(rng, n, size, center):
    """``n`` points uniformly on the six faces of an axis-aligned box."""
    size = np.asarray(size, float)
    areas = np.array([size[1] * size[2]] * 2 + [size[0] * size[2]] * 2 + [size[0] * size[1]] * 2)
    face = rng.choice(6, size=n, p=areas / areas.sum())
    u = rng.uniform(-0.5, 0.5, (n, 3)) * size
    axis = face // 2
    u[np.arange(n), axis] = np.where(face % 2 == 0, -0.5, 0.5) * size[axis]
    return u + center


def box_scene(*, n_obj=300, n_wall=500, ego_step=1.0, seed=0):
    """Two frames: a car-sized box moving +STEP in x between two walls, a back wall and pillars
    (static), plus flagged ground; the ego drives ``ego_step`` m per frame in x. Points are
    resampled every frame. Returns (scene, object slice, background slice, ground slice)."""
    rng = np.random.default_rng(seed)
    frames = []
    for i in range(2):
        parts = [_box_surface(rng, n_obj, (4.0, 1.8, 1.5), (10.0 + STEP * i, 0.0, 1.0))]
        for y in (-8.0, 8.0):
            parts.append(np.c_[rng.uniform(-20, 40, n_wall), np.full(n_wall, y), rng.uniform(0, 3, n_wall)])
        parts.append(np.c_[np.full(n_wall // 3, 40.0), rng.uniform(-8, 8, n_wall // 3),
                           rng.uniform(0, 3, n_wall // 3)])
        for px in (0, 10, 20, 30):
            for py in (-6, 6):
                parts.append(_box_surface(rng, 30, (0.4, 0.4, 3.0), (px, py, 1.5)))
        n_ground = 600
        parts.append(np.c_[rng.uniform(-20, 40, n_ground), rng.uniform(-8, 8, n_ground),
                           rng.normal(0, 0.02, n_ground)])
        world = np.concatenate(parts)
        n = len(world)
        ground = np.zeros(n, bool)
        ground[-n_ground:] = True
        frames.append(Frame.build(timestamp_ns=i * 100_000_000,
                                  points=(world - [ego_step * i, 0, 0]).astype(np.float32),
                                  lidar_dt_s=rng.uniform(0, 0.1, n).astype(np.float32),
                                  world_T_ego=se3(translation=(ego_step * i, 0, 0)), ground_mask=ground))
    n = frames[0].num_points
    return (Scene(frames=tuple(frames), sensor_period_s=0.1, scene_id="box"),
            slice(0, n_obj), slice(n_obj, n - 600), slice(n - 600, n))


@pytest.fixture(scope="module")
def box():
    return box_scene()


@pytest.fixture(scope="module")
def av2_scene():
    from himo_lib.sim import simulate

    return simulate(rig="av2", frames=2, seed=0)


def test_registered_and_builds():
    assert "nsfp" in available() and "nsfp" in DESCRIPTIONS
    assert REGISTRY["nsfp"] == ".nsfp:build"
    est = build_estimator("nsfp")
    assert est.name == "nsfp"
    assert est.cfg["max_iters"] == 5000 and est.cfg["max_points"] == 30_000
    assert est.cfg["lr"] == 8e-3 and est.cfg["patience"] == 30 and est.cfg["min_delta"] == 5e-5


def test_network_matches_the_reference_size():
    net = nsfp_mod._mlp(8, 128)
    assert sum(p.numel() for p in net.parameters()) == 116_483


def test_config_errors(monkeypatch):
    with pytest.raises(ConfigError, match="unknown option"):
        nsfp(iters=3)
    with pytest.raises(ConfigError, match="max_iters"):
        nsfp(max_iters=0)
    with pytest.raises(ConfigError, match="point_cloud_range"):
        nsfp(point_cloud_range=(0, 0, 0, -1, 1, 1))
    with pytest.raises(ConfigError, match="nn"):
        nsfp(nn="octree")
    monkeypatch.setattr(nsfp_mod, "torch", None)
    with pytest.raises(ConfigError, match=r"pip install 'himo\[torch\]'"):
        build_estimator("nsfp")


def test_shapes_dtype_and_zero_on_ground(av2_scene):
    est = nsfp(max_points=1000, max_iters=15, seed=0)
    win = window(av2_scene, 0)
    out = est.estimate(win)
    n = win.cur.num_points
    assert out.residual_flow.shape == (n, 3) and out.residual_flow.dtype == np.float32
    assert out.dynamic.shape == (n,) and out.dynamic.dtype == bool
    assert np.isfinite(out.residual_flow).all()
    ground = win.cur.ground_mask
    assert ground is not None and ground.any()
    assert not out.residual_flow[ground].any() and not out.dynamic[ground].any()
    p = win.cur.points
    outside = (np.abs(p[:, 0]) > 51.2) | (np.abs(p[:, 1]) > 51.2) | (p[:, 2] < -3) | (p[:, 2] > 3)
    assert outside.any() and not out.residual_flow[outside].any()
    assert out.residual_flow[~ground & ~outside].any()
    info = est.last_info
    assert info["n_opt0"] == 1000 and info["n_eval"] == int((~ground & ~outside).sum())
    speed = np.linalg.norm(out.residual_flow, axis=1) / av2_scene.sensor_period_s
    np.testing.assert_array_equal(out.dynamic, speed >= 0.5)


def test_recovers_a_moving_box_and_a_static_background(box):
    scene, obj, bg, ground = box
    out = nsfp(**FAST).estimate(window(scene, 0))
    r = out.residual_flow
    mean_obj = r[obj].mean(axis=0)
    assert abs(mean_obj[0] - STEP) < 0.1 * STEP, mean_obj
    assert np.abs(mean_obj[1:]).max() < 0.1
    bg_norm = np.linalg.norm(r[bg], axis=1)
    assert np.median(bg_norm) < 0.1 and bg_norm.mean() < 0.2  # ego motion (1 m) was removed
    assert out.dynamic[obj].mean() > 0.9
    assert not r[ground].any()


def test_last_frame_uses_the_previous_frame_with_constant_velocity(box):
    scene, obj, bg, _ = box
    win = window(scene, 1)
    assert win.next is None
    est = nsfp(**{**FAST, "max_iters": 400, "patience": 400})  # the backward fit converges more slowly
    r = est.estimate(win).residual_flow
    assert est.last_info["direction"] == "backward"
    mean_obj = r[obj].mean(axis=0)
    assert abs(mean_obj[0] - STEP) < 0.1 * STEP, mean_obj  # +x: the negated backward flow
    # static background: 0.120 m median on a fresh install (numpy 2.4.x, torch 2.13 CPU; 800
    # iterations give 0.157, so more fitting does not help); the object's 1.5 m is the signal
    assert np.median(np.linalg.norm(r[bg], axis=1)) < 0.15


def test_deterministic_with_a_fixed_seed(box):
    scene = box[0]
    cfg = {"max_points": 500, "max_iters": 15, "seed": 3}
    a = nsfp(**cfg).estimate(window(scene, 0)).residual_flow
    b = nsfp(**cfg).estimate(window(scene, 0)).residual_flow
    np.testing.assert_array_equal(a, b)
    c = nsfp(**{**cfg, "seed": 4}).estimate(window(scene, 0)).residual_flow
    assert not np.array_equal(a, c)


def test_early_stopping_and_best_snapshot():
    """Identical static frames: the loss is at its floor at once, so patience ends the run."""
    rng = np.random.default_rng(1)
    pts = rng.uniform([-10, -10, 0], [10, 10, 2], (400, 3)).astype(np.float32)
    f = [Frame.build(timestamp_ns=i, points=pts, lidar_dt_s=np.zeros(400, np.float32),
                     world_T_ego=np.eye(4), ground_mask=np.zeros(400, bool)) for i in (0, 1)]
    scene = Scene(frames=tuple(f), sensor_period_s=0.1)
    est = nsfp(max_iters=500, patience=5, min_delta=1.0, seed=0)
    est.estimate(window(scene, 0))
    info = est.last_info
    assert info["iters"] == 6  # iteration 0 sets the reference, 5 more without a 1.0 improvement
    assert 0 <= info["best_iter"] < info["iters"]


def test_brute_force_neighbours_match_the_kdtree(box):
    scene = box[0]
    cfg = {"max_points": 300, "max_iters": 5, "seed": 0}
    a = nsfp(nn="kdtree", **cfg).estimate(window(scene, 0)).residual_flow
    b = nsfp(nn="brute", **cfg).estimate(window(scene, 0)).residual_flow
    np.testing.assert_allclose(a, b, atol=1e-4)


def test_rotate_to_cur_rotates_the_flow_into_frame_t_axes():
    rng = np.random.default_rng(2)
    pts = rng.uniform([-10, -10, 0], [10, 10, 2], (300, 3)).astype(np.float32)
    poses = [np.eye(4), se3(rotation=yaw_matrix(0.2), translation=(1.0, 0, 0))]
    f = [Frame.build(timestamp_ns=i, points=pts, lidar_dt_s=np.zeros(300, np.float32),
                     world_T_ego=poses[i], ground_mask=np.zeros(300, bool)) for i in (0, 1)]
    scene = Scene(frames=tuple(f), sensor_period_s=0.1)
    win = window(scene, 0)
    cfg = {"max_iters": 3, "seed": 0}
    a = nsfp(**cfg).estimate(win).residual_flow
    b = nsfp(rotate_to_cur=True, **cfg).estimate(win).residual_flow
    rot = win.next_T_cur[:3, :3]
    np.testing.assert_allclose(b, a @ rot, atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(a, axis=1), np.linalg.norm(b, axis=1), atol=1e-5)
