"""Estimators behind one interface: shapes, the baseline, recovery of a known motion, static scenes."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from himo_lib.estimators import REGISTRY, build_estimator, window
from himo_lib.geometry import se3
from himo_lib.pipeline import undistort_scene
from himo_lib.types import Frame, FrameGT, Scene

FAST_OPTIONS = {"nsfp": {"max_points": 1500, "max_iters": 40, "num_threads": 1}}


def _box_surface(rng, centre, size, n):
    """n points on the faces of an axis-aligned box (a crude car body)."""
    pts = rng.uniform(-0.5, 0.5, (n, 3)) * size
    face = rng.integers(0, 3, n)
    sign = rng.choice([-0.5, 0.5], n)
    pts[np.arange(n), face] = sign * np.asarray(size)[face]
    return pts + centre


def rigid_object_scene(velocity=(30.0, 0.0), *, n_frames=3, period=0.1, ego_speed=20.0, seed=0,
                       two_lidars=True) -> Scene:
    """A box 4.5 × 1.9 × 1.5 m moving at ``velocity`` (world, m/s) past a static wall and poles,
    seen by two LiDARs half a period apart (the object appears twice), ego driving along x."""
    rng = np.random.default_rng(seed)
    v = np.array([*velocity, 0.0])
    wall = np.c_[rng.uniform(-20, 20, 1500), np.full(1500, -8.0), rng.uniform(0.2, 3.0, 1500)]
    poles = np.concatenate([np.c_[np.full(80, x) + rng.normal(0, 0.05, 80), np.full(80, 6.0),
                                  rng.uniform(0.2, 4, 80)] for x in (-12, -3, 9, 17)])
    frames = []
    for i in range(n_frames):
        t0 = i * period
        ego = np.array([ego_speed * t0, 0.0, 0.0])
        n_obj = 600
        dt_obj = np.where(np.arange(n_obj) < n_obj // 2, 0.02, 0.02 + period / 2) if two_lidars \
            else rng.uniform(0.0, period * 0.2, n_obj)
        body = _box_surface(rng, np.zeros(3), (4.5, 1.9, 1.5), n_obj)
        centre0 = np.array([8.0, 2.0, 0.9]) + v * t0
        obj_world = body + centre0 + v[None] * dt_obj[:, None]
        stat_world = np.r_[wall, poles] + [ego[0] * 0, 0, 0]
        dt_stat = rng.uniform(0, period * 0.9, len(stat_world))
        # ego-motion compensated: express world points in the ego frame at the sweep start
        pts = np.r_[obj_world, stat_world] - ego
        dt = np.r_[dt_obj, dt_stat]
        n = len(pts)
        flow = np.full((n, 3), [-ego_speed * period, 0.0, 0.0])
        flow[:n_obj] += v * period
        frames.append(Frame.build(
            timestamp_ns=int(round(t0 * 1e9)), points=pts, lidar_dt_s=dt,
            lidar_id=np.r_[np.where(dt_obj < 0.04, 1, 2), np.ones(len(stat_world))],
            world_T_ego=se3(translation=ego), ground_mask=np.zeros(n, bool),
            gt=FrameGT(flow=flow, flow_is_valid=np.ones(n, bool),
                       instance_id=np.r_[np.ones(n_obj), np.zeros(len(stat_world))],
                       category=np.r_[np.full(n_obj, 19), np.zeros(len(stat_world))])))
    return Scene(frames=tuple(frames), sensor_period_s=period, scene_id="rigid")


@pytest.fixture(scope="module")
def small_sim():
    from himo_lib.sim import simulate

    sc = simulate(rig="av2", frames=3, seed=2)
    # keep the tests fast: only points within 30 m
    frames = []
    for f in sc.frames:
        m = np.hypot(f.points[:, 0], f.points[:, 1]) < 30
        frames.append(Frame.build(timestamp_ns=f.timestamp_ns, points=f.points[m], lidar_dt_s=f.lidar_dt_s[m],
                                  lidar_id=f.lidar_id[m], world_T_ego=f.world_T_ego,
                                  ground_mask=f.ground_mask[m], ego_next_T_ego=f.ego_next_T_ego,
                                  gt=FrameGT(f.gt.flow[m], f.gt.flow_is_valid[m], f.gt.instance_id[m],
                                             f.gt.category[m])))
    return Scene(frames=tuple(frames), sensor_period_s=sc.sensor_period_s)


@pytest.mark.parametrize("name", sorted(REGISTRY))
def test_every_estimator_runs_and_returns_the_right_shapes(name, small_sim, tmp_path):
    pytest.importorskip("torch") if name == "nsfp" else None
    options = dict(FAST_OPTIONS.get(name, {}))
    if name == "file":  # another model's flow in the scene file: here the GT flow under a result key
        import h5py

        from himo_lib.io.h5 import write_scene

        path = write_scene(small_sim, tmp_path / "s.h5")
        with h5py.File(path, "r+") as h:
            for f in small_sim.frames:
                h[f.key].create_dataset("model_flow", data=f.gt.flow.astype(np.float32))
        options = {"path": str(path), "flow_key": "model_flow"}
    est = build_estimator(name, **options)
    assert est.name == name
    for i in (0, len(small_sim) - 1):  # first (no previous) and last (no next) frame
        out = est.estimate(window(small_sim, i))
        n = small_sim.frames[i].num_points
        assert out.residual_flow.shape == (n, 3) and out.residual_flow.dtype == np.float32
        assert out.dynamic.shape == (n,) and out.dynamic.dtype == bool
        assert np.isfinite(out.residual_flow).all()


def test_none_gives_zero_residual(small_sim):
    res = undistort_scene(small_sim, "none")
    for r in res.frames:
        assert not r.flow_est.any() and not r.comp_dis.any() and not r.dynamic.any()


@pytest.mark.parametrize("velocity", [(30.0, 0.0), (-25.0, 0.0), (45.0, 3.0), (15.0, -2.0)])
@pytest.mark.parametrize("name", ["rigid", "rigid-da"])
def test_default_recovers_a_known_rigid_motion_within_2_percent(velocity, name):
    scene = rigid_object_scene(velocity)
    est = build_estimator(name)
    v = np.array([*velocity, 0.0])
    for i in range(len(scene)):  # centred, first and last (backward) windows
        out = est.estimate(window(scene, i))
        obj = scene.frames[i].gt.instance_id == 1
        got = out.residual_flow[obj].mean(axis=0) / scene.sensor_period_s
        assert np.linalg.norm(got - v) <= 0.02 * np.linalg.norm(v), (i, got)
        assert out.dynamic[obj].mean() > 0.95
        # the static wall and poles stay static
        assert not out.residual_flow[~obj].any()


def test_highway_speed_beyond_the_icp_flow_cap():
    # ICP-Flow silently caps at 16.7 m/s; 45 m/s oncoming must still be found
    scene = rigid_object_scene((-45.0, 0.0))
    out = build_estimator("rigid").estimate(window(scene, 1))
    obj = scene.frames[1].gt.instance_id == 1
    np.testing.assert_allclose(out.residual_flow[obj].mean(axis=0)[:2] / 0.1, [-45.0, 0.0], atol=0.9)


@settings(max_examples=8, deadline=None)
@given(st.integers(0, 10_000), st.floats(0.0, 30.0))
def test_static_scene_stays_unchanged(seed, ego_speed):
    scene = rigid_object_scene((0.0, 0.0), seed=seed, ego_speed=ego_speed)
    res = undistort_scene(scene, "rigid")
    for f, r in zip(scene.frames, res.frames):
        np.testing.assert_array_equal(r.points_undistorted, f.points)


def test_unknown_option_is_a_config_error():
    from himo_lib.errors import ConfigError

    with pytest.raises(ConfigError, match="unknown option"):
        build_estimator("rigid", voxel=1.0)


def test_ground_is_fitted_when_the_input_has_no_mask():
    from himo_lib.sim import simulate

    sc = simulate(rig="av2", frames=2, seed=4)
    f = sc.frames[0]
    from himo_lib.ground import ground_mask_grid

    m = ground_mask_grid(f.points)
    tp = (m & f.ground_mask).sum()
    # the simulator's boxes reach down to z = 0, so their lowest 0.2 m count as "ground" here
    assert tp / m.sum() > 0.8 and tp / f.ground_mask.sum() > 0.95
    # objects in far lanes whose surrounding road is hidden by nearer traffic can be swallowed
    # (the opening needs some ground return within its window): a small, known fraction
    high = (np.hypot(f.points[:, 0], f.points[:, 1]) < 40) & (f.points[:, 2] > 0.3)
    assert m[high].mean() < 0.01


def test_height_above_ground_is_the_mask_s_measure():
    """ground_mask_grid is height_above_ground < height_m; far or non-finite points are +inf."""
    from himo_lib.ground import ground_mask_grid, height_above_ground
    from himo_lib.sim import simulate

    f = simulate(rig="av2", frames=1, seed=4, scenario="urban").frames[0]
    p = np.concatenate([f.points, [[500.0, 0.0, 0.0], [1.0, 1.0, np.nan]]]).astype(np.float32)
    h = height_above_ground(p)
    for cut in (0.1, 0.2, 0.5):
        assert np.array_equal(ground_mask_grid(p, height_m=cut), h < cut)
    assert np.isinf(h[-2:]).all()
    road = f.ground_mask
    assert np.abs(h[:-2][road]).max() < 0.1  # the simulator's road is flat: it sits on the fit
    assert np.median(h[:-2][~road & (f.points[:, 2] > 1.0)]) > 1.0


def _height_with_filled_raster(p, cell_m=0.5, window_m=10.0, max_range_m=150.0, wide_window_m=40.0,
                               step_m=0.8):
    """The grid ground fit written plainly: both openings filled everywhere (holes from the
    nearest surface cell, as the fit did before 2026-12-24), compared on whole rasters."""
    from scipy import ndimage

    def opening(z, k):
        er = ndimage.minimum_filter(z, size=k, mode="nearest")
        ok = np.isfinite(er)
        sur = ndimage.maximum_filter(np.where(ok, er, -np.inf), size=k, mode="nearest")
        sur = np.where(ok & np.isfinite(sur), sur, np.nan)
        if np.isnan(sur).any() and (~np.isnan(sur)).any():
            idx = ndimage.distance_transform_edt(np.isnan(sur), return_distances=False, return_indices=True)
            sur = sur[tuple(idx)]
        return sur

    p = np.asarray(p, np.float64)
    out = np.full(len(p), np.inf)
    near = (np.hypot(p[:, 0], p[:, 1]) <= max_range_m) & np.isfinite(p[:, 2])
    q = p[near]
    ij = np.floor((q[:, :2] - q[:, :2].min(axis=0)) / cell_m).astype(np.int64)
    shape = tuple(ij.max(axis=0) + 1)
    zmin = np.full(shape, np.inf)
    np.minimum.at(zmin, (ij[:, 0], ij[:, 1]), q[:, 2])
    surface = opening(zmin, max(3, int(round(window_m / cell_m)) | 1))
    if wide_window_m > 0:
        z = np.pad(zmin, ((0, -shape[0] % 4), (0, -shape[1] % 4)), constant_values=np.inf)
        coarse = z.reshape(z.shape[0] // 4, 4, z.shape[1] // 4, 4).min(axis=(1, 3))
        wide = opening(coarse, max(3, int(round(wide_window_m / (4 * cell_m))) | 1))
        wide = np.kron(wide, np.ones((4, 4)))[:shape[0], :shape[1]]
        surface = np.where(surface - wide > step_m, wide, surface)
    out[near] = q[:, 2] - surface[ij[:, 0], ij[:, 1]]
    return out


def test_height_above_ground_equals_the_fit_on_filled_rasters():
    """The fit reads its rasters only at cells with returns (their holes are not filled): the same
    heights, bit for bit, as the plain fit on filled rasters — on city and highway frames of both
    rigs, with and without the occlusion check, and on a cloud with wide empty gaps."""
    from himo_lib.ground import height_above_ground
    from himo_lib.sim import simulate

    rng = np.random.default_rng(3)
    gaps = rng.uniform(-60, 60, (6000, 3))
    gaps = gaps[(np.abs(gaps[:, 0]) < 8) | (np.abs(gaps[:, 1]) > 45)]  # a road and two far strips
    gaps[:, 2] = rng.normal(0.0, 0.05, len(gaps)) + np.where(rng.random(len(gaps)) < 0.1, 1.5, 0.0)
    clouds = [simulate(rig=rig, frames=1, seed=1, scenario=sc).frames[0].points
              for sc in ("highway", "urban") for rig in ("av2", "truck")] + [gaps]
    for p in clouds:
        for kw in ({}, {"wide_window_m": 0.0}, {"cell_m": 0.3, "window_m": 6.0}):
            assert np.array_equal(height_above_ground(p, **kw), _height_with_filled_raster(p, **kw)), kw


def test_compiled_ground_fit_equals_its_numpy_twin():
    """The ground fit's compiled rasterisation, coarse raster and lookups against the NumPy code
    (``_height_numpy``): the same heights bit for bit, on simulated frames, a cloud with
    non-finite and far points, one point, and nothing in range."""
    from himo_lib import ground as G
    from himo_lib.estimators import _kernels as K
    from himo_lib.sim import simulate

    if K.numba is None:
        pytest.skip("numba is not installed")
    rng = np.random.default_rng(8)
    odd = rng.uniform(-200, 200, (3000, 3))
    odd[:10, 2] = np.nan
    odd[10:20, 0] = np.inf
    odd[20:30] = [150.0, 0.0, 0.3]  # exactly at the range limit
    clouds = [simulate(rig=rig, frames=1, seed=2, scenario=sc).frames[0].points
              for sc in ("highway", "urban") for rig in ("av2", "truck")]
    clouds += [odd, np.array([[1.0, 2.0, 0.1]]), np.array([[500.0, 0.0, 0.0]])]
    for p in clouds:
        p64 = np.ascontiguousarray(p, np.float64)
        for kw in ({}, {"wide_window_m": 0.0}, {"cell_m": 0.3, "window_m": 6.0}):
            args = (kw.get("cell_m", 0.5), kw.get("window_m", 10.0), 150.0, kw.get("wide_window_m", 40.0), 0.8)
            got = G._height_compiled(K, p64, *args)
            assert np.array_equal(got, G._height_numpy(p64, *args)), (len(p), kw)
    with K.use_backend("numpy"):
        ref = G.height_above_ground(clouds[0])
    assert np.array_equal(G.height_above_ground(clouds[0]), ref)


def test_twist_transform_is_the_exponential_of_the_velocity_field():
    from himo_lib.estimators.rigid import Twist, twist_transform
    from himo_lib.geometry import se3_exp

    c = np.array([12.0, -3.0, 0.8])
    for w in (0.0, 0.4, -0.6, 1e-12):
        m = Twist(np.array([8.0, 1.5, 0.0]), w, c)
        v0 = m.velocity(np.zeros((1, 3)))[0]  # linear velocity of the body point at the origin
        exp = se3_exp(np.array([0.0, 0.0, w * 0.1]), v0 * 0.1)
        np.testing.assert_allclose(twist_transform(m, 0.1), exp, atol=1e-9)
        np.testing.assert_allclose(twist_transform(m, 0.05) @ twist_transform(m, 0.05),
                                   twist_transform(m, 0.1), atol=1e-9)
        # the centre moves with velocity v at first order
        step = twist_transform(m, 1e-4)
        np.testing.assert_allclose((step[:3, :3] @ c + step[:3, 3] - c) / 1e-4, m.v, atol=1e-3)


@pytest.fixture(scope="module")
def urban_scene():
    from himo_lib.sim import simulate

    return simulate(rig="av2", frames=3, seed=1, scenario="urban", column_scale=0.5)


def _turning_mpe(scene, result, min_rps=0.2):
    """Mean MPE against the exact target over objects turning at >= min_rps (GT Kabsch yaw rate)."""
    from himo_lib.compensation import next_T_cur, residual_from_full_flow
    from himo_lib.estimators.simple import fit_rigid
    from himo_lib.metrics import get_preset, instance_scores

    cfg = get_preset(None, scene).with_(target="exact")
    scores = instance_scores(scene, {f.key: f.comp_dis for f in result.frames}, cfg)
    out = []
    for s in scores:
        i = next(k for k, f in enumerate(scene.frames) if f.key == s.frame)
        f = scene.frames[i]
        rows = np.nonzero(f.gt.instance_id == s.instance_id)[0]
        r = residual_from_full_flow(f, f.gt.flow, next_T_cur(scene, i))
        m = fit_rigid(f.points[rows], f.points[rows].astype(np.float64) + r[rows])
        if abs(np.arctan2(m[1, 0], m[0, 0])) / scene.sensor_period_s >= min_rps:
            out.append(s.mpe)
    return out


def test_rotation_aware_gt_beats_the_linear_oracle_on_turning_objects(urban_scene):
    """On the exact target (each point where the body is at the sweep's end), moving points of a
    turning object along its screw beats the paper's linear D = F/T·ΔT, with the same GT flow."""
    rot = undistort_scene(urban_scene, "gt", rotation_aware=True)
    lin = undistort_scene(urban_scene, "gt", rotation_aware=False)
    mr, ml = _turning_mpe(urban_scene, rot), _turning_mpe(urban_scene, lin)
    assert len(mr) >= 3, "the urban preset must contain turning objects"
    assert np.mean(mr) < 0.5 * np.mean(ml), (np.mean(mr), np.mean(ml))
    assert np.mean(mr) < 0.005


def test_rigid_in_the_city_finds_turning_movers_with_their_yaw_rate(urban_scene):
    from himo_lib.metrics import evaluate_scene

    est = build_estimator("rigid")
    rates = []
    for i in range(len(urban_scene)):
        out = est.estimate(window(urban_scene, i))
        for m in out.motion.transforms:
            rates.append(abs(np.arctan2(m[1, 0], m[0, 0])) / urban_scene.sensor_period_s)
    assert max(rates) > 0.15, "no yaw rate found on a scene with cars turning at 0.25-0.6 rad/s"
    res = undistort_scene(urban_scene, build_estimator("rigid"))
    base = evaluate_scene(urban_scene).reference["Total"]
    got = evaluate_scene(urban_scene, {f.key: f.comp_dis for f in res.frames}).reference["Total"]
    assert got["cde"] < 0.4 * base["cde"] and got["mpe"] < 0.3 * base["mpe"], (got, base)


def test_a_car_sliding_along_its_own_side_is_found_on_the_first_frame():
    """A car passing broadside 6 m from the sensor at 10 m/s, in the first frame of a city scene
    (no motion prior yet): each sweep samples a different part of its side, so the votes form a
    ridge along it and the centre offsets are off; the sweep along its long axis finds it. With the
    sweep off it is left static (the reason the sweep exists)."""
    from himo_lib.compensation import next_T_cur, residual_from_full_flow
    from himo_lib.sim import simulate

    scene = simulate(rig="av2", frames=5, seed=1, scenario="urban")
    f = scene.frames[0]
    obj = f.gt.instance_id == 169
    centre = f.points[obj].mean(axis=0)
    r_gt = residual_from_full_flow(f, f.gt.flow, next_T_cur(scene, 0))[obj]
    assert obj.sum() > 1000 and np.hypot(*centre[:2]) < 8 and np.linalg.norm(r_gt.mean(axis=0)) > 0.9
    errs = {}
    for sweep in (True, False):
        out = build_estimator("rigid", axis_sweep=sweep).estimate(window(scene, 0))
        err = np.linalg.norm(out.residual_flow[obj] - r_gt, axis=1).mean()
        errs[sweep] = err / np.linalg.norm(r_gt, axis=1).mean()
    assert errs[True] < 0.45 and errs[False] > 0.9, errs


def _without_ground(scene: Scene) -> Scene:
    return Scene(frames=tuple(f.with_(ground_mask=None) for f in scene.frames),
                 sensor_period_s=scene.sensor_period_s, scene_id=scene.scene_id, attrs=scene.attrs)


def test_the_lowest_slab_of_a_moving_object_moves_with_it():
    """rigid step 14: the points the ground fit takes from a moving car (its lowest 0.2 m) get the
    car's motion; nothing else changes, and the road itself is left alone."""
    from himo_lib.pipeline import estimate_flows
    from himo_lib.sim import simulate

    truth = simulate("av2", frames=3, seed=2, scenario="urban")
    scene = _without_ground(truth)
    on, off = build_estimator("rigid"), build_estimator("rigid", ground_rescue_m=0)
    got = [ff.estimate for ff in estimate_flows(scene, on)]
    ref = [ff.estimate for ff in estimate_flows(scene, off)]
    added = same = tried = 0
    for f, a, b in zip(truth.frames, got, ref):
        new = a.dynamic & ~b.dynamic
        assert not (b.dynamic & ~a.dynamic).any()
        np.testing.assert_array_equal(a.residual_flow[~new], b.residual_flow[~new])
        assert not (f.ground_mask[new]).any()  # the road is never moved (a flat one, here)
        # each added point moves with the object it joined, and is that object's point in truth
        obj = a.motion.cluster[new]
        assert (obj >= 0).all()
        m = a.motion.transforms[obj]
        p = f.points[new].astype(np.float64)
        want = np.einsum("rij,rj->ri", m[:, :3, :3], p) + m[:, :3, 3] - p
        np.testing.assert_allclose(a.residual_flow[new], want, atol=1e-5)
        # ... of the object the estimator found moving (where it found a real one: a part of a
        # wall taken for a mover takes its own lowest slab along, the same mistake)
        inst = f.gt.instance_id
        for k in np.unique(obj):
            found = np.unique(inst[(a.motion.cluster == k) & ~new])
            if found.max() > 0:
                tried += int((obj == k).sum())
                same += int(np.isin(inst[new][obj == k], found[found > 0]).sum())
        added += int(new.sum())
    assert added == on.stats["rescued"] > 200
    assert tried > 0.5 * added and same >= 0.95 * tried


def test_no_rescue_with_an_input_ground_mask():
    """With the input's ground mask (a map's, trusted) the estimator has no fitted surface: it
    moves none of those points."""
    from himo_lib.sim import simulate

    scene = simulate("av2", frames=2, seed=2, scenario="urban")
    est = build_estimator("rigid")
    for i in range(len(scene)):
        e = est.estimate(window(scene, i))
        assert not (e.dynamic & scene.frames[i].ground_mask).any()
    assert est.stats.get("rescued", 0) == 0 and est.stats["moving"] > 0


def test_rigid_state_carried_to_a_fresh_estimator_continues_the_run_exactly():
    """A stream resumed on another replica (services.grpc.session_redis) hands rigid's motion
    priors over with ``carry_state`` / ``restore_state``: a fresh estimator given the state of
    frame k−1 and copies of the frames estimates frame k exactly as the uninterrupted run, and
    without the state it does not (the priors matter on these scenes, so the test can fail)."""
    import copy

    from himo_lib.estimators.base import CarriesState
    from himo_lib.pipeline import estimate_flows
    from himo_lib.sim import simulate

    for scenario in ("urban", "highway"):
        sc = simulate(rig="av2", frames=4, seed=1, scenario=scenario, column_scale=0.02)
        run = build_estimator("rigid")
        assert isinstance(run, CarriesState)
        states = {}
        flows = estimate_flows(sc, run, on_frame=lambda ff: states.__setitem__(
            ff.index, run.carry_state(sc.frames[ff.index])))
        assert all(states[i] for i in states), "every frame has moving objects to carry"
        copies = Scene(frames=tuple(copy.deepcopy(f) for f in sc.frames), sensor_period_s=sc.sensor_period_s)
        differs = 0
        for k in range(1, len(sc)):
            fresh = build_estimator("rigid")
            fresh.restore_state(copies.frames[k - 1], states[k - 1])
            got = fresh.estimate(window(copies, k))
            np.testing.assert_array_equal(got.residual_flow, flows[k].estimate.residual_flow)
            np.testing.assert_array_equal(got.dynamic, flows[k].estimate.dynamic)
            alone = build_estimator("rigid").estimate(window(copies, k)).residual_flow
            differs += not np.array_equal(alone, flows[k].estimate.residual_flow)
        assert differs >= 1, scenario
    est = build_estimator("rigid")
    assert est.carry_state(sc.frames[0]) is None  # never estimated by this one
    with pytest.raises(ValueError, match="whole number"):
        est.restore_state(sc.frames[0], b"\0" * 12)
