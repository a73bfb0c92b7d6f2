"""The urban world of the simulator: a street grid with a 4-way intersection ahead of the ego.

Layout (right-hand traffic, built in a *city frame* whose x axis is the ego's street):

* the ego's **main street** (city y = 0, two travel lanes per direction, bike lanes, parking strips
  and sidewalks) and a **main cross street** of the same cross-section at city x = 18–30 m ahead of
  the ego, plus parallel one-lane side streets every 70–95 m (along x) and 55–75 m (along y);
* **buildings** (big boxes) along every kerb of every block, with alleys and setbacks;
* **street furniture** (thin boxes): street lights with arms over the road, trees (trunk and crown),
  sign posts with panels, traffic lights at every corner;
* **parked cars** in the parking strips (annotated: instance id > 0, ``REGULAR_VEHICLE``, zero
  velocity), none within 8 m of an intersection;
* **traffic**: cars at 3–15 m/s and 8–12 m buses / box trucks at 4–11 m/s in every lane of both
  directions on all streets, crossing the intersections; cars and a bus turning left and right
  through the main intersection (and sometimes at the others) on circular arcs with yaw rates of
  0.25–0.6 rad/s (constant speed, constant yaw rate: CTRV); ``BICYCLIST`` boxes at 4–7 m/s on the
  bike lanes (some turning right); ``PEDESTRIAN`` boxes at 1–1.8 m/s along the sidewalks and across
  the main intersection's crosswalks;
* the ego drives along its lane of the main street with a constant yaw rate: the city frame is
  turned by half the sequence's total heading change (the chord of the ego's arc lies along the
  street) and shifted so that the arc's lateral excursion is centred on the lane.

Every box is generated with a plausible pose and then kept only if it overlaps no other box and not
the ego at any time of the sequence (:func:`select_clear`, a continuous-time guarantee: boxes are
checked at sample times with their footprints inflated by how far their corners can move between
samples). Candidates are kept in priority order (parked cars, the ego lane's leader and follower,
turning traffic, crossing traffic, cyclists, pedestrians, then the lanes' traffic), so a candidate
that would collide with a kept one is dropped. Static structures are not annotated (instance 0,
category 0) and do not overlap each other either.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..categories import CATEGORY_INDEX
from .rigs import RigSpec
from .traffic import Boxes, rotate_xy
from .trajectory import EgoTrajectory

__all__ = ["Street", "UrbanLayout", "UrbanClass", "URBAN_CLASSES", "build_urban", "select_clear",
           "boxes_overlap_xy", "ego_box_poses"]

#: Travel directions by index: +x, +y, -x, -y (city frame).
_DIRS = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])
#: Time step of the overlap checks, seconds (corners move at most (speed + |w|·r)·step/2 between).
_CHECK_STEP_S = 0.025
#: Minimum clearance kept between any two boxes, metres.
_CLEARANCE_M = 0.1

_CAR = CATEGORY_INDEX["REGULAR_VEHICLE"]
_PED = CATEGORY_INDEX["PEDESTRIAN"]
_CYC = CATEGORY_INDEX["BICYCLIST"]


def _right(d: np.ndarray) -> np.ndarray:
    """Right-hand normal of a planar direction."""
    return np.array([d[1], -d[0]])


def _rot2(v: np.ndarray, a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1]])


@dataclass(frozen=True)
class UrbanClass:
    """A moving road user type: category, sampling weight, sizes (L, W, H metres), speed (m/s)."""

    category: str
    weight: float
    length_m: tuple[float, float]
    width_m: tuple[float, float]
    height_m: tuple[float, float]
    speed_mps: tuple[float, float]


URBAN_CLASSES: dict[str, UrbanClass] = {
    "car": UrbanClass("REGULAR_VEHICLE", 0.82, (4.0, 5.1), (1.75, 2.0), (1.4, 1.9), (3.0, 15.0)),
    "bus": UrbanClass("BUS", 0.09, (10.5, 12.0), (2.5, 2.55), (3.0, 3.4), (4.0, 11.0)),
    "box_truck": UrbanClass("BOX_TRUCK", 0.09, (8.0, 10.0), (2.3, 2.5), (3.0, 3.5), (4.0, 11.0)),
    "cyclist": UrbanClass("BICYCLIST", 0.0, (1.6, 1.9), (0.55, 0.75), (1.6, 1.9), (4.0, 7.0)),
    "pedestrian": UrbanClass("PEDESTRIAN", 0.0, (0.45, 0.65), (0.5, 0.7), (1.55, 1.9), (1.0, 1.8)),
}


@dataclass(frozen=True)
class Street:
    """A straight street of the city grid.

    Attributes:
        axis: 0 = runs along city x (centreline y = ``coord_m``), 1 = along city y (x = ``coord_m``).
        coord_m: centreline position, city frame, metres.
        lanes: travel lanes per direction.
        lane_width_m, bike_lane_m (0 = none), parking_m, sidewalk_m: cross-section, metres.
        trees: whether trees line the kerbs.
    """

    axis: int
    coord_m: float
    lanes: int
    lane_width_m: float
    bike_lane_m: float
    parking_m: float
    sidewalk_m: float
    trees: bool

    @property
    def kerb_m(self) -> float:
        """Distance from the centreline to the kerb."""
        return self.lanes * self.lane_width_m + self.bike_lane_m + self.parking_m

    @property
    def building_line_m(self) -> float:
        return self.kerb_m + self.sidewalk_m

    def lane_offset_m(self, j: int) -> float:
        """Right-hand offset of travel lane ``j`` (0 = next to the centreline)."""
        return (j + 0.5) * self.lane_width_m

    @property
    def bike_offset_m(self) -> float:
        return self.lanes * self.lane_width_m + 0.5 * self.bike_lane_m

    @property
    def parking_offset_m(self) -> float:
        return self.lanes * self.lane_width_m + self.bike_lane_m + 0.5 * self.parking_m

    @property
    def directions(self) -> tuple[int, int]:
        """Indices into the travel directions (+x, +y, −x, −y) this street carries."""
        return (0, 2) if self.axis == 0 else (1, 3)

    @property
    def yaw_rad(self) -> float:
        return 0.0 if self.axis == 0 else 0.5 * math.pi

    def at(self, along_m: float, normal_m: float) -> np.ndarray:
        """City point at ``along_m`` on the street axis and signed ``normal_m`` off the centreline
        (+ = towards +y for axis 0, towards +x for axis 1)."""
        if self.axis == 0:
            return np.array([along_m, self.coord_m + normal_m])
        return np.array([self.coord_m + normal_m, along_m])

    def lane_point(self, k: int, along_m: float, right_m: float) -> np.ndarray:
        """City point of a road user heading in direction ``k`` at ``right_m`` right of the centre."""
        normal = np.array([0.0, 1.0]) if self.axis == 0 else np.array([1.0, 0.0])
        return self.at(along_m, right_m * float(_right(_DIRS[k]) @ normal))

    def side_heading(self, side: int) -> int:
        """Travel direction of the traffic next to kerb ``side`` (−1 / +1 in normal terms)."""
        if self.axis == 0:
            return 0 if side < 0 else 2
        return 1 if side > 0 else 3


@dataclass(frozen=True, eq=False)
class UrbanLayout:
    """The urban world: city-to-world pose, streets, static structures and annotated objects.

    Attributes:
        world_T_city: (4, 4) float64 pose of the city frame in the simulator's world frame.
        streets: every street of the grid (the main street first, then the main cross street).
        intersection_m: (2,) city xy of the main intersection's centre.
        static: structures (instance 0, category 0), world frame.
        objects: annotated boxes (parked cars first, then road users), instance ids 1..K.
        num_parked: how many of ``objects`` are parked cars.
        candidates: road users generated before the overlap check (for reports and tests).
    """

    world_T_city: np.ndarray
    streets: tuple[Street, ...]
    intersection_m: np.ndarray
    static: Boxes
    objects: Boxes
    num_parked: int
    candidates: int


class _Rows:
    """Box rows in the city frame: ``(cx, cy, cz, vx, vy, yaw, L, W, H, inst, cat, refl, w)``."""

    def __init__(self) -> None:
        self.rows: list[tuple] = []

    def add(self, xy, z0: float, length: float, width: float, height: float, yaw: float,
            refl: float, cat: int = 0, vel=(0.0, 0.0), yaw_rate: float = 0.0) -> None:
        self.rows.append((float(xy[0]), float(xy[1]), z0 + height / 2.0, float(vel[0]),
                          float(vel[1]), float(yaw), length, width, height, 0, cat, refl,
                          float(yaw_rate)))

    def boxes(self) -> Boxes:
        return Boxes.from_rows(self.rows) if self.rows else Boxes.empty()


def _to_world(b: Boxes, world_T_city: np.ndarray) -> Boxes:
    phi = math.atan2(world_T_city[1, 0], world_T_city[0, 0])
    c = b.center_m @ world_T_city[:3, :3].T + world_T_city[:3, 3]
    return Boxes(center_m=c, velocity_mps=rotate_xy(b.velocity_mps, phi), yaw_rad=b.yaw_rad + phi,
                 half_size_m=b.half_size_m.copy(), instance_id=b.instance_id.copy(),
                 category=b.category.copy(), reflectivity=b.reflectivity.copy(),
                 yaw_rate_rps=b.yaw_rate_rps.copy())


# --------------------------------------------------------------------------------------------
# overlap checks


def boxes_overlap_xy(ca, yaw_a, ha, cb, yaw_b, hb) -> np.ndarray:
    """Whether oriented rectangles overlap (separating axis test; arrays broadcast).

    ``ca``/``cb`` (..., 2) centres, ``yaw_a``/``yaw_b`` (...) headings, ``ha``/``hb`` (..., 2) half
    length and width. Touching rectangles count as not overlapping.
    """
    dx = np.asarray(cb)[..., 0] - np.asarray(ca)[..., 0]
    dy = np.asarray(cb)[..., 1] - np.asarray(ca)[..., 1]
    ca_, sa_ = np.cos(yaw_a), np.sin(yaw_a)
    cb_, sb_ = np.cos(yaw_b), np.sin(yaw_b)
    # |cos| and |sin| of the relative heading couple the two boxes' extents on each other's axes
    cr = np.abs(ca_ * cb_ + sa_ * sb_)
    sr = np.abs(sa_ * cb_ - ca_ * sb_)
    hax, hay, hbx, hby = ha[..., 0], ha[..., 1], hb[..., 0], hb[..., 1]
    sep = np.abs(dx * ca_ + dy * sa_) >= hax + hbx * cr + hby * sr          # a's x axis
    sep |= np.abs(-dx * sa_ + dy * ca_) >= hay + hbx * sr + hby * cr        # a's y axis
    sep |= np.abs(dx * cb_ + dy * sb_) >= hbx + hax * cr + hay * sr         # b's x axis
    sep |= np.abs(-dx * sb_ + dy * cb_) >= hby + hax * sr + hay * cr        # b's y axis
    return ~sep


def ego_box_poses(ego: EgoTrajectory, rig: RigSpec, times_s: np.ndarray):
    """The ego body as a box at ``times_s`` (S,): centres (S, 3), yaws (S,), half size (3,).

    The body spans the rig's ``ego_rear_m..ego_front_m`` and ``±ego_half_width_m`` and reaches
    0.3 m above the highest LiDAR.
    """
    yaw, pos = ego.yaw_xy(times_s)
    lx = 0.5 * (rig.ego_front_m + rig.ego_rear_m)
    height = max(l.position_m[2] for l in rig.lidars) + 0.3
    c = pos.copy()
    c[:, 0] += np.cos(yaw) * lx
    c[:, 1] += np.sin(yaw) * lx
    c[:, 2] = height / 2.0
    half = np.array([0.5 * (rig.ego_front_m - rig.ego_rear_m), rig.ego_half_width_m, height / 2.0])
    return c, yaw, half


def _sweeps(b: Boxes, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centres (S, M, 2) and yaws (S, M) of ``b`` at ``times`` (S,)."""
    if not (b.speed_mps.any() or b.yaw_rate_rps.any()):  # nothing moves
        return (np.broadcast_to(b.center_m[None, :, :2], (times.size, b.size, 2)),
                np.broadcast_to(b.yaw_rad[None], (times.size, b.size)))
    cen = np.stack([b.centers_at(t)[:, :2] for t in times])
    return cen, b.yaw_rad[None] + b.yaw_rate_rps[None] * times[:, None]


def _pair_conflicts(a: tuple, b: tuple, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    """Whether pairs (i[p], j[p]) of swept boxes overlap at any sample: (P,) bool.

    ``a`` and ``b`` are ``(centres (S, M, 2), yaws (S, M), inflated half sizes (M, 3), z (M,))``.
    Only the samples where the two footprint circles meet go through the separating-axis test.
    """
    out = np.zeros(i.size, bool)
    cen_a, yaw_a, half_a, z_a = a
    cen_b, yaw_b, half_b, z_b = b
    z_ok = np.abs(z_a[i] - z_b[j]) < half_a[i, 2] + half_b[j, 2]
    i, j, pair = i[z_ok], j[z_ok], np.flatnonzero(z_ok)
    if i.size == 0:
        return out
    reach = np.hypot(half_a[i, 0], half_a[i, 1]) + np.hypot(half_b[j, 0], half_b[j, 1])
    chunk = max(1, 4_000_000 // max(1, cen_a.shape[0]))
    for p0 in range(0, i.size, chunk):
        ii, jj, pp = i[p0:p0 + chunk], j[p0:p0 + chunk], np.arange(p0, min(i.size, p0 + chunk))
        d = cen_b[:, jj] - cen_a[:, ii]  # (S, P, 2)
        s_idx, p_idx = np.nonzero(np.hypot(d[..., 0], d[..., 1]) < reach[pp][None])
        if s_idx.size == 0:
            continue
        ia, jb = ii[p_idx], jj[p_idx]
        hit = boxes_overlap_xy(cen_a[s_idx, ia], yaw_a[s_idx, ia], half_a[ia, :2],
                               cen_b[s_idx, jb], yaw_b[s_idx, jb], half_b[jb, :2])
        out[pair[pp[np.unique(p_idx[hit])]]] = True
    return out


def _near_pairs(a: tuple, b: tuple, same: bool) -> tuple[np.ndarray, np.ndarray]:
    """Pairs of swept boxes whose bounding circles over the whole sweep meet (i < j when ``same``)."""
    def circles(sw):
        cen, _, half, _ = sw
        lo, hi = cen.min(axis=0), cen.max(axis=0)
        return 0.5 * (lo + hi), np.hypot(half[:, 0], half[:, 1]) + 0.5 * np.linalg.norm(hi - lo, axis=1)

    ma, ra = circles(a)
    mb, rb = circles(b)
    i_all, j_all = [np.zeros(0, np.int64)], [np.zeros(0, np.int64)]
    for a0 in range(0, ma.shape[0], 256):
        dist = np.linalg.norm(ma[a0:a0 + 256, None] - mb[None], axis=2)
        near = dist < ra[a0:a0 + 256, None] + rb[None]
        if same:
            near &= np.arange(a0, a0 + near.shape[0])[:, None] < np.arange(mb.shape[0])[None]
        ii, jj = np.nonzero(near)
        i_all.append(ii + a0)
        j_all.append(jj)
    return np.concatenate(i_all), np.concatenate(j_all)


def select_clear(static: Boxes, candidates: Boxes, ego: EgoTrajectory, rig: RigSpec,
                 duration_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Keep boxes that never overlap each other or the ego during ``[0, duration_s]``.

    Boxes are compared at times ``_CHECK_STEP_S`` apart with their half sizes inflated by half the
    clearance plus ``(speed + |yaw rate| · radius) · step / 2`` (how far a corner can move to the
    nearest sample), so clear samples imply a clear sequence. Candidates are taken greedily in
    order: one that conflicts with an earlier kept candidate is dropped.

    Returns:
        (static_keep (M,) bool: structures clear of the ego; keep (N,) bool over ``candidates``).
    """
    n = max(2, int(math.ceil(duration_s / _CHECK_STEP_S)) + 1)
    times = np.linspace(0.0, duration_s, n)
    step = times[1] - times[0]

    def swept(b: Boxes) -> tuple:
        pad = (b.speed_mps + np.abs(b.yaw_rate_rps) * b.radius_xy_m) * step / 2 + _CLEARANCE_M / 2
        half = b.half_size_m.copy()
        half[:, :2] += pad[:, None]
        return (*_sweeps(b, times), half, b.center_m[:, 2])

    ec, eyaw, ehalf = ego_box_poses(ego, rig, times)
    e_lx = abs(0.5 * (rig.ego_front_m + rig.ego_rear_m))
    e_pad = (ego.speed_mps + abs(ego.yaw_rate_rps) * (e_lx + math.hypot(*ehalf[:2]))) * step / 2
    e_half = ehalf + np.array([e_pad + _CLEARANCE_M / 2] * 2 + [0.0])
    ego_sw = (ec[:, None, :2], eyaw[:, None], e_half[None], ec[:1, 2])

    static_sw = swept(static)
    i, j = _near_pairs(static_sw, ego_sw, False)
    static_keep = np.ones(static.size, bool)
    static_keep[i[_pair_conflicts(static_sw, ego_sw, i, j)]] = False
    keep = np.zeros(candidates.size, bool)
    if candidates.size == 0:
        return static_keep, keep
    cand_sw = swept(candidates)
    blocked = np.zeros(candidates.size, bool)
    i, j = _near_pairs(cand_sw, ego_sw, False)
    blocked[i[_pair_conflicts(cand_sw, ego_sw, i, j)]] = True
    st = np.flatnonzero(static_keep)
    kept_sw = (static_sw[0][:, st], static_sw[1][:, st], static_sw[2][st], static_sw[3][st])
    i, j = _near_pairs(cand_sw, kept_sw, False)
    blocked[i[_pair_conflicts(cand_sw, kept_sw, i, j)]] = True
    i, j = _near_pairs(cand_sw, cand_sw, True)
    hit = _pair_conflicts(cand_sw, cand_sw, i, j)
    yields: dict[int, list[int]] = {}
    for a, b in zip(i[hit].tolist(), j[hit].tolist()):
        yields.setdefault(b, []).append(a)  # a < b: the later candidate yields
    for k in range(candidates.size):
        keep[k] = not blocked[k] and not any(keep[a] for a in yields.get(k, ()))
    return static_keep, keep


# --------------------------------------------------------------------------------------------
# layout


def _grid(rng: np.random.Generator, lo: float, hi: float, first: float, spacing, pad: float):
    """Street coordinates: ``first`` and steps of ``spacing`` both ways until beyond [lo, hi] ± pad."""
    coords = [first]
    x = first
    while x < hi + pad:
        x += rng.uniform(*spacing)
        coords.append(x)
    x = first
    while x > lo - pad:
        x -= rng.uniform(*spacing)
        coords.append(x)
    return sorted(coords)


def _side_street(rng: np.random.Generator, axis: int, coord: float) -> Street:
    return Street(axis=axis, coord_m=float(coord), lanes=1, lane_width_m=3.5, bike_lane_m=0.0,
                  parking_m=float(rng.uniform(2.1, 2.4)), sidewalk_m=float(rng.uniform(3.0, 4.5)),
                  trees=bool(rng.random() < 0.5))


def _segments(street: Street, crossing: list[Street], lo: float, hi: float) -> list[tuple]:
    """Along-street intervals between the kerbs of the crossing streets, clipped to [lo, hi]."""
    edges = sorted((c.coord_m - c.kerb_m, c.coord_m + c.kerb_m) for c in crossing)
    out, start = [], -np.inf
    for a, b in edges:
        out.append((start, a))
        start = b
    out.append((start, np.inf))
    res = []
    for a, b in out:
        a2, b2 = max(a, lo), min(b, hi)
        if b2 - a2 > 1.0:
            res.append((a2, b2, np.isfinite(a) and a >= lo, np.isfinite(b) and b <= hi))
    return res


def _buildings(rows: _Rows, rng: np.random.Generator, x0, x1, y0, y1, region) -> None:
    """Buildings around the perimeter of the block interior [x0, x1] × [y0, y1]."""
    bw, bh = x1 - x0, y1 - y0
    if bw < 8.0 or bh < 8.0:
        return
    rx0, rx1, ry0, ry1 = region

    def put(cx, cy, lx, ly):
        if cx + lx / 2 < rx0 or cx - lx / 2 > rx1 or cy + ly / 2 < ry0 or cy - ly / 2 > ry1:
            return
        tall = rng.random() < 0.15
        h = rng.uniform(25.0, 45.0) if tall else rng.uniform(6.0, 25.0)
        rows.add((cx, cy), 0.0, lx, ly, h, 0.0, rng.uniform(0.2, 0.5))

    def row(a0, a1, dmax):
        """Buildings along an edge from a0 to a1: list of (start, end, setback, depth)."""
        out, a = [], a0 + rng.uniform(0.0, 3.0)
        while a1 - a > 6.0:
            front = min(rng.uniform(10.0, 30.0), a1 - a)
            setback = rng.uniform(0.0, 1.5)
            depth = rng.uniform(min(8.0, dmax), dmax)
            out.append((a, a + front, setback, depth))
            gap = 0.4 if rng.random() < 0.5 else rng.uniform(2.0, 10.0)
            if rng.random() < 0.12:
                gap = rng.uniform(10.0, 20.0)  # an alley or a parking lot
            a += front + gap
        return out

    dmax_y = max(4.0, min(25.0, bh / 2.0 - 1.0))
    dmax_x = max(4.0, min(25.0, bw / 2.0 - 1.0))
    reach = {}
    for side in (-1, 1):  # rows facing the streets along x (south and north edges)
        items = row(x0, x1, dmax_y)
        reach[side] = max([s + d for _, _, s, d in items], default=0.0)
        for a, b, s, d in items:
            y = y0 + s + d / 2 if side < 0 else y1 - s - d / 2
            put(0.5 * (a + b), y, b - a, d)
    for side in (-1, 1):  # rows facing the streets along y, between the other two rows
        for a, b, s, d in row(y0 + reach[-1] + 0.5, y1 - reach[1] - 0.5, dmax_x):
            x = x0 + s + d / 2 if side < 0 else x1 - s - d / 2
            put(x, 0.5 * (a + b), d, b - a)


def _furniture(rows: _Rows, rng: np.random.Generator, st: Street, seg: tuple) -> None:
    """Signs, street lights and trees along both kerbs of one street segment."""
    s0, s1, open0, open1 = seg
    yaw = st.yaw_rad
    for side in (-1, 1):
        kerb = side * st.kerb_m
        for end, inward in ((s0, 1.0), (s1, -1.0)):  # a sign near each intersection
            if ((inward > 0 and open0) or (inward < 0 and open1)) and rng.random() < 0.7:
                s = end + inward * rng.uniform(5.0, 6.0)
                p = st.at(s, kerb + side * 0.35)
                rows.add(p, 0.0, 0.08, 0.08, 2.2, yaw, 0.4)
                rows.add(p, 2.21, 0.05, 0.6, 0.58, yaw, 0.9)  # panel facing the traffic
        lights = []
        s = s0 + rng.uniform(7.0, 10.0)
        while s < s1 - 7.0:
            lights.append(s)
            rows.add(st.at(s, kerb + side * 0.5), 0.0, 0.25, 0.25, 7.55, yaw, 0.45)
            rows.add(st.at(s, kerb - side * 0.59), 7.56, 0.2, 2.42, 0.24, yaw, 0.45)  # arm
            s += rng.uniform(25.0, 35.0)
        if not st.trees:
            continue
        s = s0 + 7.0 + rng.uniform(0.0, 4.0)
        while s < s1 - 7.0:
            if all(abs(s - q) > 2.3 for q in lights):
                p = st.at(s, kerb + side * 1.2)
                crown = rng.uniform(2.4, 3.2)
                rows.add(p, 0.0, 0.3, 0.3, 2.8, yaw, 0.3)
                rows.add(p, 2.81, crown, crown, rng.uniform(2.0, 3.5), yaw, 0.25)
            s += rng.uniform(8.0, 14.0)


def _traffic_lights(rows: _Rows, a: Street, b: Street) -> None:
    """A traffic-light pole with its head at each corner of the intersection of ``a`` and ``b``."""
    for sx in (-1, 1):
        for sy in (-1, 1):
            p = (b.coord_m + sx * (b.kerb_m + 0.6), a.coord_m + sy * (a.kerb_m + 0.6))
            rows.add(p, 0.0, 0.25, 0.25, 4.2, 0.0, 0.5)
            rows.add(p, 4.21, 0.35, 0.35, 1.0, 0.0, 0.6)


def _parked(rows: _Rows, rng: np.random.Generator, st: Street, seg: tuple, fraction: float,
            lo: float, hi: float) -> None:
    """Parked cars along both parking strips of a segment (none within 8 m of an intersection)."""
    s0, s1 = max(seg[0] + 8.0, lo), min(seg[1] - 8.0, hi)
    if st.parking_m <= 0.0 or s1 - s0 < 4.0:
        return
    for side in (-1, 1):
        heading = math.atan2(*_DIRS[st.side_heading(side)][::-1])
        s = s0 + rng.uniform(0.0, 3.0)
        while True:
            van = rng.random() < 0.12
            length = rng.uniform(5.0, 5.8) if van else rng.uniform(4.2, 5.0)
            if s + length > s1:
                break
            width = rng.uniform(1.95, 2.05) if van else rng.uniform(1.75, 1.95)
            height = rng.uniform(1.9, 2.4) if van else rng.uniform(1.4, 1.75)
            if rng.random() < fraction:
                p = st.at(s + length / 2, side * (st.parking_offset_m + rng.uniform(-0.1, 0.1)))
                rows.add(p, 0.0, length, width, height, heading + rng.uniform(-0.02, 0.02),
                         rng.uniform(0.15, 0.7), cat=_CAR)
            s += length + rng.uniform(0.8, 2.5)


def _sample_class(rng: np.random.Generator, speed: float) -> UrbanClass:
    """A vehicle class for a lane at ``speed``: large vehicles only where their speeds allow."""
    names = [n for n in ("car", "bus", "box_truck")
             if URBAN_CLASSES[n].speed_mps[0] <= speed <= URBAN_CLASSES[n].speed_mps[1]]
    w = np.array([URBAN_CLASSES[n].weight for n in names])
    return URBAN_CLASSES[names[int(rng.choice(len(names), p=w / w.sum()))]]


def _mover(rows: _Rows, rng: np.random.Generator, cls: UrbanClass, xy, heading: float,
           speed: float, yaw_rate: float = 0.0) -> None:
    length, width, height = (rng.uniform(*r) for r in (cls.length_m, cls.width_m, cls.height_m))
    vel = (speed * math.cos(heading), speed * math.sin(heading))
    rows.add(xy, 0.0, length, width, height, heading, rng.uniform(0.15, 0.7),
             cat=CATEGORY_INDEX[cls.category], vel=vel, yaw_rate=yaw_rate)


def _turn(rows: _Rows, rng: np.random.Generator, a: Street, b: Street, k_in: int, left: bool,
          cls: UrbanClass, t_mid: float, duration: float, lane: str = "travel") -> bool:
    """A road user turning through the intersection of ``a`` (along x) and ``b`` (along y).

    It approaches in direction ``k_in`` in the inner (left turn) or outer (right turn) travel
    lane, or the bike lane, and follows the circular arc of radius ``ρ`` tangent to the approach and
    exit lane lines; at ``t_mid`` it is part-way through the quarter turn. Returns False when no
    radius keeps the arc clear of the inner kerb corner.
    """
    x = np.array([b.coord_m, a.coord_m])
    k_out = (k_in + (1 if left else 3)) % 4
    d_in, d_out = _DIRS[k_in], _DIRS[k_out]
    s_in = a if k_in % 2 == 0 else b
    s_out = a if k_out % 2 == 0 else b
    if lane == "bike":
        o_in, o_out = s_in.bike_offset_m, s_out.bike_offset_m
    else:
        o_in = s_in.lane_offset_m(0 if left else s_in.lanes - 1)
        o_out = s_out.lane_offset_m(0 if left else s_out.lanes - 1)
    q = x + o_in * _right(d_in) + o_out * _right(d_out)  # where the two lane lines cross
    corner = x - s_out.kerb_m * d_in + s_in.kerb_m * d_out  # the kerb corner inside the turn
    big = cls.length_m[0] > 6.0
    if lane == "bike":
        rho_range = (6.7, 8.5)
    elif left:
        rho_range = (13.0, 18.0) if big else (10.0, 18.0)
    else:
        rho_range = (7.0, 12.0)
    width = cls.width_m[1]
    for _ in range(8):
        rho = rng.uniform(*rho_range)
        centre = q - rho * d_in + rho * d_out
        if np.linalg.norm(corner - centre) + width / 2 + 0.4 < rho:
            break
    else:
        return False
    w_cap = 0.8 if lane == "bike" else 0.6
    speed = float(np.clip(rng.uniform(0.25, w_cap) * rho, *cls.speed_mps))
    w_abs = speed / rho
    if w_abs > w_cap:
        return False
    sigma = 1.0 if left else -1.0
    half = w_abs * duration / math.pi  # half the swept fraction of the quarter turn
    lo, hi = 0.1 + half, 0.9 - half
    u = rng.uniform(lo, hi) if lo < hi else 0.5
    ang = sigma * u * 0.5 * math.pi
    radial, head = _rot2(-rho * d_out, ang), _rot2(d_in, ang)
    back = -sigma * w_abs * t_mid  # rewind from t_mid to time 0 along the circle
    p0, h0 = centre + _rot2(radial, back), _rot2(head, back)
    _mover(rows, rng, cls, p0, math.atan2(h0[1], h0[0]), speed, sigma * w_abs)
    return True


def build_urban(rig: RigSpec, ego: EgoTrajectory, *, duration_s: float, rng: np.random.Generator,
                max_range_m: float = 110.0, traffic_window_m: float = 80.0,
                parking_fraction: float = 0.6, pedestrians: int = 24,
                cyclists: int = 8) -> UrbanLayout:
    """Build the urban world around ``ego`` (world frame) for ``[0, duration_s]``; see the module
    docstring. Deterministic for a given ``rng`` state."""
    # city frame: turned by half the ego's heading change, the ego's lateral range centred on its lane
    times = np.linspace(0.0, duration_s, 64)
    phi = 0.5 * ego.yaw_rate_rps * duration_s
    lane_w = float(rng.uniform(3.3, 3.5))
    ego_lane = int(rng.integers(0, 2))
    _, pos_e = ego.yaw_xy(times)
    c, s = math.cos(phi), math.sin(phi)
    rel = np.stack([c * pos_e[:, 0] + s * pos_e[:, 1], -s * pos_e[:, 0] + c * pos_e[:, 1]], 1)
    y_lane = -(ego_lane + 0.5) * lane_w
    off = np.array([-rel[0, 0], y_lane - 0.5 * (rel[:, 1].min() + rel[:, 1].max())])
    city_T_world = np.eye(4)
    city_T_world[:2, :2] = [[c, s], [-s, c]]
    city_T_world[:2, 3] = off
    world_T_city = np.linalg.inv(city_T_world)
    ego_c = rel + off  # the ego's path in the city frame
    ex0, ex1 = ego_c[:, 0].min(), ego_c[:, 0].max()
    ey0, ey1 = ego_c[:, 1].min(), ego_c[:, 1].max()
    reach = max_range_m + 20.0
    region = (ex0 - reach, ex1 + reach, ey0 - reach, ey1 + reach)

    # streets
    x_int = float(rng.uniform(18.0, 30.0)) + ego_c[0, 0]
    main = Street(0, 0.0, 2, lane_w, 1.6, 2.3, float(rng.uniform(3.5, 5.0)), True)
    cross = Street(1, x_int, 2, lane_w, 1.6, 2.3, float(rng.uniform(3.5, 5.0)), True)
    xs = _grid(rng, region[0], region[1], x_int, (70.0, 95.0), 60.0)
    ys = _grid(rng, region[2], region[3], 0.0, (55.0, 75.0), 60.0)
    along_x = [main] + [_side_street(rng, 0, y) for y in ys if y != 0.0]
    along_y = [cross] + [_side_street(rng, 1, x) for x in xs if x != x_int]
    along_x.sort(key=lambda t: t.coord_m)
    along_y.sort(key=lambda t: t.coord_m)
    streets = (main, cross) + tuple(t for t in along_x + along_y if t is not main and t is not cross)

    # static structures
    st_rows = _Rows()
    for xa, xb in zip(along_y[:-1], along_y[1:]):
        for ya, yb in zip(along_x[:-1], along_x[1:]):
            _buildings(st_rows, rng, xa.coord_m + xa.building_line_m, xb.coord_m - xb.building_line_m,
                       ya.coord_m + ya.building_line_m, yb.coord_m - yb.building_line_m, region)
    for st in streets:
        crossing = along_y if st.axis == 0 else along_x
        lo, hi = (region[0], region[1]) if st.axis == 0 else (region[2], region[3])
        if not (region[2] if st.axis == 0 else region[0]) <= st.coord_m <= (
                region[3] if st.axis == 0 else region[1]):
            continue
        for seg in _segments(st, crossing, lo, hi):
            _furniture(st_rows, rng, st, seg)
    for a in along_x:
        for b in along_y:
            if region[0] <= b.coord_m <= region[1] and region[2] <= a.coord_m <= region[3]:
                _traffic_lights(st_rows, a, b)
    static = _to_world(st_rows.boxes(), world_T_city)

    # parked cars, within sensor range of the ego's path
    park = _Rows()
    pr = (ex0 - max_range_m, ex1 + max_range_m, ey0 - max_range_m, ey1 + max_range_m)
    for st in streets:
        lo, hi = (pr[0], pr[1]) if st.axis == 0 else (pr[2], pr[3])
        if not (pr[2] if st.axis == 0 else pr[0]) <= st.coord_m <= (pr[3] if st.axis == 0 else pr[1]):
            continue
        for seg in _segments(st, along_y if st.axis == 0 else along_x, lo, hi):
            _parked(park, rng, st, seg, parking_fraction, lo, hi)
    num_parked_cand = len(park.rows)

    # road users, in priority order
    t_mid = 0.5 * duration_s
    mv = _Rows()
    car = URBAN_CLASSES["car"]
    v_e = ego.speed_mps
    lane_speed = float(np.clip(v_e + rng.uniform(-1.0, 1.0), *car.speed_mps))
    drift = (lane_speed - v_e) * duration_s
    ego_y = main.lane_offset_m(ego_lane)
    x_e0 = ego_c[0, 0]
    ahead = x_e0 + rig.ego_front_m + rng.uniform(8.0, 15.0) + max(0.0, -drift)
    behind = x_e0 + rig.ego_rear_m - rng.uniform(8.0, 15.0) - max(0.0, drift)
    w_lo, w_hi = ex0 - traffic_window_m - 15.0 * duration_s, ex1 + traffic_window_m + 15.0 * duration_s

    def lane_fill(out: _Rows, st: Street, k: int, right_m: float, start: float, stop: float,
                  speed: float) -> None:
        """Vehicles at ``speed`` from bumper position ``start`` towards ``stop`` (either way)."""
        step = 1.0 if stop > start else -1.0
        heading = math.atan2(_DIRS[k][1], _DIRS[k][0])
        a = start
        while step * (stop - a) > 0:
            cls = _sample_class(rng, speed)
            length = rng.uniform(*cls.length_m)
            centre = a + step * length / 2
            p = st.lane_point(k, centre, right_m + rng.uniform(-0.15, 0.15))
            out.add(p, 0.0, length, rng.uniform(*cls.width_m), rng.uniform(*cls.height_m), heading,
                    rng.uniform(0.15, 0.7), cat=CATEGORY_INDEX[cls.category], vel=speed * _DIRS[k])
            a = centre + step * (length / 2 + rng.uniform(6.0, 30.0))

    ego_ahead, ego_behind = _Rows(), _Rows()  # the ego's lane: a leader and a follower first
    lane_fill(ego_ahead, main, 0, ego_y, ahead, w_hi, lane_speed)
    lane_fill(ego_behind, main, 0, ego_y, behind, w_lo, lane_speed)
    mv.rows += ego_ahead.rows[:1] + ego_behind.rows[:1]

    for _ in range(2):  # a bus or box truck turning left through the main intersection
        _turn(mv, rng, main, cross, int(rng.integers(0, 4)), True,
                        URBAN_CLASSES["bus" if rng.random() < 0.6 else "box_truck"], t_mid,
                        duration_s)
    for k_in in range(4):
        for left in (True, False):
            if rng.random() < 0.75:
                _turn(mv, rng, main, cross, k_in, left, car, t_mid, duration_s)
    for _ in range(4):  # crossing the main intersection on the cross street
        k = int(rng.choice(cross.directions))
        speed = rng.uniform(5.0, 13.0)
        mid = cross.lane_point(k, main.coord_m + rng.uniform(-main.kerb_m, main.kerb_m),
                               cross.lane_offset_m(int(rng.integers(0, cross.lanes))))
        _mover(mv, rng, car, mid - speed * _DIRS[k] * t_mid, math.atan2(*_DIRS[k][::-1]), speed)
    cyc = URBAN_CLASSES["cyclist"]
    for n in range(cyclists):
        if n % 4 == 3:
            _turn(mv, rng, main, cross, int(rng.integers(0, 4)), False, cyc, t_mid, duration_s,
                  lane="bike")
            continue
        st = main if rng.random() < 0.6 else cross
        k = int(rng.choice(st.directions))
        centre = (x_e0 if st.axis == 0 else main.coord_m) + rng.uniform(-60.0, 60.0)
        p = st.lane_point(k, centre, st.bike_offset_m + rng.uniform(-0.1, 0.1))
        _mover(mv, rng, cyc, p, math.atan2(*_DIRS[k][::-1]), rng.uniform(*cyc.speed_mps))
    ped = URBAN_CLASSES["pedestrian"]
    for st, other in ((main, cross), (cross, main)):  # crosswalks of the main intersection
        for sgn in (-1.0, 1.0):
            if rng.random() < 0.7:
                along = other.coord_m + sgn * (other.kerb_m + 2.0)
                k = int(rng.choice((1, 3) if st.axis == 0 else (0, 2)))
                speed = rng.uniform(*ped.speed_mps)
                mid = st.at(along, rng.uniform(-st.kerb_m + 0.5, st.kerb_m - 0.5))
                _mover(mv, rng, ped, mid - speed * _DIRS[k] * t_mid, math.atan2(*_DIRS[k][::-1]),
                       speed)
    near = [t for t in streets
            if abs(t.coord_m - (0.5 * (ey0 + ey1) if t.axis == 0 else 0.5 * (ex0 + ex1))) < 55.0]
    for _ in range(pedestrians):  # along the sidewalks near the ego
        st = near[int(rng.integers(0, len(near)))]
        side = int(rng.choice((-1, 1)))
        centre = 0.5 * (ex0 + ex1) if st.axis == 0 else 0.5 * (ey0 + ey1)
        along = centre + rng.uniform(-45.0, 45.0)
        crossing = along_y if st.axis == 0 else along_x
        if any(abs(along - c.coord_m) < c.kerb_m + 1.0 for c in crossing):
            continue
        normal = side * (st.kerb_m + rng.uniform(1.8, max(1.9, st.sidewalk_m - 0.5)))
        k = int(rng.choice(st.directions))
        _mover(mv, rng, ped, st.at(along, normal), math.atan2(*_DIRS[k][::-1]),
               rng.uniform(*ped.speed_mps))
    # turning at the other intersections in the traffic window
    for a in along_x:
        for b in along_y:
            if (a is main and b is cross) or not (w_lo <= b.coord_m <= w_hi) or abs(
                    a.coord_m - 0.5 * (ey0 + ey1)) > traffic_window_m:
                continue
            for k_in in range(4):
                for left in (True, False):
                    if rng.random() < 0.2:
                        _turn(mv, rng, a, b, k_in, left, car, t_mid, duration_s)
    # the lanes' traffic, both directions, every street in the traffic window
    mv.rows += ego_ahead.rows[1:] + ego_behind.rows[1:]
    for st in streets:
        if st.axis == 0:
            if abs(st.coord_m - 0.5 * (ey0 + ey1)) > traffic_window_m:
                continue
            lo, hi = w_lo, w_hi
        else:
            if not w_lo <= st.coord_m <= w_hi:
                continue
            lo = ey0 - traffic_window_m - 15.0 * duration_s
            hi = ey1 + traffic_window_m + 15.0 * duration_s
        for k in st.directions:
            for j in range(st.lanes):
                if st is main and k == 0 and j == ego_lane:
                    continue
                speed = rng.uniform(*car.speed_mps)
                forward = k < 2
                start = (lo if forward else hi) + (1 if forward else -1) * rng.uniform(0.0, 15.0)
                lane_fill(mv, st, k, st.lane_offset_m(j), start, hi if forward else lo, speed)

    parked = _to_world(park.boxes(), world_T_city)
    movers = _to_world(mv.boxes(), world_T_city)
    candidates = Boxes.concat(parked, movers)
    static_keep, keep = select_clear(static, candidates, ego, rig, duration_s)
    objects = candidates.take(keep)
    objects = Boxes(objects.center_m, objects.velocity_mps, objects.yaw_rad, objects.half_size_m,
                    np.arange(1, objects.size + 1, dtype=np.int32), objects.category,
                    objects.reflectivity, objects.yaw_rate_rps)
    return UrbanLayout(world_T_city=world_T_city, streets=streets,
                       intersection_m=np.array([x_int, 0.0]), static=static.take(static_keep),
                       objects=objects, num_parked=int(keep[:num_parked_cand].sum()),
                       candidates=int(movers.size))
