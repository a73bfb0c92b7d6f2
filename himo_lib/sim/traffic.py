"""The simulated world: a straight multi-lane highway along world +x, its static structures and traffic.

Everything the LiDARs can hit besides the ground plane z = 0 is an oriented 3-D box
(:class:`Boxes`). A box moves at constant speed with a constant yaw rate (CTRV, :func:`ctrv_offset`);
on the highway every yaw rate is zero, i.e. constant world velocity (zero for static structures),
and the urban world (:mod:`.urban`) adds turning boxes. Highway vehicles drive at
constant speed along their lanes: right-hand traffic, the ego's direction (+x) on y < 0, oncoming
traffic (−x) on y > 0. All vehicles of a lane share the lane speed, so same-lane vehicles keep their
gaps and never intersect; lanes are far enough apart that vehicles of different lanes cannot
touch; same-lane traffic is placed so that it stays clear of the ego for the whole sequence.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..categories import CATEGORY_INDEX

__all__ = ["Boxes", "Road", "VehicleClass", "VEHICLE_CLASSES", "build_static_structures",
           "build_traffic", "ctrv_offset", "rotate_xy"]


def rotate_xy(vec: np.ndarray, angle_rad) -> np.ndarray:
    """``vec`` (..., 3) rotated about z by ``angle_rad`` (broadcast against ``vec[..., 0]``)."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    out = np.empty(np.broadcast_shapes(np.shape(vec), np.shape(angle_rad) + (3,)))
    out[..., 0] = c * vec[..., 0] - s * vec[..., 1]
    out[..., 1] = s * vec[..., 0] + c * vec[..., 1]
    out[..., 2] = vec[..., 2]
    return out


def ctrv_offset(velocity_mps: np.ndarray, yaw_rate_rps: np.ndarray, t_s) -> np.ndarray:
    """Displacement (..., 3) after ``t_s`` of a point moving with constant speed and yaw rate (CTRV).

    The world velocity starts at ``velocity_mps`` (..., 3) and turns about z at ``yaw_rate_rps``
    (...), so the xy path is a circular arc: ``∫₀ᵗ Rz(w·s) v ds``; z moves linearly. Rows with
    ``w == 0`` get exactly ``v · t`` (bit-identical to the constant-velocity model), and when no row
    turns the result is that product. ``t_s`` broadcasts against ``yaw_rate_rps``.
    """
    v = np.asarray(velocity_mps, dtype=np.float64)
    w = np.asarray(yaw_rate_rps, dtype=np.float64)
    t = np.asarray(t_s, dtype=np.float64)
    lin = v * t[..., None]
    turning = w != 0.0
    if not turning.any():
        return lin
    ws = np.where(turning, w, 1.0)
    a = np.sin(ws * t) / ws                       # ∫₀ᵗ cos(w s) ds
    b = 2.0 * np.sin(0.5 * ws * t) ** 2 / ws      # ∫₀ᵗ sin(w s) ds = (1 − cos(w t)) / w
    arc = np.empty(np.broadcast_shapes(lin.shape, a.shape + (3,)))
    arc[..., 0] = a * v[..., 0] - b * v[..., 1]
    arc[..., 1] = b * v[..., 0] + a * v[..., 1]
    arc[..., 2] = v[..., 2] * t
    return np.where(turning[..., None], arc, lin)


@dataclass(frozen=True, eq=False)
class Boxes:
    """M oriented boxes in the world frame, each moving at constant speed and yaw rate (CTRV).

    At simulation time ``t`` a box has yaw ``yaw_rad + yaw_rate_rps · t``, velocity
    ``Rz(yaw_rate_rps · t) · velocity_mps`` and centre ``center_m + ctrv_offset(velocity_mps,
    yaw_rate_rps, t)`` (a circular arc; a straight line when the yaw rate is 0). A point fixed on the
    box turns with it: body coordinates are ``Rz(yaw(t))ᵀ · (p − centre(t))``.

    Attributes:
        center_m: (M, 3) float64, box centre at simulation time 0, world frame, metres.
        velocity_mps: (M, 3) float64, world velocity at time 0, m/s (zero for static structures).
        yaw_rad: (M,) float64, heading about world z at time 0.
        half_size_m: (M, 3) float64, half length / width / height along the box's own axes.
        instance_id: (M,) int32, 0 = static background, else the track id (1..K).
        category: (M,) uint8, :data:`himo_lib.categories.CATEGORY_INDEX` value (0 = background).
        reflectivity: (M,) float64 in [0, 1], used for the simulated intensity.
        yaw_rate_rps: (M,) float64, yaw rate about world z, rad/s (None = zeros: no box turns).
    """

    center_m: np.ndarray
    velocity_mps: np.ndarray
    yaw_rad: np.ndarray
    half_size_m: np.ndarray
    instance_id: np.ndarray
    category: np.ndarray
    reflectivity: np.ndarray
    yaw_rate_rps: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.yaw_rate_rps is None:
            object.__setattr__(self, "yaw_rate_rps", np.zeros(self.yaw_rad.shape[0]))

    @property
    def size(self) -> int:
        return int(self.yaw_rad.shape[0])

    @property
    def radius_xy_m(self) -> np.ndarray:
        """(M,) radius of each box's footprint's circumscribed circle."""
        return np.hypot(self.half_size_m[:, 0], self.half_size_m[:, 1])

    @property
    def speed_mps(self) -> np.ndarray:
        """(M,) speed (constant in time under CTRV)."""
        return np.linalg.norm(self.velocity_mps, axis=1)

    def centers_at(self, t_s: float) -> np.ndarray:
        """(M, 3) box centres at simulation time ``t_s`` (``center + v·t`` where the yaw rate is 0)."""
        return self.center_m + ctrv_offset(self.velocity_mps, self.yaw_rate_rps, np.float64(t_s))

    def yaws_at(self, t_s) -> np.ndarray:
        """(M,) box yaws at simulation time ``t_s``."""
        return self.yaw_rad + self.yaw_rate_rps * t_s

    def poses_at(self, t_s: np.ndarray, index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Centres (N, 3) and yaws (N,) of boxes ``index`` (N,) at their own times ``t_s`` (N,)."""
        t = np.asarray(t_s, dtype=np.float64)
        c = self.center_m[index] + ctrv_offset(self.velocity_mps[index], self.yaw_rate_rps[index], t)
        return c, self.yaw_rad[index] + self.yaw_rate_rps[index] * t

    def velocities_at(self, t_s: np.ndarray, index: np.ndarray) -> np.ndarray:
        """World velocities (N, 3) of boxes ``index`` (N,) at times ``t_s`` (N,)."""
        return rotate_xy(self.velocity_mps[index], self.yaw_rate_rps[index] * np.asarray(t_s))

    def take(self, index) -> "Boxes":
        """The boxes selected by ``index`` (a slice, mask or index array)."""
        return Boxes(*(getattr(self, f)[index] for f in _FIELDS))

    @staticmethod
    def empty() -> "Boxes":
        return Boxes(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros((0, 3)),
                     np.zeros(0, np.int32), np.zeros(0, np.uint8), np.zeros(0), np.zeros(0))

    @staticmethod
    def from_rows(rows: list[tuple]) -> "Boxes":
        """Rows of ``(cx, cy, cz, vx, vy, yaw, L, W, H, instance, category, reflectivity)``,
        optionally followed by a 13th column, the yaw rate (rad/s)."""
        if not rows:
            return Boxes.empty()
        width = max(len(r) for r in rows)
        a = np.asarray([tuple(r) + (0.0,) * (width - len(r)) for r in rows], dtype=np.float64)
        vel = np.zeros((len(rows), 3))
        vel[:, :2] = a[:, 3:5]
        rate = a[:, 12].copy() if width > 12 else np.zeros(len(rows))
        return Boxes(center_m=a[:, 0:3].copy(), velocity_mps=vel, yaw_rad=a[:, 5].copy(),
                     half_size_m=a[:, 6:9] / 2.0, instance_id=a[:, 9].astype(np.int32),
                     category=a[:, 10].astype(np.uint8), reflectivity=a[:, 11].copy(),
                     yaw_rate_rps=rate)

    @staticmethod
    def concat(*parts: "Boxes") -> "Boxes":
        return Boxes(*(np.concatenate([getattr(p, f) for p in parts]) for f in _FIELDS))


_FIELDS = ("center_m", "velocity_mps", "yaw_rad", "half_size_m", "instance_id", "category",
           "reflectivity", "yaw_rate_rps")


@dataclass(frozen=True)
class Road:
    """Cross-section of the highway (world y, metres); the road runs along world x.

    Forward lanes (+x) are ``k = 0..n-1`` from the median outwards at y < 0; oncoming lanes mirror
    them at y > 0.
    """

    lanes_per_direction: int = 3
    lane_width_m: float = 3.7
    median_half_width_m: float = 1.5
    shoulder_m: float = 2.5

    def lane_y(self, k: int, forward: bool) -> float:
        y = self.median_half_width_m + (k + 0.5) * self.lane_width_m
        return -y if forward else y

    @property
    def edge_y_m(self) -> float:
        """|y| of the outer edge of the carriageway."""
        return self.median_half_width_m + self.lanes_per_direction * self.lane_width_m

    @property
    def rail_y_m(self) -> float:
        """|y| of the outer guard rails."""
        return self.edge_y_m + self.shoulder_m


@dataclass(frozen=True)
class VehicleClass:
    """A vehicle type: category name, sampling weight and size ranges (L, W, H metres)."""

    category: str
    weight: float
    length_m: tuple[float, float]
    width_m: tuple[float, float]
    height_m: tuple[float, float]


VEHICLE_CLASSES: tuple[VehicleClass, ...] = (
    VehicleClass("REGULAR_VEHICLE", 0.65, (4.2, 5.1), (1.75, 2.0), (1.4, 1.8)),
    VehicleClass("TRUCK", 0.17, (12.0, 18.0), (2.45, 2.55), (3.6, 4.0)),
    VehicleClass("BOX_TRUCK", 0.11, (6.5, 9.5), (2.3, 2.5), (3.0, 3.5)),
    VehicleClass("BUS", 0.07, (12.0, 13.5), (2.5, 2.55), (3.1, 3.5)),
)


def _sample_vehicle(rng: np.random.Generator, cls: VehicleClass | None = None):
    if cls is None:
        w = np.array([c.weight for c in VEHICLE_CLASSES])
        cls = VEHICLE_CLASSES[int(rng.choice(len(w), p=w / w.sum()))]
    length = rng.uniform(*cls.length_m)
    width = rng.uniform(*cls.width_m)
    height = rng.uniform(*cls.height_m)
    return CATEGORY_INDEX[cls.category], length, width, height, rng.uniform(0.15, 0.7)


def build_static_structures(road: Road, x_min_m: float, x_max_m: float,
                            rng: np.random.Generator) -> Boxes:
    """Guard rails, the median barrier, light poles, sign posts, noise walls and buildings
    covering world x in ``[x_min_m, x_max_m]`` (all with instance 0 and category 0)."""
    rows: list[tuple] = []

    def add(cx, cy, z0, length, width, height, refl, yaw=0.0):
        rows.append((cx, cy, z0 + height / 2.0, 0.0, 0.0, yaw, length, width, height, 0, 0, refl))

    seg = 25.0
    xs = np.arange(x_min_m, x_max_m, seg)
    for x in xs:  # median concrete barrier and outer guard rails, in 25 m segments
        add(x + seg / 2, 0.0, 0.0, seg, 0.5, 0.9, 0.3)
        for side in (-1.0, 1.0):
            add(x + seg / 2, side * road.rail_y_m, 0.35, seg, 0.12, 0.4, 0.8)
    for x in np.arange(x_min_m, x_max_m, 5.0):  # guard rail posts
        for side in (-1.0, 1.0):
            add(x, side * (road.rail_y_m + 0.1), 0.0, 0.12, 0.12, 0.75, 0.5)
    x = x_min_m + rng.uniform(0, 50)
    while x < x_max_m:  # light poles on the median with arms over both carriageways
        add(x, 0.0, 0.0, 0.3, 0.3, 10.0, 0.4)
        add(x, 0.0, 9.7, 0.25, 5.0, 0.25, 0.4)
        x += rng.uniform(45.0, 55.0)
    for side in (-1.0, 1.0):
        x = x_min_m + rng.uniform(0, 100)
        while x < x_max_m:  # sign posts on the shoulders: post plus a panel facing the traffic
            y = side * (road.edge_y_m + 1.2)
            add(x, y, 0.0, 0.25, 0.25, 6.5, 0.4)
            add(x + 0.2 * side, y - side * 0.8, 4.3, 0.1, 3.0, 2.0, 0.9)
            x += rng.uniform(90.0, 150.0)
        x = x_min_m + rng.uniform(-30, 30)
        while x < x_max_m:  # noise walls behind the rails, with gaps
            length = rng.uniform(30.0, 80.0)
            add(x + length / 2, side * (road.rail_y_m + rng.uniform(4.0, 8.0)), 0.0, length, 0.3,
                rng.uniform(3.0, 4.5), 0.35)
            x += length + rng.uniform(20.0, 60.0)
        x = x_min_m + rng.uniform(0, 40)
        while x < x_max_m:  # buildings further out
            length, width = rng.uniform(10.0, 30.0), rng.uniform(8.0, 20.0)
            add(x + length / 2, side * (road.rail_y_m + 18.0 + rng.uniform(0, 30.0) + width / 2),
                0.0, length, width, rng.uniform(4.0, 12.0), 0.3, yaw=rng.uniform(-0.3, 0.3))
            x += length + rng.uniform(15.0, 50.0)
    return Boxes.from_rows(rows)


def build_traffic(road: Road, *, ego_x0_m: float, ego_speed_mps: float, ego_lane: int,
                  ego_front_m: float, ego_rear_m: float, duration_s: float,
                  rng: np.random.Generator, window_m: float = 80.0,
                  gap_m: tuple[float, float] = (8.0, 45.0)) -> Boxes:
    """Vehicles on every lane, filling ``±window_m`` around the ego at every time in
    ``[0, duration_s]``. Instance ids are 1..K in creation order.

    The ego lane gets a leader 10–18 m ahead of the ego's front and a follower behind its rear,
    at the lane speed ``ego_speed ± 1 m/s``, with the gaps widened by the relative drift so they
    never reach the ego. The lane right of the ego (or left, on the outermost lane) gets a
    ≥ 12 m TRUCK 18–30 m ahead of or behind the ego at the start.
    """
    rows: list[tuple] = []
    truck = next(c for c in VEHICLE_CLASSES if c.category == "TRUCK")
    n = road.lanes_per_direction
    truck_lane = ego_lane + 1 if ego_lane + 1 < n else ego_lane - 1

    def place(q_center, lane_y, speed, forward, veh):
        cat, length, width, height, refl = veh
        sgn = 1.0 if forward else -1.0
        rows.append((ego_x0_m + q_center, lane_y + rng.uniform(-0.25, 0.25), height / 2.0,
                     sgn * speed, 0.0, 0.0 if forward else np.pi, length, width, height,
                     len(rows) + 1, cat, refl))

    def fill(rear_start, q_hi, lane_y, speed, forward, step):
        """Place vehicles from bumper position ``rear_start`` moving by ``step`` (+1 ahead, -1
        behind) until the centre leaves the window limit ``q_hi`` (signed with ``step``)."""
        q = rear_start
        while True:
            veh = _sample_vehicle(rng)
            center = q + step * veh[1] / 2.0
            if step * center > step * q_hi:
                return
            place(center, lane_y, speed, forward, veh)
            q = center + step * (veh[1] / 2.0 + rng.uniform(*gap_m))

    for forward in (True, False):
        for k in range(n):
            lane_y = road.lane_y(k, forward)
            if forward and k == ego_lane:
                speed = max(0.0, ego_speed_mps + rng.uniform(-1.0, 1.0))
            elif forward:
                lo, hi = (20.0, 27.0) if k == n - 1 else (18.0, 36.0)
                speed = rng.uniform(lo, hi)
            else:
                speed = rng.uniform(20.0, 38.0)
            rel = (speed if forward else -speed) - ego_speed_mps  # lane speed relative to ego
            drift = rel * duration_s
            q_lo = -window_m - max(0.0, drift)
            q_hi = window_m - min(0.0, drift)
            if forward and k == ego_lane:
                ahead = ego_front_m + rng.uniform(10.0, 18.0) + max(0.0, -drift)
                behind = ego_rear_m - rng.uniform(10.0, 18.0) - max(0.0, drift)
                fill(ahead, q_hi, lane_y, speed, forward, +1.0)
                fill(behind, q_lo, lane_y, speed, forward, -1.0)
                continue
            if forward and k == truck_lane:
                veh = _sample_vehicle(rng, truck)
                # ahead or behind the ego, in full view rather than a wall right beside it
                anchor = rng.choice([-1.0, 1.0]) * rng.uniform(18.0, 30.0)
            else:
                veh = _sample_vehicle(rng)
                anchor = rng.uniform(q_lo, q_hi)
            place(anchor, lane_y, speed, forward, veh)
            fill(anchor + veh[1] / 2.0 + rng.uniform(*gap_m), q_hi, lane_y, speed, forward, +1.0)
            fill(anchor - veh[1] / 2.0 - rng.uniform(*gap_m), q_lo, lane_y, speed, forward, -1.0)
    return Boxes.from_rows(rows)
