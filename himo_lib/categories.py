"""Argoverse 2 annotation categories and HiMo's evaluation buckets (reference-method.md §2.3).

Index 0 is NONE (background); 1..30 are av2's ``AnnotationCategories`` in alphabetical order,
the convention of the reference's ``flow_category_indices``.
"""

from __future__ import annotations

__all__ = ["CATEGORIES", "CATEGORY_INDEX", "CAR", "OTHER_VEHICLES", "BUCKETS", "category_index"]

CATEGORIES: tuple[str, ...] = (
    "NONE",
    "ANIMAL", "ARTICULATED_BUS", "BICYCLE", "BICYCLIST", "BOLLARD", "BOX_TRUCK", "BUS",
    "CONSTRUCTION_BARREL", "CONSTRUCTION_CONE", "DOG", "LARGE_VEHICLE", "MESSAGE_BOARD_TRAILER",
    "MOBILE_PEDESTRIAN_CROSSING_SIGN", "MOTORCYCLE", "MOTORCYCLIST", "OFFICIAL_SIGNALER",
    "PEDESTRIAN", "RAILED_VEHICLE", "REGULAR_VEHICLE", "SCHOOL_BUS", "SIGN", "STOP_SIGN",
    "STROLLER", "TRAFFIC_LIGHT_TRAILER", "TRUCK", "TRUCK_CAB", "VEHICULAR_TRAILER", "WHEELCHAIR",
    "WHEELED_DEVICE", "WHEELED_RIDER",
)
CATEGORY_INDEX: dict[str, int] = {name: i for i, name in enumerate(CATEGORIES)}

#: HiMo's CAR bucket: REGULAR_VEHICLE only.
CAR: frozenset[int] = frozenset({CATEGORY_INDEX["REGULAR_VEHICLE"]})
#: HiMo's OTHERS bucket (OTHER_VEHICLES): buses, trucks, trailers, large and railed vehicles.
OTHER_VEHICLES: frozenset[int] = frozenset(CATEGORY_INDEX[n] for n in (
    "ARTICULATED_BUS", "BOX_TRUCK", "BUS", "LARGE_VEHICLE", "RAILED_VEHICLE", "SCHOOL_BUS",
    "TRUCK", "TRUCK_CAB", "VEHICULAR_TRAILER"))
#: Evaluated buckets in table order. Pedestrians, wheeled VRUs and background are not evaluated.
BUCKETS: dict[str, frozenset[int]] = {"CAR": CAR, "OTHERS": OTHER_VEHICLES}


def category_index(name: str) -> int:
    """Index of an av2 category name (``"REGULAR_VEHICLE"`` → 19); unknown names map to 0."""
    return CATEGORY_INDEX.get(name.upper(), 0)
