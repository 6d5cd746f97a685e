"""KITTI 3D object detection: velodyne scans with their ``label_2`` boxes, in the ego frame.

The layout is KITTI's own::

    <root>/training/velodyne/<id>.bin    float32 x, y, z, reflectance per point
    <root>/training/label_2/<id>.txt     one object a line (15 fields)
    <root>/training/calib/<id>.txt       P0..P3, R0_rect, Tr_velo_to_cam
    <root>/training/image_2/<id>.png     optional: its size bounds the camera's field of view
    <root>/ImageSets/{train,val,test}.txt  optional: the frame ids of each split
    <root>/testing/{velodyne,calib}/     unlabelled frames (split="testing")

Frames come out in mtlfw's ego frame (x forward, y left, z up, z = 0 on the road under the car):
the velodyne frame moved up by ``sensor_height`` (1.73 m, the sensor's height above the road).
Intensity is KITTI's reflectance, already on mtlfw's [0, 1] scale. Boxes go from the rectified
camera frame (location = the bottom centre, sizes h, w, l, ``rotation_y`` about the camera's y
axis) to the ego frame through ``R0_rect`` and ``Tr_velo_to_cam``.

KITTI gives FG and IP only: points inside a box of a mapped class are foreground with their part
location; points inside a DontCare or unmapped box, and every point outside the front camera's
field of view (KITTI annotates only what that camera sees), are unknown (-1 / NaN: losses and
metrics skip them). DA, GC and GH are not in KITTI: those tasks skip its frames. Each box keeps
its KITTI difficulty (0 easy, 1 moderate, 2 hard, -1 none) in ``meta["difficulty"]``, and the
frame its camera's view (``meta["scored_view"]``): detection is scored there alone, as KITTI's
evaluation does.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from mtlfw.data.cache import cache_folder, cached, source_keyed_path
from mtlfw.data.frame import Frame
from mtlfw.geometry.boxes import box_local_coords, points_in_boxes

#: bump when the derived frames change (their cache is keyed by it)
LABEL_VERSION = 3  # 2: meta['scored_view']; 3: meta['annotated_boxes'] of testing frames
#: the velodyne's height above the road in KITTI's recording car (metres)
SENSOR_HEIGHT = 1.73
#: KITTI's classes onto mtlfw's (configurable per data set); others, and DontCare, are not objects
DEFAULT_CLASS_MAP = {"VEHICLE": ["Car", "Van", "Truck"], "PEDESTRIAN": ["Pedestrian", "Person_sitting"]}
#: KITTI's image size where a frame's image_2 is absent (its images are 1224-1242 x 370-376)
DEFAULT_IMAGE_SIZE = (1242, 375)
#: KITTI's difficulty levels: the least bbox height (px), the most occlusion level and truncation
DIFFICULTY = ((40.0, 0, 0.15), (25.0, 1, 0.30), (25.0, 2, 0.50))
LABEL_FIELDS = 15


@dataclass(frozen=True)
class Calib:
    """One frame's calibration: ``P2`` (3, 4) projects rectified camera points into image_2,
    ``R0_rect`` (3, 3), ``Tr_velo_to_cam`` (3, 4)."""

    P2: np.ndarray
    R0_rect: np.ndarray
    Tr_velo_to_cam: np.ndarray

    def velo_to_rect(self) -> np.ndarray:
        """(4, 4): velodyne points (homogeneous) to the rectified camera frame."""
        r0 = np.eye(4)
        r0[:3, :3] = self.R0_rect
        tr = np.eye(4)
        tr[:3, :] = self.Tr_velo_to_cam
        return r0 @ tr

    def project(self, pts_rect: np.ndarray) -> np.ndarray:
        """(N, 3) rectified camera points -> (N, 2) pixel coordinates in image_2 (u right, v down)."""
        uvw = np.concatenate([pts_rect, np.ones((len(pts_rect), 1))], axis=1) @ self.P2.T
        return uvw[:, :2] / uvw[:, 2:3]


def read_calib(path: str | Path) -> Calib:
    """The calibration file of a frame; a missing file or key is an error naming it."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"KITTI: calibration file {path} not found (expected <root>/training/calib/<id>.txt)")
    values: dict[str, np.ndarray] = {}
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        key, _, rest = line.partition(":")
        try:
            values[key.strip()] = np.array([float(v) for v in rest.split()], dtype=np.float64)
        except ValueError:
            raise ValueError(f"KITTI: {path} line {n}: {key.strip()!r} is not a list of numbers") from None
    sizes = {"P2": 12, "R0_rect": 9, "Tr_velo_to_cam": 12}
    for key, size in sizes.items():
        if key not in values:
            raise ValueError(f"KITTI: {path} has no {key} (it has {sorted(values)})")
        if values[key].size != size:
            raise ValueError(f"KITTI: {path}: {key} has {values[key].size} values, expected {size}")
    return Calib(values["P2"].reshape(3, 4), values["R0_rect"].reshape(3, 3), values["Tr_velo_to_cam"].reshape(3, 4))


@dataclass(frozen=True)
class Objects:
    """The objects of a ``label_2`` file: class names (M,), truncation, occlusion, 2D bbox
    (M, 4: left, top, right, bottom px), dimensions (M, 3: h, w, l), location (M, 3: bottom
    centre in the rectified camera frame), rotation_y (M,)."""

    types: np.ndarray
    truncated: np.ndarray
    occluded: np.ndarray
    bbox: np.ndarray
    dims: np.ndarray
    location: np.ndarray
    rotation_y: np.ndarray

    def difficulty(self) -> np.ndarray:
        """KITTI's difficulty per object: 0 easy, 1 moderate, 2 hard, -1 none of them."""
        height = self.bbox[:, 3] - self.bbox[:, 1]
        out = np.full(len(self.types), -1, dtype=np.int64)
        for level in reversed(range(len(DIFFICULTY))):
            min_h, max_occ, max_trunc = DIFFICULTY[level]
            ok = (height >= min_h) & (self.occluded <= max_occ) & (self.truncated <= max_trunc)
            out[ok] = level
        return out


def read_labels(path: str | Path) -> Objects:
    """The ``label_2`` file of a frame; a line with another number of fields is an error naming
    the file, the line and what was expected."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"KITTI: label file {path} not found (expected <root>/training/label_2/<id>.txt)")
    rows = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        f = line.split()
        if not f:
            continue
        if len(f) not in (LABEL_FIELDS, LABEL_FIELDS + 1):  # a 16th field: a detection's score
            raise ValueError(f"KITTI: {path} line {n} has {len(f)} fields, expected {LABEL_FIELDS} (type, truncated, "
                             "occluded, alpha, 4 bbox, h, w, l, x, y, z, rotation_y)")
        try:
            rows.append((f[0], *map(float, f[1:LABEL_FIELDS])))
        except ValueError:
            raise ValueError(f"KITTI: {path} line {n}: fields 2-15 must be numbers, got {f[1:LABEL_FIELDS]}") from None
    if not rows:
        z = np.zeros((0,))
        return Objects(np.array([], dtype=object), z, z.astype(np.int64), np.zeros((0, 4)), np.zeros((0, 3)),
                       np.zeros((0, 3)), z)
    v = np.array([r[1:] for r in rows], dtype=np.float64)
    return Objects(np.array([r[0] for r in rows], dtype=object), v[:, 0], v[:, 1].astype(np.int64), v[:, 3:7],
                   v[:, 7:10], v[:, 10:13], v[:, 13])


def boxes_to_velo(objects: Objects, calib: Calib) -> np.ndarray:
    """(M, 7) boxes (x, y, z_center, l, w, h, yaw) in the velodyne frame. The centre is the
    bottom centre raised by half the height (camera y points down); the heading is the box's
    length axis, (cos ry, 0, -sin ry) in the camera frame, turned into the velodyne frame."""
    m = len(objects.types)
    if m == 0:
        return np.zeros((0, 7))
    h, w, l = objects.dims[:, 0], objects.dims[:, 1], objects.dims[:, 2]
    centre = objects.location - np.stack([np.zeros(m), h / 2, np.zeros(m)], axis=1)
    rect_to_velo = np.linalg.inv(calib.velo_to_rect())
    c = np.concatenate([centre, np.ones((m, 1))], axis=1) @ rect_to_velo.T
    ry = objects.rotation_y
    axis = np.stack([np.cos(ry), np.zeros(m), -np.sin(ry)], axis=1) @ rect_to_velo[:3, :3].T
    yaw = np.arctan2(axis[:, 1], axis[:, 0])
    return np.stack([c[:, 0], c[:, 1], c[:, 2], l, w, h, yaw], axis=1)


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """(M, 8, 3) corners of (x, y, z_center, l, w, h, yaw) boxes."""
    sx = np.array([1, 1, -1, -1, 1, 1, -1, -1]) / 2
    sy = np.array([1, -1, -1, 1, 1, -1, -1, 1]) / 2
    sz = np.array([-1, -1, -1, -1, 1, 1, 1, 1]) / 2
    dx, dy, dz = boxes[:, 3:4] * sx, boxes[:, 4:5] * sy, boxes[:, 5:6] * sz
    c, s = np.cos(boxes[:, 6:7]), np.sin(boxes[:, 6:7])
    return np.stack([boxes[:, 0:1] + c * dx - s * dy, boxes[:, 1:2] + s * dx + c * dy, boxes[:, 2:3] + dz], axis=2)


def in_camera_view(points_velo: np.ndarray, calib: Calib, image_size: tuple[int, int]) -> np.ndarray:
    """(N,) bool: the velodyne points in front of the camera that project into image_2."""
    hom = np.concatenate([points_velo[:, :3].astype(np.float64), np.ones((len(points_velo), 1))], axis=1)
    rect = (hom @ calib.velo_to_rect().T)[:, :3]
    front = rect[:, 2] > 0.1
    uv = np.full((len(rect), 2), -1.0)
    uv[front] = calib.project(rect[front])
    w, h = image_size
    return front & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)


def camera_view_wedge(calib: Calib, image_size: tuple[int, int]) -> dict:
    """The camera's view in BEV, velodyne frame: its centre and the bearings of the image's left
    and right edges (radians from x towards y), the region KITTI annotates and scores."""
    rect_to_velo = np.linalg.inv(calib.velo_to_rect())
    # the camera centre: the rectified frame's origin, shifted by P2's baseline term
    fx, cx = calib.P2[0, 0], calib.P2[0, 2]
    centre_rect = np.array([-calib.P2[0, 3] / fx, 0.0, 0.0])
    centre = (rect_to_velo @ np.r_[centre_rect, 1.0])[:3]
    bearings = []
    for u in (0.0, float(image_size[0])):
        ray = rect_to_velo[:3, :3] @ np.array([(u - cx) / fx, 0.0, 1.0])
        bearings.append(float(np.arctan2(ray[1], ray[0])))
    return {"origin": [float(centre[0]), float(centre[1])], "left": max(bearings), "right": min(bearings)}


def read_scan(path: str | Path) -> np.ndarray:
    """(N, 4) float32 x, y, z, reflectance of a velodyne ``.bin``; a file whose size is not a
    multiple of 16 bytes is an error naming it."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"KITTI: scan {path} not found (expected <root>/training/velodyne/<id>.bin)")
    raw = np.fromfile(path, dtype=np.float32)
    if raw.size % 4:
        raise ValueError(f"KITTI: {path} holds {raw.size * 4} bytes, not a whole number of points (x, y, z, reflectance: "
                         "16 bytes each)")
    return raw.reshape(-1, 4)


def _image_size(path: Path) -> tuple[int, int]:
    if path.is_file():
        from PIL import Image

        with Image.open(path) as im:
            return im.size
    return DEFAULT_IMAGE_SIZE


class KITTIDataset:
    """KITTI frames (see the module's docstring). ``split``: train, val or test (the ids of
    ``<root>/ImageSets/<split>.txt``; without ImageSets, frames sorted by id with every fifth, id
    % 5 == 4, in val and the rest in train), or testing (``<root>/testing/``, no labels).
    ``sensor_height``: metres the velodyne frame is raised by; ``class_map``: mtlfw class ->
    KITTI types; ``cache_dir``: derived frames cached there ("default": ``~/.cache/mtlfw/kitti``)."""

    def __init__(self, root: str | Path, split: str = "train", class_map: dict[str, list[str]] | None = None,
                 sensor_height: float = SENSOR_HEIGHT, cache_dir: str | Path | None = "default") -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"KITTI: root {self.root} does not exist (expected <root>/training/velodyne, ...)")
        self.split = split
        self.labelled = split != "testing"
        self.base = self.root / ("training" if self.labelled else "testing")
        velo = self.base / "velodyne"
        if not velo.is_dir():
            raise FileNotFoundError(f"KITTI: {velo} not found (the {split} split's scans)")
        self.ids = self._split_ids(velo, split)
        self.class_map = class_map or DEFAULT_CLASS_MAP
        self.class_names = tuple(self.class_map)
        self._type_to_class = {t: i for i, (_, types) in enumerate(self.class_map.items()) for t in types}
        self.sensor_height = float(sensor_height)
        self.cache_dir = cache_folder(cache_dir, "kitti")

    def _split_ids(self, velo: Path, split: str) -> list[str]:
        all_ids = sorted(p.stem for p in velo.glob("*.bin"))
        if split == "testing":
            return all_ids
        listed = self.root / "ImageSets" / f"{split}.txt"
        if listed.is_file():
            ids = [s.strip() for s in listed.read_text().split() if s.strip()]
            missing = [i for i in ids if not (velo / f"{i}.bin").is_file()]
            if missing:
                raise FileNotFoundError(f"KITTI: {listed} lists {len(missing)} frame(s) without a scan in {velo} "
                                        f"(first: {missing[0]})")
            return ids
        if split not in ("train", "val"):
            raise ValueError(f"KITTI: split {split!r} needs {listed} (without ImageSets there are train and val)")
        return [i for i in all_ids if (int(i) % 5 == 4) == (split == "val")]

    def __len__(self) -> int:
        return len(self.ids)

    @property
    def identity(self) -> str:
        """Names these frames and how they are labelled (the ground-truth database's cache key)."""
        ids = hashlib.sha1(json.dumps(self.ids).encode()).hexdigest()[:16]
        return (f"kitti:{self.root.resolve()}:{self.split}:{ids}:{json.dumps(self.class_map, sort_keys=True)}:"
                f"{self.sensor_height}:{LABEL_VERSION}")

    def _files(self, fid: str) -> list[Path]:
        names = [("velodyne", ".bin"), ("calib", ".txt"), ("image_2", ".png")]
        if self.labelled:
            names.append(("label_2", ".txt"))
        return [self.base / d / f"{fid}{ext}" for d, ext in names]

    def _cache_path(self, fid: str) -> Path | None:
        return source_keyed_path(self.cache_dir, self._files(fid), v=LABEL_VERSION, classes=self.class_map,
                                 h=self.sensor_height)

    def __getitem__(self, index: int) -> Frame:
        if not 0 <= index < len(self.ids):
            raise IndexError(f"KITTIDataset index {index} out of range [0, {len(self.ids)})")
        fid = self.ids[index]
        return cached(self._cache_path(fid), lambda: self._derive(fid))

    def _derive(self, fid: str) -> Frame:
        scan_path = self.base / "velodyne" / f"{fid}.bin"
        scan = read_scan(scan_path)
        calib = read_calib(self.base / "calib" / f"{fid}.txt")
        image_size = _image_size(self.base / "image_2" / f"{fid}.png")
        view = in_camera_view(scan, calib, image_size)
        points = scan.copy()
        points[:, 2] += self.sensor_height
        meta = {"source": "kitti", "frame": fid, "sweep": str(scan_path),
                "scored_view": camera_view_wedge(calib, image_size)}
        if not self.labelled:
            return Frame(points=points, class_names=self.class_names, meta={**meta, "annotated_boxes": False})
        objects = read_labels(self.base / "label_2" / f"{fid}.txt")
        boxes_all = boxes_to_velo(objects, calib)
        boxes_all[:, 2] += self.sensor_height
        cls = np.array([self._type_to_class.get(str(t), -1) for t in objects.types], dtype=np.int64)
        mapped = cls >= 0
        boxes = boxes_all[mapped].astype(np.float32)
        tp = torch.from_numpy(points[:, :3])
        # mapped boxes first: a point is foreground where a mapped box holds it, unknown where only
        # a DontCare or unmapped one does (as for Argoverse 2)
        hit = points_in_boxes(tp, torch.from_numpy(np.concatenate([boxes, boxes_all[~mapped].astype(np.float32)])))
        inside = torch.where(hit < len(boxes), hit, torch.full_like(hit, -1))
        fg = (inside >= 0).numpy()
        ip = box_local_coords(tp, torch.from_numpy(boxes), inside).numpy().astype(np.float32)
        fg_lab = fg.astype(np.int8)
        unknown = ((hit >= len(boxes)).numpy() & ~fg) | ~view
        fg_lab[unknown] = -1
        ip[~view] = np.nan
        meta.update({"difficulty": objects.difficulty()[mapped].tolist(), "types": [str(t) for t in objects.types[mapped]]})
        return Frame(points=points, boxes=boxes, box_labels=cls[mapped], labels={"fg": fg_lab, "ip": ip},
                     class_names=self.class_names, attributes={"in_camera_view": view.astype(np.int8)}, meta=meta)
