"""Per-point semantic classes (the ``sem`` label): each data set's class list and how its raw
classes map onto it.

The class list of a run comes from its data set (``data.sem_classes``, filled by the
``${sem_classes:<data set>}`` resolver): the synthetic world's 6, SemanticKITTI's 19 (its
``learning_map``), nuScenes-lidarseg's 16 (the lidarseg challenge's). ``sem`` holds an index
into that list per point, -1 where the class is unknown or folded away (SemanticKITTI's
unlabelled, outlier, other-structure and other-object; nuScenes' noise, animals, ...).
"""

from __future__ import annotations

import numpy as np

#: the synthetic world's classes, and the class of each material a ray can hit
#: (ground, curb, building, pole, trunk, crown, vehicle, pedestrian)
SYNTHETIC_CLASSES = ("ground", "vehicle", "pedestrian", "building", "vegetation", "pole")
_FROM_MATERIAL = np.array([0, 0, 3, 5, 4, 4, 1, 2], np.int8)

#: SemanticKITTI's 19 evaluated classes (semantic-kitti.yaml, learning_map 1..19)
SEMANTICKITTI_CLASSES = ("car", "bicycle", "motorcycle", "truck", "other-vehicle", "person", "bicyclist",
                         "motorcyclist", "road", "parking", "sidewalk", "other-ground", "building", "fence",
                         "vegetation", "trunk", "terrain", "pole", "traffic-sign")
#: raw SemanticKITTI id -> index into SEMANTICKITTI_CLASSES (moving classes onto their static
#: ones, as its learning_map; ids not listed are unknown)
SEMANTICKITTI_MAP = {10: 0, 11: 1, 13: 4, 15: 2, 16: 4, 18: 3, 20: 4, 30: 5, 31: 6, 32: 7, 40: 8, 44: 9, 48: 10,
                     49: 11, 50: 12, 51: 13, 60: 8, 70: 14, 71: 15, 72: 16, 80: 17, 81: 18,
                     252: 0, 253: 6, 254: 5, 255: 7, 256: 4, 257: 4, 258: 3, 259: 4}

#: nuScenes-lidarseg's 16 challenge classes
NUSCENES_CLASSES = ("barrier", "bicycle", "bus", "car", "construction_vehicle", "motorcycle", "pedestrian",
                    "traffic_cone", "trailer", "truck", "driveable_surface", "other_flat", "sidewalk", "terrain",
                    "manmade", "vegetation")
#: nuScenes category name -> index into NUSCENES_CLASSES (the devkit's challenge mapping;
#: categories not listed, e.g. noise, animal, static.other, vehicle.ego, are unknown)
NUSCENES_MAP = {
    "movable_object.barrier": 0, "vehicle.bicycle": 1, "vehicle.bus.bendy": 2, "vehicle.bus.rigid": 2,
    "vehicle.car": 3, "vehicle.construction": 4, "vehicle.motorcycle": 5, "human.pedestrian.adult": 6,
    "human.pedestrian.child": 6, "human.pedestrian.construction_worker": 6, "human.pedestrian.police_officer": 6,
    "movable_object.trafficcone": 7, "vehicle.trailer": 8, "vehicle.truck": 9, "flat.driveable_surface": 10,
    "flat.other": 11, "flat.sidewalk": 12, "flat.terrain": 13, "static.manmade": 14, "static.vegetation": 15,
}

CLASS_LISTS = {"synthetic": SYNTHETIC_CLASSES, "semantickitti": SEMANTICKITTI_CLASSES, "nuscenes": NUSCENES_CLASSES}


def semantic_classes(data_set: str) -> list[str] | None:
    """The semantic class list of a built-in data set (None: it has none), for the
    ``${sem_classes:...}`` resolver."""
    return list(CLASS_LISTS[data_set]) if data_set in CLASS_LISTS else None


def lookup_table(mapping: dict[int, int], size: int) -> np.ndarray:
    """A (size,) int16 table from raw id to class index, -1 for ids the mapping leaves out."""
    table = np.full(size, -1, np.int16)
    for raw, cls in mapping.items():
        table[raw] = cls
    return table


def semantic_from_material(frame) -> np.ndarray | None:
    """The synthetic class of each point from what its ray hit (``attributes["material"]``);
    None for a frame without materials (a real data set that gives no ``sem`` itself)."""
    m = frame.attributes.get("material")
    if m is None or frame.meta.get("source") != "synthetic":
        return None
    return np.where(m >= 0, _FROM_MATERIAL[np.clip(m, 0, len(_FROM_MATERIAL) - 1)], -1).astype(np.int8)
