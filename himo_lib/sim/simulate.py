"""Rolling-shutter multi-LiDAR highway simulator: :func:`simulate` builds a :class:`~himo_lib.types.Scene`
with exact ground truth for HiMo (paper Sec. III "Non-ego Motion Distortion").

Each beam is ray-cast at its own firing time from the LiDAR's position at that time, against the
ground plane z = 0, static structures and moving vehicles posed at that same time. Frame ``i``
(reference time ``t_i = i·T``) then stores, as AV2 does, points that are ego-motion compensated to
``t_i`` but still carry the other objects' motion:

* ``points = inv(world_T_ego(t_i)) · p_w`` for world hit ``p_w`` (float32);
* ``lidar_dt_s = firing time − t_i`` in ``[0, T)``; ``lidar_id`` = rig index + 1;
* ``ego_next_T_ego = inv(world_T_ego(t_{i+1})) @ world_T_ego(t_i)`` on every frame (last included);
* ``gt.flow`` = full flow over one period: ``inv(world_T_ego(t_{i+1})) · (p_w + v·T) − p`` with
  ``v`` the world velocity of the surface hit (0 for ground and structures, i.e. pure pose flow);
* ``gt.undistorted = p + R_ego(t_i)ᵀ · v · (max_dt − lidar_dt)``: the surface point at the sweep's
  last firing time ``t_i + max_dt`` (max over the whole frame), in the ego frame at ``t_i``.
  For a straight ego path this equals HiMo's ``p + r / T · (max_dt − dt)`` with
  ``r = flow − pose_flow`` (reference-method.md §2.1) exactly.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, fields

import numpy as np

from ..errors import ConfigError
from ..geometry import inv_se3
from ..types import Frame, FrameGT, Scene
from .raycast import RayBundle, cast_rays
from .rigs import RIGS, RigSpec
from .trajectory import EgoTrajectory
from .traffic import Boxes, Road, build_static_structures, build_traffic

__all__ = ["SimOptions", "World", "build_world", "lidar_rays", "render_frame", "simulate"]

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
        ego_yaw_rate_rps: constant ego yaw rate (the road stays straight; keep it small).
        lanes_per_direction, lane_width_m: highway cross-section.
        ego_lane: forward lane of the ego, 0 = next to the median.
        traffic_window_m: traffic fills ±this distance around the ego at every time.
        vehicle_gap_m: (min, max) bumper-to-bumper gap between consecutive same-lane vehicles.
        intensity: also simulate an intensity channel.
        column_scale: multiplies every LiDAR's columns per revolution (< 1 for quick tests).
        timestamp_base_ns: ``timestamp_ns`` of frame 0.
        cull_group: firings per culling group of the ray caster.
    """

    range_noise_m: float = 0.015
    max_range_m: float = 110.0
    rolling_shutter: bool = True
    ego_yaw_rate_rps: float = 0.0
    lanes_per_direction: int = 3
    lane_width_m: float = 3.7
    ego_lane: int = 1
    traffic_window_m: float = 80.0
    vehicle_gap_m: tuple[float, float] = (8.0, 45.0)
    intensity: bool = True
    column_scale: float = 1.0
    timestamp_base_ns: int = 1_700_000_000_000_000_000
    cull_group: int = 32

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


@dataclass(frozen=True, eq=False)
class World:
    """Everything :func:`render_frame` needs: the rig, the ego path and all boxes.

    ``boxes`` holds the static structures first (instance 0), then the vehicles (instance 1..K).
    """

    rig: RigSpec
    road: Road
    ego: EgoTrajectory
    boxes: Boxes
    num_static: int
    sensor_period_s: float
    num_frames: int
    seed: int
    options: SimOptions

    @property
    def vehicles(self) -> Boxes:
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
                options: SimOptions | None = None) -> World:
    """The deterministic world of :func:`simulate` for these arguments (same seed, same world)."""
    spec = _resolve_rig(rig)
    opts = options or SimOptions()
    if int(frames) != frames or frames < 1:
        raise ConfigError(f"frames={frames!r} must be a positive integer")
    if not 0.1 <= float(sensor_hz) <= 1000.0:
        raise ConfigError(f"sensor_hz={sensor_hz!r} must be in 0.1..1000 Hz")
    if int(seed) != seed or seed < 0:
        raise ConfigError(f"seed={seed!r} must be a non-negative integer")
    speed = spec.default_speed_mps if ego_speed_mps is None else float(ego_speed_mps)
    if not 0.0 <= speed <= 60.0:
        raise ConfigError(f"ego_speed_mps={ego_speed_mps!r} must be in 0..60 m/s")
    period = 1.0 / float(sensor_hz)
    road = Road(lanes_per_direction=opts.lanes_per_direction, lane_width_m=opts.lane_width_m)
    ego = EgoTrajectory(0.0, road.lane_y(opts.ego_lane, forward=True), speed, opts.ego_yaw_rate_rps)
    duration = (int(frames) + 1) * period  # flow of the last frame looks one period ahead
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
    flow = moved @ next_T_world[:3, :3].T + next_T_world[:3, 3] - p
    dt32 = dt.astype(np.float32)
    dt0 = float(dt32.max()) - dt32.astype(np.float64)
    undistorted = p + (vel @ world_T_ego[:3, :3]) * dt0[:, None]  # R_ego(t_i)^T · v · dt0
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
             ego_speed_mps: float | None = None, progress: bool = False, **options) -> Scene:
    """Simulate ``frames`` sweeps of a multi-LiDAR rig driving on a busy highway.

    Args:
        rig: a preset name from :data:`himo_lib.sim.RIGS` (``"av2"``, ``"truck"``) or a
            :class:`~himo_lib.sim.rigs.RigSpec`.
        frames: number of sweeps.
        seed: world and noise seed; equal arguments give an identical scene.
        sensor_hz: rotation rate; the sensor period is ``T = 1 / sensor_hz``.
        ego_speed_mps: ego speed (None = the rig's default, 25 m/s for av2, 23 m/s for truck).
        progress: show a tqdm bar over frames.
        **options: fields of :class:`SimOptions` (e.g. ``range_noise_m``, ``rolling_shutter``).
    Returns:
        A :class:`~himo_lib.types.Scene` with full ground truth (see the module docstring).
    Raises:
        ConfigError: unknown rig or option, or an out-of-range value.
    """
    opts = SimOptions.from_kwargs(**options)
    world = build_world(rig, frames, seed, sensor_hz=sensor_hz, ego_speed_mps=ego_speed_mps,
                        options=opts)
    indices = range(world.num_frames)
    if progress:
        from tqdm import tqdm

        indices = tqdm(indices, desc=f"sim {world.rig.name}", unit="frame")
    out = [render_frame(world, i) for i in indices]
    log.debug("simulated %d frames of rig %s (seed %d)", len(out), world.rig.name, world.seed)
    return Scene(frames=tuple(out), sensor_period_s=world.sensor_period_s,
                 scene_id=f"sim_{world.rig.name}_s{world.seed}",
                 attrs={"source": "himo_lib.sim", "rig": world.rig.name, "seed": world.seed,
                        "eval_preset": "highway", "ego_speed_mps": world.ego.speed_mps,
                        "sensor_hz": float(sensor_hz),
                        "rolling_shutter": bool(opts.rolling_shutter)})
