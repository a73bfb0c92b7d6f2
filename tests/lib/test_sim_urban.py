"""Tests of the simulator's urban scenario (himo_lib.sim, ``scenario="urban"``).

The checks rebuild the world the simulator used (``build_world`` with the same arguments) and
recompute what they need independently of the simulator's own code: box poses from the CTRV
circle (centre of rotation, radius), overlaps from box corners, and the ground truth from the
rigid motion of each point's body coordinates.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from himo_lib.categories import CATEGORY_INDEX
from himo_lib.errors import ConfigError
from himo_lib.geometry import inv_se3, pose_flow
from himo_lib.io.h5 import read_scene, write_scene
from himo_lib.metrics import get_preset
from himo_lib.sim import RIGS, SimOptions, build_world, simulate
from himo_lib.sim.raycast import RayBundle, cast_rays, cast_rays_reference
from himo_lib.sim.simulate import lidar_rays

CAR = CATEGORY_INDEX["REGULAR_VEHICLE"]
LARGE = {CATEGORY_INDEX["BUS"], CATEGORY_INDEX["BOX_TRUCK"]}
PED = CATEGORY_INDEX["PEDESTRIAN"]
CYC = CATEGORY_INDEX["BICYCLIST"]
VEHICLES = {CAR} | LARGE
TOL = 0.08  # 5 sigma of the 1.5 cm range noise, plus float32 rounding


@pytest.fixture(scope="module")
def av2_urban():
    return simulate("av2", frames=2, seed=0, scenario="urban", column_scale=0.35)


# ------------------------------------------------------------------------------------------------
# independent geometry


def ctrv_pose(boxes, k: np.ndarray, t: np.ndarray):
    """Centre (N, 3) and yaw (N,) of boxes ``k`` at times ``t`` from the circle of the CTRV motion:
    centre of rotation ``c0 + (v / w) · (−sin ψ0, cos ψ0)``, radius ``v / |w|``."""
    c0, v0 = boxes.center_m[k], boxes.velocity_mps[k]
    w, yaw0 = boxes.yaw_rate_rps[k], boxes.yaw_rad[k]
    speed = np.hypot(v0[:, 0], v0[:, 1])
    heading0 = np.arctan2(v0[:, 1], v0[:, 0])
    out = c0 + v0 * t[:, None]
    turning = w != 0
    ws = np.where(turning, w, 1.0)
    rx = c0[:, 0] - speed / ws * np.sin(heading0)
    ry = c0[:, 1] + speed / ws * np.cos(heading0)
    h = heading0 + ws * t
    out[turning, 0] = (rx + speed / ws * np.sin(h))[turning]
    out[turning, 1] = (ry - speed / ws * np.cos(h))[turning]
    return out, yaw0 + w * t


def corners(c: np.ndarray, yaw: np.ndarray, half: np.ndarray) -> np.ndarray:
    """(N, 4, 2) footprint corners."""
    sx = np.array([1, -1, -1, 1])[None] * half[:, :1]
    sy = np.array([1, 1, -1, -1])[None] * half[:, 1:2]
    cs, sn = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    return np.stack([c[:, None, 0] + cs * sx - sn * sy, c[:, None, 1] + sn * sx + cs * sy], -1)


def overlapping(ca, ya, ha, cb, yb, hb) -> np.ndarray:
    """Elementwise overlap (N,) of box pairs (footprint and z interval), from the corners: two
    convex polygons are disjoint iff their projections are disjoint on one of their edge normals."""
    pa, pb = corners(ca, ya, ha), corners(cb, yb, hb)
    sep = np.abs(ca[:, 2] - cb[:, 2]) >= ha[:, 2] + hb[:, 2]
    for yaw in (ya, ya + 0.5 * math.pi, yb, yb + 0.5 * math.pi):
        axis = np.stack([np.cos(yaw), np.sin(yaw)], -1)[:, None]
        pra, prb = (pa * axis).sum(-1), (pb * axis).sum(-1)
        sep |= (prb.min(-1) >= pra.max(-1)) | (prb.max(-1) <= pra.min(-1))
    return ~sep


def overlapping_pairs(ca, ya, ha, cb, yb, hb, exclude_same: np.ndarray | None = None):
    """(i, j) index pairs of overlapping boxes between set a and set b (near pairs tested only)."""
    ra, rb = np.hypot(ha[:, 0], ha[:, 1]), np.hypot(hb[:, 0], hb[:, 1])
    dx, dy = np.subtract.outer(ca[:, 0], cb[:, 0]), np.subtract.outer(ca[:, 1], cb[:, 1])
    near = dx * dx + dy * dy < np.add.outer(ra, rb) ** 2
    if exclude_same is not None:
        near[np.arange(len(ca)), exclude_same] = False
    i, j = np.nonzero(near)
    hit = overlapping(ca[i], ya[i], ha[i], cb[j], yb[j], hb[j])
    return i[hit], j[hit]


def test_overlap_checker_itself():
    half = np.array([[2.0, 1.0, 0.8]] * 5)
    c = np.array([[0.0, 0.0, 0.8], [3.9, 0.0, 0.8], [0.0, 2.1, 0.8], [3.3, 2.6, 0.8],
                  [3.4, 2.7, 0.8]])
    other = np.tile([0.0, 0.0, 0.8], (5, 1))
    yaw = np.array([0.0, 0.0, 0.0, 0.6, 0.6])
    got = overlapping(c, yaw, half, other, np.zeros(5), half)
    # the last two: a corner just inside, and just outside while the bounding boxes overlap
    assert got.tolist() == [True, True, False, True, False]
    # a box lifted above another (a tree crown over a parked car) does not overlap it
    lifted = c[:1] + [0.0, 0.0, 1.61]
    assert not overlapping(lifted, yaw[:1], half[:1], other[:1], yaw[:1], half[:1]).any()


def to_world(frame, points=None) -> np.ndarray:
    p = frame.points if points is None else points
    t = frame.world_T_ego
    return p.astype(np.float64) @ t[:3, :3].T + t[:3, 3]


def body(p_w, c, yaw):
    rel = p_w - c
    cs, sn = np.cos(yaw), np.sin(yaw)
    return np.stack([cs * rel[:, 0] + sn * rel[:, 1], -sn * rel[:, 0] + cs * rel[:, 1], rel[:, 2]], 1)


def from_body(q, c, yaw):
    cs, sn = np.cos(yaw), np.sin(yaw)
    return c + np.stack([cs * q[:, 0] - sn * q[:, 1], sn * q[:, 0] + cs * q[:, 1], q[:, 2]], 1)


# ------------------------------------------------------------------------------------------------


def test_scenario_is_validated():
    with pytest.raises(ConfigError, match="unknown scenario"):
        simulate("av2", frames=1, scenario="moon")
    with pytest.raises(ConfigError):
        simulate("av2", frames=1, scenario="urban", parking_fraction=2.0)
    with pytest.raises(ConfigError, match="ego_yaw_rate_rps"):
        simulate("av2", frames=1, scenario="urban", ego_yaw_rate_rps=3.0)


def test_deterministic_by_seed():
    a = simulate("av2", frames=2, seed=5, scenario="urban", column_scale=0.1)
    b = simulate("av2", frames=2, seed=5, scenario="urban", column_scale=0.1)
    c = simulate("av2", frames=2, seed=6, scenario="urban", column_scale=0.1)
    assert a.scene_id == "sim_urban_av2_s5" and a.attrs == b.attrs
    for fa, fb in zip(a.frames, b.frames):
        for field in ("points", "lidar_dt_s", "lidar_id", "intensity", "world_T_ego"):
            np.testing.assert_array_equal(getattr(fa, field), getattr(fb, field))
        for field in ("flow", "undistorted", "instance_id", "category"):
            np.testing.assert_array_equal(getattr(fa.gt, field), getattr(fb.gt, field))
    assert a.frames[0].num_points != c.frames[0].num_points or not np.array_equal(
        a.frames[0].points, c.frames[0].points)
    wa, wb = (build_world("truck", 3, 9, scenario="urban") for _ in range(2))
    for field in ("center_m", "velocity_mps", "yaw_rad", "yaw_rate_rps", "half_size_m",
                  "instance_id", "category"):
        np.testing.assert_array_equal(getattr(wa.boxes, field), getattr(wb.boxes, field))


@pytest.mark.parametrize("rig,frames,hz,seed", [("av2", 5, 10.0, 0), ("truck", 5, 10.0, 1),
                                                ("av2", 30, 20.0, 2), ("truck", 20, 10.0, 3)])
def test_no_box_overlaps_anything_or_the_ego(rig, frames, hz, seed):
    """At many times of the sequence: no annotated box overlaps another box (structures included)
    or the ego body, and the structures do not overlap each other."""
    world = build_world(rig, frames, seed, sensor_hz=hz, scenario="urban")
    spec, b, ns = world.rig, world.boxes, world.num_static
    c0, y0, h = b.center_m, b.yaw_rad, b.half_size_m
    i, j = overlapping_pairs(c0[:ns], y0[:ns], h[:ns], c0[:ns], y0[:ns], h[:ns], np.arange(ns))
    assert i.size == 0, list(zip(i[:3], j[:3]))  # structures do not overlap each other
    duration = (frames + 1) / hz
    length = spec.ego_front_m - spec.ego_rear_m
    height = max(l.position_m[2] for l in spec.lidars) + 0.3  # the body reaches above the LiDARs
    e_half = np.array([[length / 2, spec.ego_half_width_m, height / 2]])
    ann = np.arange(ns, b.size)
    checked = 0
    for t in np.linspace(0.0, duration, 31):
        c, yaw = ctrv_pose(b, np.arange(b.size), np.full(b.size, t))
        i, j = overlapping_pairs(c[ann], yaw[ann], h[ann], c, yaw, h, ann)
        assert i.size == 0, (t, list(zip(ann[i[:3]], j[:3])))
        pose = world.ego.world_T_ego(t)
        e_c = pose[:3, :3] @ [spec.ego_rear_m + length / 2, 0, height / 2] + pose[:3, 3]
        e_yaw = np.array([math.atan2(pose[1, 0], pose[0, 0])])
        i, j = overlapping_pairs(e_c[None], e_yaw, e_half, c, yaw, h)
        assert i.size == 0, (t, j[:3])
        near = np.linalg.norm(c[ann, :2] - e_c[:2], axis=1) < 30.0
        checked += int(near.sum())
    assert checked > 31 * 10


def test_world_content_and_ranges():
    """Speeds, yaw rates and sizes within the stated ranges; all kinds of road users present;
    traffic in both directions of both street axes; some vehicles turning."""
    turning_cars = turning_large = 0
    for rig, seed in (("av2", 0), ("truck", 1), ("av2", 2), ("av2", 3)):
        world = build_world(rig, 5, seed, scenario="urban")
        v = world.vehicles
        assert (v.instance_id == np.arange(1, v.size + 1)).all()
        speed = np.hypot(v.velocity_mps[:, 0], v.velocity_mps[:, 1])
        length = 2 * v.half_size_m[:, 0]
        w = v.yaw_rate_rps
        parked = np.arange(v.size) < world.num_parked
        assert world.num_parked >= 30
        assert (speed[parked] == 0).all() and (w[parked] == 0).all()
        assert set(v.category[parked].tolist()) <= VEHICLES
        mov = ~parked
        assert (speed[mov] > 0).all()
        cat = v.category
        car, large = mov & (cat == CAR), mov & np.isin(cat, list(LARGE))
        ped, cyc = mov & (cat == PED), mov & (cat == CYC)
        assert car.sum() >= 30 and large.sum() >= 1 and ped.sum() >= 8 and cyc.sum() >= 2
        assert ((speed[car] >= 3.0) & (speed[car] <= 15.0)).all()
        assert (np.abs(w[car]) <= 0.6 + 1e-12).all()
        assert ((speed[large] >= 4.0) & (speed[large] <= 11.0)).all()
        assert ((length[large] >= 8.0) & (length[large] <= 12.0)).all()
        assert (np.abs(w[large]) <= 0.6 + 1e-12).all()
        assert ((speed[cyc] >= 4.0) & (speed[cyc] <= 7.0)).all()
        assert ((speed[ped] >= 1.0) & (speed[ped] <= 1.8)).all() and (w[ped] == 0).all()
        turning_cars += int((w[car] != 0).sum())
        turning_large += int((w[large] != 0).sum())
        assert (w[car] != 0).sum() >= 2 and (np.abs(w[car][w[car] != 0]) >= 0.2).all()
        assert (w[car] > 0).any() or (w[car] < 0).any()
        # directions relative to the city grid: both ways along both street axes
        city_yaw = math.atan2(world.world_T_city[1, 0], world.world_T_city[0, 0])
        straight = car & (w == 0)
        heading = np.arctan2(v.velocity_mps[straight, 1], v.velocity_mps[straight, 0]) - city_yaw
        quadrant = np.round(heading / (0.5 * math.pi)).astype(int) % 4
        assert set(quadrant.tolist()) == {0, 1, 2, 3}
        # the ego's neighbourhood is busy
        near = np.hypot(*(v.center_m[:, :2] - world.ego.world_T_ego(0.0)[:2, 3]).T) < 40.0
        assert (near & mov).sum() >= 12 and (near & parked).sum() >= 4
    assert turning_cars >= 8 and turning_large >= 1


def test_fast_ray_caster_matches_reference_on_turning_boxes():
    world = build_world("av2", 2, 4, scenario="urban")
    b = world.boxes
    turning = np.flatnonzero(b.yaw_rate_rps != 0)
    assert turning.size >= 4
    hit_turning = 0
    for k, t0, sl, group in ((0, 0.0, slice(0, 1800, 12), 4), (1, 0.1, slice(300, 1500, 9), 32)):
        rays, _ = lidar_rays(world, k, t0)
        sub = RayBundle(rays.time_s[sl], rays.origin_m[sl], rays.azimuth_rad[sl],
                        rays.elevation_rad)
        fast = cast_rays(sub, b, max_range_m=110.0, group=group)
        ref = cast_rays_reference(sub, b, max_range_m=110.0)
        np.testing.assert_array_equal(fast.firing, ref.firing)
        np.testing.assert_array_equal(fast.beam, ref.beam)
        np.testing.assert_array_equal(fast.box, ref.box)
        np.testing.assert_allclose(fast.range_m, ref.range_m, rtol=0, atol=1e-9)
        hit_turning += int(np.isin(ref.box, turning).sum())
    assert hit_turning >= 100


def _check_frame_gt(scene, world, i: int, min_turning_points: int = 100) -> None:
    """Static points: pose flow and undistorted == points. Object points: on their box at their
    firing time; flow and undistorted from the box's rigid CTRV motion (recomputed here)."""
    T = scene.sensor_period_s
    f = scene.frames[i]
    t_i = i * T
    inst = f.gt.instance_id
    static = inst == 0
    assert (static | ~f.ground_mask).all()
    np.testing.assert_allclose(f.gt.flow[static], pose_flow(f.points, f.ego_next_T_ego)[static],
                               atol=1e-4)
    np.testing.assert_array_equal(f.gt.undistorted[static], f.points[static])
    parked = (inst > 0) & (inst <= world.num_parked)
    assert parked.sum() > 50
    np.testing.assert_allclose(f.gt.flow[parked], pose_flow(f.points, f.ego_next_T_ego)[parked],
                               atol=1e-4)
    np.testing.assert_allclose(f.gt.undistorted[parked], f.points[parked], atol=1e-5)

    b = world.boxes
    obj = np.flatnonzero(inst > 0)
    k = world.num_static + inst[obj] - 1
    assert (b.instance_id[k] == inst[obj]).all()
    assert (b.category[k] == f.gt.category[obj]).all()
    tau = t_i + f.lidar_dt_s[obj].astype(np.float64)
    t_end = t_i + float(f.lidar_dt_s.max())
    p_w = to_world(f)[obj]
    c, yaw = ctrv_pose(b, k, tau)
    q = body(p_w, c, yaw)
    outside = np.linalg.norm(np.maximum(np.abs(q) - b.half_size_m[k], 0.0), axis=1)
    assert (outside < TOL).all()  # every object point lies on its box at its own firing time
    ego_T_world = inv_se3(f.world_T_ego)
    next_T_world = inv_se3(world.ego.world_T_ego(t_i + T))
    c1, yaw1 = ctrv_pose(b, k, tau + T)
    moved = from_body(q, c1, yaw1)
    flow = moved @ next_T_world[:3, :3].T + next_T_world[:3, 3] - f.points[obj]
    np.testing.assert_allclose(f.gt.flow[obj], flow, atol=1e-4)
    c2, yaw2 = ctrv_pose(b, k, np.full(obj.size, t_end))
    und = from_body(q, c2, yaw2) @ ego_T_world[:3, :3].T + ego_T_world[:3, 3]
    np.testing.assert_allclose(f.gt.undistorted[obj], und, atol=1e-4)
    # the test has teeth: on turning boxes the linear model (velocity at the firing time) is off
    turn = b.yaw_rate_rps[k] != 0
    assert turn.sum() >= min_turning_points
    w = b.yaw_rate_rps[k][turn]
    v_tau = b.velocity_mps[k][turn]
    ang = w * (tau[turn] - 0.0)
    v_tau = np.stack([np.cos(ang) * v_tau[:, 0] - np.sin(ang) * v_tau[:, 1],
                      np.sin(ang) * v_tau[:, 0] + np.cos(ang) * v_tau[:, 1], v_tau[:, 2]], 1)
    linear = p_w[turn] + v_tau * (t_end - tau[turn])[:, None]
    linear = linear @ ego_T_world[:3, :3].T + ego_T_world[:3, 3]
    assert np.abs(linear - und[turn]).max() > 0.03


def test_ground_truth_is_exact_rigid_motion(av2_urban):
    world = build_world("av2", 2, 0, scenario="urban")
    for i in range(len(av2_urban)):
        _check_frame_gt(av2_urban, world, i)
    # a turning box really is distorted: its undistorted points differ from the raw ones
    f = av2_urban.frames[0]
    k = world.num_static + f.gt.instance_id - 1
    turn = (f.gt.instance_id > 0) & (world.boxes.yaw_rate_rps[np.maximum(k, 0)] != 0)
    assert np.linalg.norm(f.gt.undistorted[turn] - f.points[turn], axis=1).max() > 0.3


def test_static_points_lie_on_structures(av2_urban):
    world = build_world("av2", 2, 0, scenario="urban")
    st = world.static
    rng = np.random.default_rng(0)
    for f in av2_urban.frames:
        p_w = to_world(f)
        assert np.abs(p_w[f.ground_mask, 2]).max() < TOL
        idx = np.flatnonzero(~f.ground_mask & (f.gt.instance_id == 0))
        pick = rng.choice(idx, min(1500, idx.size), replace=False)
        best = np.full(pick.size, np.inf)
        for j0 in range(0, st.size, 200):
            j = np.arange(j0, min(st.size, j0 + 200))
            rel = p_w[pick][:, None] - st.center_m[j][None]
            cs, sn = np.cos(st.yaw_rad[j]), np.sin(st.yaw_rad[j])
            loc = np.stack([cs * rel[..., 0] + sn * rel[..., 1], -sn * rel[..., 0] + cs * rel[..., 1],
                            rel[..., 2]], -1)
            d = np.linalg.norm(np.maximum(np.abs(loc) - st.half_size_m[j][None], 0), axis=-1)
            best = np.minimum(best, d.min(axis=1))
        assert (best < TOL).all()


@pytest.mark.parametrize("rig", ["av2", "truck"])
def test_both_rigs_at_20_hz(rig):
    scene = simulate(rig, frames=2, seed=1, sensor_hz=20.0, scenario="urban", column_scale=0.12)
    world = build_world(rig, 2, 1, sensor_hz=20.0, scenario="urban")
    T = scene.sensor_period_s
    assert T == pytest.approx(0.05)
    n_lidars = len(RIGS[rig].lidars)
    for i, f in enumerate(scene.frames):
        assert f.timestamp_ns == 1_700_000_000_000_000_000 + round(i * T * 1e9)
        assert set(np.unique(f.lidar_id)) == set(range(1, n_lidars + 1))
        assert 0.0 <= f.lidar_dt_s.min() and f.lidar_dt_s.max() < T
        assert f.lidar_dt_s.max() > 0.9 * T
        _check_frame_gt(scene, world, i, min_turning_points=10)
    # the ego is on a curve: it turns by yaw_rate · T per frame
    a, b = scene.frames
    yaw = [math.atan2(f.world_T_ego[1, 0], f.world_T_ego[0, 0]) for f in (a, b)]
    assert yaw[1] - yaw[0] == pytest.approx(0.15 * T, abs=1e-9)


def test_scene_attrs_and_eval_presets(tmp_path, av2_urban):
    truck = simulate("truck", frames=1, seed=0, scenario="urban", column_scale=0.05)
    highway = simulate("av2", frames=1, seed=0, column_scale=0.05)
    for scene, scenario, preset in ((av2_urban, "urban", "av2"), (truck, "urban", "highway"),
                                    (highway, "highway", "highway")):
        rig = RIGS[scene.attrs["rig"]]
        assert scene.attrs["scenario"] == scenario and scene.attrs["eval_preset"] == preset
        for key in ("source", "seed", "ego_speed_mps", "sensor_hz", "rolling_shutter"):
            assert key in scene.attrs
        origins = json.loads(scene.attrs["lidar_origins_m"])
        assert origins == {str(k + 1): list(l.position_m) for k, l in enumerate(rig.lidars)}
        ids = {str(v) for f in scene.frames for v in np.unique(f.lidar_id)}
        assert ids == set(origins)
    assert av2_urban.attrs["ego_speed_mps"] == 8.0
    assert av2_urban.attrs["ego_T_up_lidar_t"] == [1.35, 0.0, 2.0]
    cfg = get_preset(None, av2_urban)
    assert cfg.name == "av2" and cfg.ego_box_min[2] == pytest.approx(0.0)
    assert get_preset(None, truck).name == "highway"
    back = read_scene(write_scene(av2_urban, tmp_path / "urban.h5"))
    assert back.attrs["scenario"] == "urban"
    assert json.loads(back.attrs["lidar_origins_m"]) == json.loads(av2_urban.attrs["lidar_origins_m"])
    assert get_preset(None, back).ego_box_max == pytest.approx(cfg.ego_box_max)


def test_ego_yaw_rate_option():
    world = build_world("av2", 2, 0, scenario="urban", options=SimOptions(ego_yaw_rate_rps=-0.2))
    assert world.ego.yaw_rate_rps == -0.2 and world.ego.speed_mps == 8.0
    assert build_world("av2", 2, 0, scenario="urban").ego.yaw_rate_rps == 0.15
    assert build_world("av2", 2, 0).ego.yaw_rate_rps == 0.0  # the highway default is unchanged
    fast = build_world("av2", 2, 0, scenario="urban", ego_speed_mps=12.0)
    assert fast.ego.speed_mps == 12.0


def test_full_resolution_point_count():
    f = simulate("av2", frames=1, seed=0, scenario="urban").frames[0]
    assert 95_000 <= f.num_points <= 115_200
    assert (f.gt.instance_id > 0).sum() > 10_000 and f.ground_mask.sum() > 10_000
