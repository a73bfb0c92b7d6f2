"""Tests of the rolling-shutter multi-LiDAR simulator (himo_lib.sim).

The geometry checks go back to the world the simulator built (``build_world`` with the same
arguments): static points must lie on static boxes, object points on their box at their own firing
time, and the GT must satisfy HiMo's compensation formula (reference-method.md §2.1).
"""

from __future__ import annotations

import numpy as np
import pytest

import himo_lib.sim as sim
from himo_lib.categories import CATEGORY_INDEX
from himo_lib.errors import ConfigError
from himo_lib.geometry import inv_se3, pose_flow, relative_pose
from himo_lib.io.h5 import read_scene, write_scene
from himo_lib.sim import RIGS, build_world, simulate
from himo_lib.sim.raycast import cast_rays, cast_rays_reference
from himo_lib.sim.simulate import lidar_rays

VEHICLE_CATEGORIES = {CATEGORY_INDEX[n] for n in ("REGULAR_VEHICLE", "TRUCK", "BOX_TRUCK", "BUS")}


@pytest.fixture(scope="module")
def av2():
    return simulate("av2", frames=3, seed=0)


@pytest.fixture(scope="module")
def truck():
    return simulate("truck", frames=2, seed=0)


def _residual(frame):
    return frame.gt.flow.astype(np.float64) - pose_flow(frame.points, frame.ego_next_T_ego)


def _surface_distance(p_w: np.ndarray, centers: np.ndarray, boxes, idx=None) -> np.ndarray:
    """(N, M) outside-distance of world points to boxes (0 inside; ≈0 on the surface)."""
    idx = np.arange(boxes.size) if idx is None else idx
    rel = p_w[:, None, :] - centers[None, idx]
    c, s = np.cos(boxes.yaw_rad[idx]), np.sin(boxes.yaw_rad[idx])
    local = np.stack([c * rel[..., 0] + s * rel[..., 1], -s * rel[..., 0] + c * rel[..., 1],
                      rel[..., 2]], axis=-1)
    out = np.maximum(np.abs(local) - boxes.half_size_m[idx][None], 0.0)
    return np.linalg.norm(out, axis=-1)


def _to_world(frame, points=None):
    p = frame.points if points is None else points
    t = frame.world_T_ego
    return p.astype(np.float64) @ t[:3, :3].T + t[:3, 3]


def test_public_api():
    assert {"simulate", "RIGS"} <= set(sim.__all__)
    assert set(RIGS) == {"av2", "truck"}
    assert len(RIGS["av2"].lidars) == 2 and len(RIGS["truck"].lidars) == 6
    assert [l.phase for l in RIGS["av2"].lidars] == [0.0, 0.5]


def test_options_are_validated():
    with pytest.raises(ConfigError, match="unknown simulator option"):
        simulate("av2", frames=1, not_an_option=1)
    with pytest.raises(ConfigError, match="unknown rig"):
        simulate("bicycle", frames=1)
    with pytest.raises(ConfigError):
        simulate("av2", frames=0)


def test_deterministic_by_seed():
    a = simulate("av2", frames=2, seed=3, column_scale=0.2)
    b = simulate("av2", frames=2, seed=3, column_scale=0.2)
    c = simulate("av2", frames=2, seed=4, column_scale=0.2)
    for fa, fb in zip(a.frames, b.frames):
        np.testing.assert_array_equal(fa.points, fb.points)
        np.testing.assert_array_equal(fa.lidar_dt_s, fb.lidar_dt_s)
        np.testing.assert_array_equal(fa.gt.flow, fb.gt.flow)
        np.testing.assert_array_equal(fa.gt.instance_id, fb.gt.instance_id)
    assert a.frames[0].num_points != c.frames[0].num_points or not np.array_equal(
        a.frames[0].points, c.frames[0].points)


@pytest.mark.parametrize("name", ["av2", "truck"])
def test_shapes_dtypes_and_conventions(name, av2, truck):
    scene = {"av2": av2, "truck": truck}[name]
    T = scene.sensor_period_s
    assert T == pytest.approx(0.1)
    assert scene.scene_id == f"sim_{name}_s0"
    assert scene.attrs["source"] == "himo_lib.sim" and scene.attrs["rig"] == name
    assert scene.attrs["seed"] == 0 and scene.attrs["eval_preset"] == "highway"
    n_lidars = len(RIGS[name].lidars)
    for i, f in enumerate(scene.frames):
        n = f.num_points
        assert f.timestamp_ns == 1_700_000_000_000_000_000 + round(i * T * 1e9)
        assert f.points.dtype == np.float32 and f.points.shape == (n, 3)
        assert f.lidar_dt_s.dtype == np.float32 and f.lidar_dt_s.shape == (n,)
        assert f.lidar_id.dtype == np.uint8
        assert set(np.unique(f.lidar_id)) == set(range(1, n_lidars + 1))
        assert f.world_T_ego.dtype == np.float64 and f.ego_next_T_ego is not None
        assert f.ground_mask.dtype == bool and f.intensity.dtype == np.float32
        gt = f.gt
        assert gt.flow.shape == (n, 3) and gt.undistorted.shape == (n, 3)
        assert gt.flow_is_valid.all()
        assert gt.instance_id.dtype == np.int32 and gt.category.dtype == np.uint8
        # lidar_dt in [0, T), and the sweep really spans (almost) a whole period
        assert f.lidar_dt_s.min() >= 0.0 and f.lidar_dt_s.max() < T
        assert f.lidar_dt_s.max() > 0.95 * T
    for a, b in zip(scene.frames[:-1], scene.frames[1:]):
        np.testing.assert_allclose(a.ego_next_T_ego, relative_pose(a.world_T_ego, b.world_T_ego),
                                   atol=1e-9)
    # the last frame's ego motion comes from the simulator's knowledge of the future
    last = scene.frames[-1]
    world = build_world(name, len(scene), 0)
    want = inv_se3(world.ego.world_T_ego(len(scene) * T)) @ last.world_T_ego
    np.testing.assert_allclose(last.ego_next_T_ego, want, atol=1e-9)


def test_point_counts(av2, truck):
    for f in av2.frames:
        assert 80_000 <= f.num_points <= 115_000
    for f in truck.frames:
        assert 100_000 <= f.num_points <= 140_000


def test_fast_ray_caster_matches_reference():
    world = build_world("av2", 1, 2)
    rays, _ = lidar_rays(world, 0, 0.0)
    for sl, group in ((slice(0, 1800, 9), 4), (slice(600, 760), 32)):  # sparse, and dense
        sub = type(rays)(rays.time_s[sl], rays.origin_m[sl], rays.azimuth_rad[sl],
                         rays.elevation_rad)
        fast = cast_rays(sub, world.boxes, max_range_m=110.0, group=group)
        ref = cast_rays_reference(sub, world.boxes, max_range_m=110.0)
        assert (ref.box >= 0).sum() > 500  # boxes were hit, not only ground
        np.testing.assert_array_equal(fast.firing, ref.firing)
        np.testing.assert_array_equal(fast.beam, ref.beam)
        np.testing.assert_array_equal(fast.box, ref.box)
        np.testing.assert_allclose(fast.range_m, ref.range_m, rtol=0, atol=1e-9)


@pytest.mark.parametrize("yaw_rate", [0.0, 0.1])
def test_points_lie_on_the_world_surfaces(yaw_rate):
    """Static points lie on static boxes (exact ego-motion compensation); object points lie on
    their box posed at their own firing time (rolling shutter); ground points on z = 0."""
    scene = simulate("av2", frames=2, seed=1, ego_yaw_rate_rps=yaw_rate, column_scale=0.3)
    world = build_world("av2", 2, 1, options=sim.SimOptions(ego_yaw_rate_rps=yaw_rate))
    tol = 0.08  # 5 sigma of the 1.5 cm range noise, plus float32 rounding
    rng = np.random.default_rng(0)
    for i, f in enumerate(scene.frames):
        p_w = _to_world(f)
        assert np.abs(p_w[f.ground_mask, 2]).max() < tol
        static = np.flatnonzero(~f.ground_mask & (f.gt.instance_id == 0))
        pick = rng.choice(static, min(2000, static.size), replace=False)
        dist = _surface_distance(p_w[pick], world.static.center_m, world.static)
        assert (dist.min(axis=1) < tol).all()
        # with the next frame's pose, points of compact structures (poles, posts, signs) fall
        # off every surface: the test is sensitive to a pose error along the motion
        compact = world.static.half_size_m[dist.argmin(axis=1), 0] < 0.5
        assert compact.sum() >= 20
        wrong = p_w[pick][compact] + (f.ego_next_T_ego[:3, 3] @ f.world_T_ego[:3, :3].T)
        d_wrong = _surface_distance(wrong, world.static.center_m, world.static).min(axis=1)
        assert (d_wrong < tol).mean() < 0.2
        obj = np.flatnonzero(f.gt.instance_id > 0)
        pick = rng.choice(obj, min(2000, obj.size), replace=False)
        veh = world.vehicles
        k = np.searchsorted(veh.instance_id, f.gt.instance_id[pick])
        assert (veh.instance_id[k] == f.gt.instance_id[pick]).all()
        t_fire = i * scene.sensor_period_s + f.lidar_dt_s[pick].astype(np.float64)
        centers = veh.center_m[k] + veh.velocity_mps[k] * t_fire[:, None]
        rel = p_w[pick] - centers
        c, s = np.cos(veh.yaw_rad[k]), np.sin(veh.yaw_rad[k])
        local = np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1],
                          rel[:, 2]], axis=1)
        outside = np.linalg.norm(np.maximum(np.abs(local) - veh.half_size_m[k], 0), axis=1)
        assert (outside < tol).all()


def test_static_points_coincide_across_frames(av2):
    """Ego-motion compensation: a pole and a guard rail are where they were one frame earlier."""
    world = build_world("av2", 3, 0)
    st = world.static
    poles = np.flatnonzero((st.half_size_m[:, 2] > 4.0) & (st.half_size_m[:, 0] < 0.2))
    compared = 0
    for a, b in zip(av2.frames[:-1], av2.frames[1:]):
        pa, pb = (_to_world(f)[~f.ground_mask & (f.gt.instance_id == 0)] for f in (a, b))
        for j in poles:
            c = st.center_m[j]
            sel = [p[(np.abs(p[:, 0] - c[0]) < 0.4) & (np.abs(p[:, 1] - c[1]) < 0.4)
                     & (p[:, 2] > 1.2) & (p[:, 2] < 9.5)] for p in (pa, pb)]
            if min(len(s) for s in sel) < 15:
                continue
            compared += 1
            # the ego moved 2.5 m between the sweeps; the pole's points did not
            assert np.linalg.norm(sel[0][:, :2].mean(0) - sel[1][:, :2].mean(0)) < 0.2
        rail_y = -world.road.rail_y_m + 0.06  # inner face of the right-hand guard rail
        faces = [p[(np.abs(p[:, 1] - rail_y) < 0.1) & (p[:, 2] > 0.4) & (p[:, 2] < 0.7)]
                 for p in (pa, pb)]
        assert min(len(f) for f in faces) > 100
        assert abs(faces[0][:, 1].mean() - faces[1][:, 1].mean()) < 0.01
    assert compared >= 2


def test_static_flow_is_pose_flow(av2, truck):
    for f in av2.frames + truck.frames:
        static = f.gt.instance_id == 0
        np.testing.assert_allclose(f.gt.flow[static], pose_flow(f.points, f.ego_next_T_ego)[static],
                                   atol=1e-4)
        np.testing.assert_array_equal(f.gt.undistorted[static], f.points[static])


def test_undistorted_is_himo_formula(av2, truck):
    """p + (flow - pose_flow) / T * (max_dt - dt) == gt.undistorted (straight ego path)."""
    for scene in (av2, truck):
        T = scene.sensor_period_s
        for f in scene.frames:
            dt0 = f.lidar_dt_s.max() - f.lidar_dt_s.astype(np.float64)
            comp = f.points + _residual(f) / T * dt0[:, None]
            obj = f.gt.instance_id > 0
            assert np.linalg.norm(f.gt.undistorted[obj] - f.points[obj], axis=1).max() > 1.0
            np.testing.assert_allclose(f.gt.undistorted[obj], comp[obj], atol=1e-4)


def _copies(scene, min_points=200):
    """(separation, v·T/2, undistorted separation) along the motion, for each fast car (≥ 15 m/s)
    with ``min_points`` points from both av2 LiDARs and away from either LiDAR's sweep seam."""
    T = scene.sensor_period_s
    out = []
    for f in scene.frames:
        res = _residual(f)
        for iid in np.unique(f.gt.instance_id[f.gt.instance_id > 0]):
            m = f.gt.instance_id == iid
            if f.gt.category[m][0] != CATEGORY_INDEX["REGULAR_VEHICLE"]:
                continue
            m1, m2 = m & (f.lidar_id == 1), m & (f.lidar_id == 2)
            if min(m1.sum(), m2.sum()) < min_points:
                continue
            v = res[m].mean(0) / T
            speed = float(np.linalg.norm(v))
            if speed < 15.0 or max(np.ptp(f.lidar_dt_s[m1]), np.ptp(f.lidar_dt_s[m2])) > T / 3:
                continue
            u = v / speed
            sep = float((f.points[m1].mean(0) - f.points[m2].mean(0)) @ u)
            usep = float((f.gt.undistorted[m1].mean(0) - f.gt.undistorted[m2].mean(0)) @ u)
            out.append((sep, speed * T / 2, usep))
    return out


def test_two_lidars_see_a_fast_car_twice(av2):
    """Opposite-phase LiDARs see a car T/2 apart: two copies v·T/2 apart (paper Sec. III)."""
    copies = _copies(av2)
    assert len(copies) >= 2
    for sep, half, usep in copies:
        assert half > 1.0
        assert abs(abs(sep) - half) < 0.25, (sep, half)
        assert abs(usep) < 0.25  # the GT undistortion merges the copies


def test_without_rolling_shutter_the_copies_coincide():
    """The broken variant (every ray at the sweep start) has no distortion, so the test above
    measures the rolling shutter and not a sampling artefact."""
    scene = simulate("av2", frames=3, seed=0, rolling_shutter=False)
    for f in scene.frames:
        assert (f.lidar_dt_s == 0).all()
        np.testing.assert_array_equal(f.gt.undistorted, f.points)
    copies = _copies(scene)
    assert len(copies) >= 2
    for sep, half, _ in copies:
        assert half > 1.0 and abs(sep) < 0.25


def test_instances_and_categories(av2, truck):
    for name, scene in (("av2", av2), ("truck", truck)):
        veh = build_world(name, len(scene), 0).vehicles
        assert (veh.instance_id == np.arange(1, veh.size + 1)).all()
        cat_of = dict(zip(veh.instance_id.tolist(), veh.category.tolist()))
        for f in scene.frames:
            inst, cat = f.gt.instance_id, f.gt.category
            assert ((inst > 0) == (cat > 0)).all()
            assert (inst[f.ground_mask] == 0).all()
            assert set(np.unique(cat[inst > 0])) <= VEHICLE_CATEGORIES
            for iid in np.unique(inst[inst > 0]):
                assert set(np.unique(cat[inst == iid])) == {cat_of[int(iid)]}


def test_traffic_layout():
    frames, T = 5, 0.1
    for name in ("av2", "truck"):
        world = build_world(name, frames, 0)
        rig, veh = world.rig, world.vehicles
        speed = np.linalg.norm(veh.velocity_mps, axis=1)
        assert ((speed >= 15.0) & (speed <= 40.0)).all()
        length = 2 * veh.half_size_m[:, 0]
        assert (length[veh.category == CATEGORY_INDEX["TRUCK"]] >= 12.0).any()
        for t in np.linspace(0.0, (frames + 1) * T, 25):
            c = veh.centers_at(t)
            lo, hi = c - veh.half_size_m, c + veh.half_size_m  # yaw is 0 or pi: axis-aligned
            ego_x = world.ego.x_at(t)
            ego_lo = np.array([ego_x + rig.ego_rear_m, world.ego.y0_m - rig.ego_half_width_m, 0])
            ego_hi = np.array([ego_x + rig.ego_front_m, world.ego.y0_m + rig.ego_half_width_m, 4])
            lo, hi = np.vstack([lo, ego_lo]), np.vstack([hi, ego_hi])
            overlap = ((lo[:, None] < hi[None]) & (lo[None] < hi[:, None])).all(axis=2)
            np.fill_diagonal(overlap, False)
            assert not overlap.any()
            near = np.abs(c[:, 0] - ego_x) < 80.0
            assert near.sum() >= 10


def test_traffic_near_the_ego_in_every_frame(av2, truck):
    for scene in (av2, truck):
        for f in scene.frames:
            res = _residual(f)
            near = (f.gt.instance_id > 0) & (np.linalg.norm(f.points[:, :2], axis=1) < 35.0)
            assert len(np.unique(f.gt.instance_id[near])) >= 2
            fast = np.linalg.norm(res[f.gt.instance_id > 0], axis=1) / scene.sensor_period_s
            assert len(np.unique(f.gt.instance_id[f.gt.instance_id > 0][fast >= 15.0])) >= 3


def test_h5_round_trip(tmp_path):
    scene = simulate("truck", frames=2, seed=5, column_scale=0.2)
    path = write_scene(scene, tmp_path / f"{scene.scene_id}.h5")
    back = read_scene(path)
    assert back.scene_id == scene.scene_id and back.sensor_period_s == scene.sensor_period_s
    assert back.attrs["rig"] == "truck" and back.attrs["seed"] == 5
    for a, b in zip(scene.frames, back.frames):
        assert a.timestamp_ns == b.timestamp_ns
        for field in ("points", "lidar_dt_s", "lidar_id", "world_T_ego", "intensity",
                      "ground_mask"):
            np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
        np.testing.assert_allclose(a.ego_next_T_ego, b.ego_next_T_ego, atol=1e-5)
        for field in ("flow", "flow_is_valid", "instance_id", "category", "undistorted"):
            np.testing.assert_array_equal(getattr(a.gt, field), getattr(b.gt, field))


def test_scene_attrs_record_scenario_and_lidar_origins(av2, truck):
    """Every simulated scene names its scenario and each LiDAR's mount in the ego frame (JSON,
    keyed by lidar_id), which the auto-labeller ray-casts from."""
    import json

    for name, scene in (("av2", av2), ("truck", truck)):
        assert scene.attrs["scenario"] == "highway"
        origins = json.loads(scene.attrs["lidar_origins_m"])
        assert origins == {str(k + 1): list(l.position_m) for k, l in enumerate(RIGS[name].lidars)}
        assert "ego_T_up_lidar_t" not in scene.attrs  # the highway preset has no sensor offset
