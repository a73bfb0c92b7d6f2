"""Rolling-shutter multi-LiDAR simulator: :func:`simulate` builds a :class:`~himo_lib.types.Scene`
with exact ground truth for HiMo (paper Sec. III "Non-ego Motion Distortion").

Two scenarios: ``"highway"`` (the default: a straight multi-lane highway, :mod:`.traffic`) and
``"urban"`` (city blocks, a 4-way intersection, parked cars, turning traffic, cyclists and
pedestrians, :mod:`.urban`). Boxes move at constant speed with a constant yaw rate (CTRV); on the
highway every yaw rate is zero.

Each beam is ray-cast at its own firing time from the LiDAR's position at that time, against the
ground plane z = 0, static structures and moving boxes posed (centre and yaw) at that same time.
Frame ``i`` (reference time ``t_i = i·T``) then stores, as AV2 does, points that are ego-motion
compensated to ``t_i`` but still carry the other objects' motion:

* ``points = inv(world_T_ego(t_i)) · p_w`` for world hit ``p_w`` (float32);
* ``lidar_dt_s = firing time − t_i`` in ``[0, T)``; ``lidar_id`` = rig index + 1;
* ``ego_next_T_ego = inv(world_T_ego(t_{i+1})) @ world_T_ego(t_i)`` on every frame (last included);
* ``gt.flow`` = full flow over one period: ``inv(world_T_ego(t_{i+1})) · (p_w + v·T) − p`` with
  ``v`` the world velocity of the surface hit (0 for ground and structures, i.e. pure pose flow);
* ``gt.undistorted = p + R_ego(t_i)ᵀ · v · (max_dt − lidar_dt)``: the surface point at the sweep's
  last firing time ``t_i + max_dt`` (max over the whole frame), in the ego frame at ``t_i``.
  For a straight ego path this equals HiMo's ``p + r / T · (max_dt − dt)`` with
  ``r = flow − pose_flow`` (reference-method.md §2.1) exactly.

For a point hit at firing time ``τ`` on a *turning* box (yaw rate ``w ≠ 0``, centre ``c(t)``, yaw
``ψ(t)``) both are exact rigid motions instead of the linear ones above: the point is fixed in the
box, ``q = Rz(ψ(τ))ᵀ (p_w − c(τ))``, so ``gt.flow`` maps ``c(τ+T) + Rz(ψ(τ+T)) q`` and
``gt.undistorted`` maps ``c(t_i + max_dt) + Rz(ψ(t_i + max_dt)) q`` (into the ego frames of
``t_{i+1}`` and ``t_i``). With ``w = 0`` the formulas above are used unchanged.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, fields

import numpy as np

from ..errors import ConfigError
from ..geometry import inv_se3
from ..types import Frame, FrameGT, Scene
from .raycast import RayBundle, cast_rays
from .rigs import RIGS, RigSpec
from .trajectory import EgoTrajectory
from .traffic import Boxes, Road, build_static_structures, build_traffic, rotate_xy
from .urban import Street, build_urban

__all__ = ["SimOptions", "World", "build_world", "lidar_rays", "render_frame", "simulate",
           "SCENARIOS", "eval_preset_for"]

#: Scenario names of :func:`simulate`.
SCENARIOS: tuple[str, ...] = ("highway", "urban")
#: Default ego speed and yaw rate of the urban scenario (m/s, rad/s): city driving on a gentle curve.
URBAN_EGO_SPEED_MPS = 8.0
URBAN_EGO_YAW_RATE_RPS = 0.15

log = logging.getLogger(__name__)

_GROUND_REFLECTIVITY = 0.1


@dataclass(frozen=True)
class SimOptions:
    """Simulator settings (the ``**options`` of :func:`simulate`); defaults work.

    Attributes:
        range_noise_m: standard deviation of the Gaussian range noise, metres (seeded).
        max_range_m: returns farther than this are dropped.
        rolling_shutter: False fires every ray at the sweep start (``lidar_dt = 0``): a broken,
            distortion-free variant for tests.
        ego_yaw_rate_rps: constant ego yaw rate, rad/s; None = the scenario's default (0 on the
            highway, whose road stays straight, so keep it small there; 0.15 in the city, whose
            streets are laid out along the chord of the ego's arc).
        lanes_per_direction, lane_width_m: highway cross-section (highway only).
        ego_lane: forward lane of the ego, 0 = next to the median (highway only).
        traffic_window_m: traffic fills ±this distance around the ego at every time.
        vehicle_gap_m: (min, max) bumper-to-bumper gap between consecutive same-lane vehicles
            (highway only).
        parking_fraction: share of the urban parking slots holding a parked car.
        pedestrians: pedestrians generated along the sidewalks near the ego (urban; those that
            would overlap anything are dropped), besides those on the crosswalks.
        cyclists: cyclists generated on the bike lanes (urban; likewise).
        intensity: also simulate an intensity channel.
        column_scale: multiplies every LiDAR's columns per revolution (< 1 for quick tests).
        timestamp_base_ns: ``timestamp_ns`` of frame 0.
        cull_group: firings per culling group of the ray caster.
    """

    range_noise_m: float = 0.015
    max_range_m: float = 110.0
    rolling_shutter: bool = True
    ego_yaw_rate_rps: float | None = None
    lanes_per_direction: int = 3
    lane_width_m: float = 3.7
    ego_lane: int = 1
    traffic_window_m: float = 80.0
    vehicle_gap_m: tuple[float, float] = (8.0, 45.0)
    intensity: bool = True
    column_scale: float = 1.0
    timestamp_base_ns: int = 1_700_000_000_000_000_000
    cull_group: int = 32
    parking_fraction: float = 0.6
    pedestrians: int = 24
    cyclists: int = 8

    @classmethod
    def from_kwargs(cls, **options) -> "SimOptions":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(options) - known)
        if unknown:
            raise ConfigError(f"unknown simulator option(s) {unknown}; valid: {sorted(known)}")
        opts = cls(**options)
        opts.check()
        return opts

    def check(self) -> None:
        if not self.range_noise_m >= 0:
            raise ConfigError(f"range_noise_m={self.range_noise_m!r} must be >= 0")
        if not self.max_range_m > 1:
            raise ConfigError(f"max_range_m={self.max_range_m!r} must be > 1 m")
        if not 1 <= self.lanes_per_direction <= 8:
            raise ConfigError(f"lanes_per_direction={self.lanes_per_direction!r} must be 1..8")
        if not 0 <= self.ego_lane < self.lanes_per_direction:
            raise ConfigError(f"ego_lane={self.ego_lane!r} must be in 0..{self.lanes_per_direction - 1}")
        if not self.lane_width_m >= 3.0:
            raise ConfigError(f"lane_width_m={self.lane_width_m!r} must be >= 3 m "
                              "(vehicles of neighbouring lanes would overlap)")
        lo, hi = self.vehicle_gap_m
        if not 2.0 <= lo <= hi:
            raise ConfigError(f"vehicle_gap_m={self.vehicle_gap_m!r} must be (min, max), 2 <= min <= max")
        if not self.column_scale > 0 or not self.cull_group >= 1:
            raise ConfigError("column_scale must be > 0 and cull_group >= 1")
        if not 0.0 <= self.parking_fraction <= 1.0:
            raise ConfigError(f"parking_fraction={self.parking_fraction!r} must be in 0..1")
        for name in ("pedestrians", "cyclists"):
            value = getattr(self, name)
            if int(value) != value or not 0 <= value <= 500:
                raise ConfigError(f"{name}={value!r} must be an integer in 0..500")


@dataclass(frozen=True, eq=False)
class World:
    """Everything :func:`render_frame` needs: the rig, the ego path and all boxes.

    ``boxes`` holds the static structures first (instance 0), then the annotated objects
    (instance 1..K): on the highway the vehicles; in the city the parked cars first
    (``num_parked`` of them, zero velocity), then the road users (vehicles, cyclists, pedestrians).
    ``road`` is the highway cross-section (None in the city); ``streets`` and ``world_T_city`` are
    the city grid (empty / None on the highway).
    """

    rig: RigSpec
    road: Road | None
    ego: EgoTrajectory
    boxes: Boxes
    num_static: int
    sensor_period_s: float
    num_frames: int
    seed: int
    options: SimOptions
    scenario: str = "highway"
    streets: tuple[Street, ...] = ()
    world_T_city: np.ndarray | None = None
    num_parked: int = 0

    @property
    def vehicles(self) -> Boxes:
        """The annotated boxes (instance 1..K): vehicles, parked cars, cyclists, pedestrians."""
        return self.boxes.take(slice(self.num_static, None))

    @property
    def static(self) -> Boxes:
        return self.boxes.take(slice(0, self.num_static))


def _resolve_rig(rig) -> RigSpec:
    if isinstance(rig, RigSpec):
        return rig
    if rig not in RIGS:
        raise ConfigError(f"unknown rig {rig!r}; choose one of {sorted(RIGS)}")
    return RIGS[rig]


def build_world(rig: str | RigSpec = "av2", frames: int = 5, seed: int = 0, *,
                sensor_hz: float = 10.0, ego_speed_mps: float | None = None,
                options: SimOptions | None = None, scenario: str = "highway") -> World:
    """The deterministic world of :func:`simulate` for these arguments (same seed, same world)."""
    spec = _resolve_rig(rig)
    opts = options or SimOptions()
    if scenario not in SCENARIOS:
        raise ConfigError(f"unknown scenario {scenario!r}; choose one of {list(SCENARIOS)}")
    if int(frames) != frames or frames < 1:
        raise ConfigError(f"frames={frames!r} must be a positive integer")
    if not 0.1 <= float(sensor_hz) <= 1000.0:
        raise ConfigError(f"sensor_hz={sensor_hz!r} must be in 0.1..1000 Hz")
    if int(seed) != seed or seed < 0:
        raise ConfigError(f"seed={seed!r} must be a non-negative integer")
    urban = scenario == "urban"
    default_speed = URBAN_EGO_SPEED_MPS if urban else spec.default_speed_mps
    speed = default_speed if ego_speed_mps is None else float(ego_speed_mps)
    if not 0.0 <= speed <= (25.0 if urban else 60.0):
        raise ConfigError(f"ego_speed_mps={ego_speed_mps!r} must be in 0..{25 if urban else 60} m/s")
    period = 1.0 / float(sensor_hz)
    duration = (int(frames) + 1) * period  # flow of the last frame looks one period ahead
    if urban:
        return _build_urban_world(spec, int(frames), int(seed), period, duration, speed, opts)
    yaw_rate = 0.0 if opts.ego_yaw_rate_rps is None else float(opts.ego_yaw_rate_rps)
    road = Road(lanes_per_direction=opts.lanes_per_direction, lane_width_m=opts.lane_width_m)
    ego = EgoTrajectory(0.0, road.lane_y(opts.ego_lane, forward=True), speed, yaw_rate)
    rng = np.random.default_rng([int(seed), 0])
    margin = opts.max_range_m + 40.0
    x_end = ego.x_at(duration)
    static = build_static_structures(road, min(0.0, x_end) - margin, max(0.0, x_end) + margin, rng)
    vehicles = build_traffic(road, ego_x0_m=0.0, ego_speed_mps=speed, ego_lane=opts.ego_lane,
                             ego_front_m=spec.ego_front_m, ego_rear_m=spec.ego_rear_m,
                             duration_s=duration, rng=rng, window_m=opts.traffic_window_m,
                             gap_m=tuple(opts.vehicle_gap_m))
    return World(rig=spec, road=road, ego=ego, boxes=Boxes.concat(static, vehicles),
                 num_static=static.size, sensor_period_s=period, num_frames=int(frames),
                 seed=int(seed), options=opts)


def _build_urban_world(spec: RigSpec, frames: int, seed: int, period: float, duration: float,
                       speed: float, opts: SimOptions) -> World:
    yaw_rate = URBAN_EGO_YAW_RATE_RPS if opts.ego_yaw_rate_rps is None else float(opts.ego_yaw_rate_rps)
    if not abs(yaw_rate) <= 1.0:
        raise ConfigError(f"ego_yaw_rate_rps={yaw_rate!r} must be in -1..1 rad/s in the city")
    ego = EgoTrajectory(0.0, 0.0, speed, yaw_rate)
    rng = np.random.default_rng([seed, 2])  # a stream of its own: highway worlds stay as they were
    city = build_urban(spec, ego, duration_s=duration, rng=rng, max_range_m=opts.max_range_m,
                       traffic_window_m=opts.traffic_window_m,
                       parking_fraction=opts.parking_fraction, pedestrians=int(opts.pedestrians),
                       cyclists=int(opts.cyclists))
    log.debug("urban world: %d structures, %d parked, %d of %d road users kept", city.static.size,
              city.num_parked, city.objects.size - city.num_parked, city.candidates)
    return World(rig=spec, road=None, ego=ego, boxes=Boxes.concat(city.static, city.objects),
                 num_static=city.static.size, sensor_period_s=period, num_frames=frames,
                 seed=seed, options=opts, scenario="urban", streets=city.streets,
                 world_T_city=city.world_T_city, num_parked=city.num_parked)


def eval_preset_for(rig: RigSpec, scenario: str) -> str:
    """The :data:`himo_lib.metrics.PRESETS` name a simulated scene records as ``eval_preset``.

    The presets differ in the ego box whose points are removed and in the minimum speed:
    ``"av2"`` has a car-sized box around the up LiDAR (shifted by the scene's
    ``ego_T_up_lidar_t``) and skips objects below 3 m/s; ``"highway"`` has the truck-sized box
    (-9.5..5 m) and a 1.5 m/s threshold. Highway scenes keep ``"highway"`` for both rigs (as before).
    In the city the box must fit the ego rather than the road: a car-sized rig (the ``"av2"`` rig,
    or any rig shorter than 8 m) gets ``"av2"``, like real AV2 city logs, whose slow movers
    (pedestrians at 1–1.8 m/s) are not evaluated anyway (not in the CAR / OTHERS buckets); a
    truck-sized rig (the ``"truck"`` rig, 18 m) gets ``"highway"``, the only preset whose ego box
    covers a tractor's cab and trailer front instead of leaving its own body points in the
    evaluation.
    """
    if scenario != "urban":
        return "highway"
    return "highway" if rig.ego_front_m - rig.ego_rear_m > 8.0 else "av2"


def lidar_rays(world: World, k: int, t_i: float) -> tuple[RayBundle, np.ndarray]:
    """The rays of LiDAR ``k`` (0-based) in the sweep starting at simulation time ``t_i``.

    Returns the bundle (one firing per column, in firing order, at its own time and pose) and each
    firing's ``lidar_dt`` (S,) float64 seconds after ``t_i``.
    """
    lidar, opts, T = world.rig.lidars[k], world.options, world.sensor_period_s
    columns = max(8, int(round(lidar.columns * opts.column_scale)))
    frac, az_lidar = lidar.firing_schedule(columns)
    dt = frac * T if opts.rolling_shutter else np.zeros_like(frac)
    yaw_e, pos_e = world.ego.yaw_xy(t_i + dt)
    mx, my, mz = lidar.position_m
    origin = pos_e.copy()  # world_T_ego(t) · mount position, per firing
    origin[:, 0] += np.cos(yaw_e) * mx - np.sin(yaw_e) * my
    origin[:, 1] += np.sin(yaw_e) * mx + np.cos(yaw_e) * my
    origin[:, 2] += mz
    rays = RayBundle(time_s=t_i + dt, origin_m=origin,
                     azimuth_rad=yaw_e + np.deg2rad(lidar.yaw_deg) + az_lidar,
                     elevation_rad=np.deg2rad(np.asarray(lidar.elevations_deg, np.float64)))
    return rays, dt


def _rigid_shift(boxes: Boxes, index: np.ndarray, p_w: np.ndarray, t_from: np.ndarray,
                 t_to) -> np.ndarray:
    """World displacement (N, 3) of the points ``p_w`` (N, 3), fixed on boxes ``index`` (N,) at
    times ``t_from`` (N,), when their boxes move on to ``t_to``: with centre ``c(t)`` and yaw
    ``ψ(t)``, ``c(t_to) + Rz(ψ(t_to) − ψ(t_from)) · (p − c(t_from)) − p`` (exact CTRV, no linearisation).
    """
    t_to = np.broadcast_to(np.asarray(t_to, dtype=np.float64), t_from.shape)
    c0, yaw0 = boxes.poses_at(t_from, index)
    c1, yaw1 = boxes.poses_at(t_to, index)
    return c1 + rotate_xy(p_w - c0, yaw1 - yaw0) - p_w


def render_frame(world: World, i: int) -> Frame:
    """Simulate sweep ``i`` of ``world`` (reference time ``t_i = i·T``)."""
    opts, T, boxes = world.options, world.sensor_period_s, world.boxes
    t_i = i * T
    rng = np.random.default_rng([world.seed, 1, int(i)])
    p_w, dt, lid, box = [], [], [], []
    for k in range(len(world.rig.lidars)):
        rays, dt_k = lidar_rays(world, k, t_i)
        origin = rays.origin_m
        hits = cast_rays(rays, boxes, max_range_m=opts.max_range_m, group=opts.cull_group)
        rng_m = hits.range_m + rng.normal(0.0, opts.range_noise_m, hits.range_m.size)
        az, el = rays.azimuth_rad[hits.firing], rays.elevation_rad[hits.beam]
        d = np.stack([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)], axis=1)
        p_w.append(origin[hits.firing] + rng_m[:, None] * d)
        dt.append(dt_k[hits.firing])
        lid.append(np.full(hits.box.size, k + 1, np.uint8))
        box.append(hits.box)
    p_w, dt, lid, box = (np.concatenate(a) for a in (p_w, dt, lid, box))

    world_T_ego = world.ego.world_T_ego(t_i)
    world_T_next = world.ego.world_T_ego(t_i + T)
    ego_T_world, next_T_world = inv_se3(world_T_ego), inv_se3(world_T_next)
    points = (p_w @ ego_T_world[:3, :3].T + ego_T_world[:3, 3]).astype(np.float32)
    p = points.astype(np.float64)
    on_box = box >= 0
    bi = np.where(on_box, box, 0)
    vel = np.where(on_box[:, None], boxes.velocity_mps[bi], 0.0)
    moved = p_w + vel * T
    dt32 = dt.astype(np.float32)
    dt0 = float(dt32.max()) - dt32.astype(np.float64)
    undistorted = p + (vel @ world_T_ego[:3, :3]) * dt0[:, None]  # R_ego(t_i)^T · v · dt0
    turn = np.flatnonzero(on_box & (boxes.yaw_rate_rps[bi] != 0.0))
    if turn.size:  # exact rigid CTRV motion of points on turning boxes (no linearisation)
        tau = t_i + dt[turn]  # each point's own firing time
        moved[turn] = p_w[turn] + _rigid_shift(boxes, bi[turn], p_w[turn], tau, tau + T)
        shift = _rigid_shift(boxes, bi[turn], p_w[turn], tau, t_i + float(dt32.max()))
        undistorted[turn] = p[turn] + shift @ world_T_ego[:3, :3]
    flow = moved @ next_T_world[:3, :3].T + next_T_world[:3, 3] - p
    instance = np.where(on_box, boxes.instance_id[bi], 0).astype(np.int32)
    category = np.where(on_box, boxes.category[bi], 0).astype(np.uint8)
    intensity = None
    if opts.intensity:
        refl = np.where(on_box, boxes.reflectivity[bi], _GROUND_REFLECTIVITY)
        intensity = np.clip(100.0 * refl * (1.0 + 0.05 * rng.standard_normal(refl.size)), 0, 255)
    gt = FrameGT(flow=flow, flow_is_valid=np.ones(points.shape[0], bool), instance_id=instance,
                 category=category, undistorted=undistorted)
    return Frame.build(timestamp_ns=opts.timestamp_base_ns + int(round(t_i * 1e9)), points=points,
                       lidar_dt_s=dt32, lidar_id=lid, world_T_ego=world_T_ego,
                       intensity=intensity, ground_mask=~on_box,
                       ego_next_T_ego=next_T_world @ world_T_ego, gt=gt)


def simulate(rig: str = "av2", frames: int = 5, seed: int = 0, *, sensor_hz: float = 10.0,
             ego_speed_mps: float | None = None, progress: bool = False,
             scenario: str = "highway", **options) -> Scene:
    """Simulate ``frames`` sweeps of a multi-LiDAR rig driving on a busy highway or in a city.

    Args:
        rig: a preset name from :data:`himo_lib.sim.RIGS` (``"av2"``, ``"truck"``) or a
            :class:`~himo_lib.sim.rigs.RigSpec`.
        frames: number of sweeps.
        seed: world and noise seed; equal arguments give an identical scene.
        sensor_hz: rotation rate; the sensor period is ``T = 1 / sensor_hz``.
        ego_speed_mps: ego speed (None = the default: on the highway the rig's, 25 m/s for av2,
            23 m/s for truck; in the city 8 m/s).
        progress: show a tqdm bar over frames.
        scenario: ``"highway"`` (default) or ``"urban"`` (see :mod:`himo_lib.sim.urban`; the ego
            yaw rate defaults to 0.15 rad/s there).
        **options: fields of :class:`SimOptions` (e.g. ``range_noise_m``, ``rolling_shutter``,
            ``ego_yaw_rate_rps``).
    Returns:
        A :class:`~himo_lib.types.Scene` with full ground truth (see the module docstring). Its
        attrs: ``source``, ``rig``, ``seed``, ``scenario``, ``eval_preset`` (see
        :func:`eval_preset_for`), ``ego_speed_mps``, ``sensor_hz``, ``rolling_shutter``,
        ``lidar_origins_m`` (JSON ``{"<lidar_id>": [x, y, z]}``: each LiDAR's mount in the ego
        frame) and, for urban scenes with the ``"av2"`` preset, ``ego_T_up_lidar_t`` (the first
        LiDAR's mount, which that preset's ego box is centred on).
    Raises:
        ConfigError: unknown rig, scenario or option, or an out-of-range value.
    """
    opts = SimOptions.from_kwargs(**options)
    world = build_world(rig, frames, seed, sensor_hz=sensor_hz, ego_speed_mps=ego_speed_mps,
                        options=opts, scenario=scenario)
    indices = range(world.num_frames)
    if progress:
        from tqdm import tqdm

        indices = tqdm(indices, desc=f"sim {world.rig.name}", unit="frame")
    out = [render_frame(world, i) for i in indices]
    log.debug("simulated %d frames of rig %s (seed %d)", len(out), world.rig.name, world.seed)
    urban = world.scenario == "urban"
    preset = eval_preset_for(world.rig, world.scenario)
    attrs = {"source": "himo_lib.sim", "rig": world.rig.name, "seed": world.seed,
             "eval_preset": preset, "ego_speed_mps": world.ego.speed_mps,
             "sensor_hz": float(sensor_hz), "rolling_shutter": bool(opts.rolling_shutter),
             "scenario": world.scenario,
             "lidar_origins_m": json.dumps({str(k + 1): [float(v) for v in lidar.position_m]
                                            for k, lidar in enumerate(world.rig.lidars)})}
    if urban:
        attrs["ego_yaw_rate_rps"] = world.ego.yaw_rate_rps
        if preset == "av2":
            attrs["ego_T_up_lidar_t"] = [float(v) for v in world.rig.lidars[0].position_m]
    scene_id = (f"sim_urban_{world.rig.name}_s{world.seed}" if urban
                else f"sim_{world.rig.name}_s{world.seed}")
    return Scene(frames=tuple(out), sensor_period_s=world.sensor_period_s, scene_id=scene_id,
                 attrs=attrs)
