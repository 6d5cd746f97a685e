"""Synthetic frames written in nuScenes' official layout (JSON tables with tokens, lidar files in
the sensor frame, boxes in the global frame with nuScenes' w, l, h order, lidarseg), so that the
nuScenes reader can be tested on a data set whose every number is known: what it reads back must
be what was exported."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from mtlfw.data.semantic import NUSCENES_CLASSES

#: lidarseg categories (name, index) as nuScenes numbers them (the ones the export uses, and noise)
CATEGORIES = {"noise": 0, "human.pedestrian.adult": 2, "vehicle.car": 17, "flat.driveable_surface": 24,
              "flat.sidewalk": 26, "static.manmade": 28, "static.vegetation": 30, "animal": 1}
#: the synthetic materials (ground, curb, building, pole, trunk, crown, vehicle, pedestrian) as categories
_MATERIAL_CATEGORY = ["flat.driveable_surface", "flat.sidewalk", "static.manmade", "static.manmade",
                      "static.vegetation", "static.vegetation", "vehicle.car", "human.pedestrian.adult"]
#: where the lidar sits on the ego vehicle (translation, and a yaw of the sensor frame)
SENSOR_T = np.array([0.94, 0.0, 1.84])
SENSOR_YAW = np.pi / 2  # nuScenes' LIDAR_TOP looks to the right: its x axis is the ego's -y


def token(*parts) -> str:
    return hashlib.md5("/".join(map(str, parts)).encode()).hexdigest()


def yaw_quat(yaw: float) -> list[float]:
    return [float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2))]


def rigid(yaw: float, t) -> np.ndarray:
    m = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    m[:2, :2] = [[c, -s], [s, c]]
    m[:3, 3] = t
    return m


def export(frames, root: Path, version: str = "v1.0-mini", scene: str = "scene-0061", poses=None,
           sweeps: dict[int, list] | None = None, lidarseg: bool = True) -> dict:
    """Write ``frames`` (ego-frame mtlfw frames with a ``material`` attribute) as the keyframes of
    one scene. ``poses``: per frame (yaw, (x, y, z)) of ego in the global frame; ``sweeps``: per
    keyframe index, earlier frames (each with its own pose in ``poses`` under key (i, k)) written
    as its non-key sweeps. Returns what was written, per frame: the global boxes, the poses and
    the category of every point."""
    vdir = root / version
    vdir.mkdir(parents=True, exist_ok=True)
    (root / "samples" / "LIDAR_TOP").mkdir(parents=True, exist_ok=True)
    (root / "sweeps" / "LIDAR_TOP").mkdir(parents=True, exist_ok=True)
    (root / "lidarseg" / version).mkdir(parents=True, exist_ok=True)
    poses = poses or {}
    sweeps = sweeps or {}
    tables: dict[str, list] = {n: [] for n in ("sample", "sample_data", "ego_pose", "calibrated_sensor", "sample_annotation",
                                               "instance", "category", "scene", "log", "map", "sensor", "lidarseg")}
    sensor_tok, cal_tok, log_tok, scene_tok = token("sensor"), token("cal"), token("log"), token("scene", scene)
    tables["sensor"].append({"token": sensor_tok, "channel": "LIDAR_TOP", "modality": "lidar"})
    tables["calibrated_sensor"].append({"token": cal_tok, "sensor_token": sensor_tok, "translation": SENSOR_T.tolist(),
                                        "rotation": yaw_quat(SENSOR_YAW), "camera_intrinsic": []})
    tables["log"].append({"token": log_tok, "logfile": "synthetic", "vehicle": "n015", "date_captured": "2026-01-01",
                          "location": "synthetic"})
    tables["map"].append({"token": token("map"), "log_tokens": [log_tok], "category": "semantic_prior",
                          "filename": "maps/none.png"})
    for name, idx in CATEGORIES.items():
        tables["category"].append({"token": token("cat", name), "name": name, "description": "", "index": idx})
    sensor = rigid(SENSOR_YAW, SENSOR_T)
    out = {"global_boxes": [], "poses": [], "categories": []}
    sample_tokens = [token("sample", scene, i) for i in range(len(frames))]
    prev_sd = ""

    def write_sd(f, key: str, pose: np.ndarray, time_us: int, is_key: bool, sample_tok: str, prev: str) -> str:
        sd_tok = token("sd", key)
        ego_tok = token("ego", key)
        yaw = float(np.arctan2(pose[1, 0], pose[0, 0]))
        tables["ego_pose"].append({"token": ego_tok, "timestamp": time_us, "rotation": yaw_quat(yaw),
                                   "translation": pose[:3, 3].tolist()})
        p_sensor = (f.points[:, :3].astype(np.float64) - SENSOR_T) @ sensor[:3, :3]  # ego -> sensor: R^T (p - t)
        raw = np.c_[p_sensor, f.points[:, 3] * 255.0, f.attributes.get("ring", np.zeros(f.num_points))].astype(np.float32)
        folder = "samples" if is_key else "sweeps"
        fname = f"{folder}/LIDAR_TOP/n015-synthetic__LIDAR_TOP__{time_us}.pcd.bin"
        raw.tofile(root / fname)
        tables["sample_data"].append({"token": sd_tok, "sample_token": sample_tok, "ego_pose_token": ego_tok,
                                      "calibrated_sensor_token": cal_tok, "timestamp": time_us, "fileformat": "pcd",
                                      "is_key_frame": is_key, "height": 0, "width": 0, "filename": fname, "prev": prev,
                                      "next": ""})
        if prev:
            next(r for r in tables["sample_data"] if r["token"] == prev)["next"] = sd_tok
        return sd_tok

    for i, f in enumerate(frames):
        yaw, t = poses.get(i, (0.1 * i, (600.0 + 5 * i, 1600.0 - 2 * i, 0.0)))
        pose = rigid(yaw, t)
        time_us = 1_500_000_000_000_000 + i * 500_000
        for k, (sf, (syaw, st)) in enumerate(sweeps.get(i, [])):  # oldest first
            prev_sd = write_sd(sf, f"sweep{i}-{k}", rigid(syaw, st), time_us - (len(sweeps[i]) - k) * 50_000, False,
                               sample_tokens[i], prev_sd)
        sd_tok = write_sd(f, f"key{i}", pose, time_us, True, sample_tokens[i], prev_sd)
        prev_sd = sd_tok
        tables["sample"].append({"token": sample_tokens[i], "timestamp": time_us, "scene_token": scene_tok,
                                 "prev": sample_tokens[i - 1] if i else "",
                                 "next": sample_tokens[i + 1] if i + 1 < len(frames) else ""})
        gboxes = []
        for j, (b, lab) in enumerate(zip(f.boxes, f.box_labels, strict=True)):
            c = pose[:3, :3] @ b[:3].astype(np.float64) + pose[:3, 3]
            cat = ("vehicle.car", "human.pedestrian.adult")[int(lab)]
            inst = token("inst", i, j)
            ann = token("ann", i, j)
            tables["instance"].append({"token": inst, "category_token": token("cat", cat), "nbr_annotations": 1,
                                       "first_annotation_token": ann, "last_annotation_token": ann})
            n_in = 1 + j  # any positive count (the reader only drops boxes with 0)
            tables["sample_annotation"].append({"token": ann, "sample_token": sample_tokens[i], "instance_token": inst,
                                                "visibility_token": "4", "attribute_tokens": [], "translation": c.tolist(),
                                                "size": [float(b[4]), float(b[3]), float(b[5])],
                                                "rotation": yaw_quat(float(b[6]) + yaw), "prev": "", "next": "",
                                                "num_lidar_pts": n_in, "num_radar_pts": 0})
            gboxes.append([*c, float(b[3]), float(b[4]), float(b[5]), float(b[6]) + yaw])
        mat = f.attributes["material"]
        cats = np.array([CATEGORIES[_MATERIAL_CATEGORY[m]] if m >= 0 else 0 for m in mat], np.uint8)
        cats[::97] = CATEGORIES["noise"]  # some noise, unknown for every task
        cats[5::211] = CATEGORIES["animal"]  # a category outside the 16
        if lidarseg:
            seg = f"lidarseg/{version}/{sd_tok}_lidarseg.bin"
            cats.tofile(root / seg)
            tables["lidarseg"].append({"token": sd_tok, "sample_data_token": sd_tok, "filename": seg})
        out["global_boxes"].append(np.array(gboxes).reshape(-1, 7))
        out["poses"].append(pose)
        out["categories"].append(cats)
    tables["scene"].append({"token": scene_tok, "log_token": log_tok, "nbr_samples": len(frames), "name": scene,
                            "description": "synthetic", "first_sample_token": sample_tokens[0],
                            "last_sample_token": sample_tokens[-1]})
    for name, rows in tables.items():
        if name == "lidarseg" and not lidarseg:
            continue
        (vdir / f"{name}.json").write_text(json.dumps(rows))
    return out


def sem_of(categories: np.ndarray) -> np.ndarray:
    """The 16-class index the reader should give each exported category (-1: unknown)."""
    names = {v: k for k, v in CATEGORIES.items()}
    by_name = {"vehicle.car": "car", "human.pedestrian.adult": "pedestrian", "flat.driveable_surface": "driveable_surface",
               "flat.sidewalk": "sidewalk", "static.manmade": "manmade", "static.vegetation": "vegetation"}
    return np.array([NUSCENES_CLASSES.index(by_name[names[c]]) if names[c] in by_name else -1 for c in categories])
