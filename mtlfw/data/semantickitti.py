"""SemanticKITTI: velodyne scans with a semantic class per point, in the ego frame.

The official layout::

    <root>/sequences/<NN>/velodyne/<scan>.bin   float32 x, y, z, remission per point
    <root>/sequences/<NN>/labels/<scan>.label   uint32 per point: semantic id (low 16 bits),
                                                instance id (high 16 bits)
    <root>/sequences/<NN>/poses.txt, calib.txt  optional: each scan's pose (frames carry it)

The standard split: train 00-07, 09, 10; val 08; test 11-21 (no labels). Frames come out in
mtlfw's ego frame: the velodyne frame raised by ``sensor_height`` (1.73 m). Intensity is the
remission, on mtlfw's [0, 1] scale.

Labels from the semantic ids (the data set's own classes, moving ones folded onto their static
ones): FG = the object classes (car, bicycle, motorcycle, truck, other vehicles, person,
bicyclist, motorcyclist); GC = the ground classes (road, parking, sidewalk, other-ground,
lane-marking, terrain); DA = road, parking, lane-marking; GH = the ground height under each
point, derived from the scan's own ground points (:func:`ground_height`); unlabelled and outlier
points are unknown for every task. There are no boxes: OD and IP skip these frames.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from mtlfw.data.cache import cache_folder, cached, source_keyed_path
from mtlfw.data.frame import Frame
from mtlfw.data.kitti import SENSOR_HEIGHT, read_scan
from mtlfw.data.semantic import SEMANTICKITTI_CLASSES, SEMANTICKITTI_MAP, lookup_table

#: bump when the derived frames change (their cache is keyed by it)
LABEL_VERSION = 2  # 2: sem
SPLITS = {"train": ["00", "01", "02", "03", "04", "05", "06", "07", "09", "10"], "val": ["08"],
          "test": [f"{i:02d}" for i in range(11, 22)]}
#: the data set's raw semantic ids (semantic-kitti.yaml): moving classes onto their static ones
MOVING_TO_STATIC = {252: 10, 253: 31, 254: 30, 255: 32, 256: 16, 257: 13, 258: 18, 259: 20}
UNLABELLED = (0, 1)  # unlabeled, outlier
#: car, bicycle, bus, motorcycle, on-rails, truck, other-vehicle, person, bicyclist, motorcyclist
OBJECT_IDS = (10, 11, 13, 15, 16, 18, 20, 30, 31, 32)
#: road, parking, sidewalk, other-ground, lane-marking, terrain
GROUND_IDS = (40, 44, 48, 49, 60, 72)
DRIVABLE_IDS = (40, 44, 60)  # road, parking, lane-marking
#: the ground-height grid: cell size (m) and how far (cells) a ground cell's height reaches out
GH_CELL = 0.4
GH_REACH = 8


def read_label_file(path: str | Path, n_points: int) -> tuple[np.ndarray, np.ndarray]:
    """(semantic ids (N,) int32, instance ids (N,) int32) of a ``.label`` file; a file whose
    length is not ``n_points`` labels is an error naming both."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"SemanticKITTI: label file {path} not found (expected sequences/<NN>/labels/<scan>.label)")
    raw = np.fromfile(path, dtype=np.uint32)
    if raw.size != n_points:
        raise ValueError(f"SemanticKITTI: {path} holds {raw.size} labels for a scan of {n_points} points "
                         "(one uint32 per point expected)")
    sem = (raw & 0xFFFF).astype(np.int32)
    for moving, static in MOVING_TO_STATIC.items():
        sem[sem == moving] = static
    return sem, (raw >> 16).astype(np.int32)


def ground_height(xyz: np.ndarray, ground: np.ndarray, cell: float = GH_CELL, reach: int = GH_REACH) -> np.ndarray:
    """The ground height under every point (N,), from the points flagged ``ground``: the mean z
    of the ground points in each ``cell`` x ``cell`` BEV cell, spread into empty cells up to
    ``reach`` cells away (each pass fills an empty cell with the mean of its filled 3x3
    neighbours), read at each point's cell; NaN where no ground is that near. Measured on the
    shared SemanticKITTI scans with a tenth of the ground points held out of the derivation:
    see tests/test_data_semantickitti.py."""
    n = xyz.shape[0]
    out = np.full(n, np.nan, dtype=np.float32)
    if not ground.any():
        return out
    lo = xyz[:, :2].min(axis=0)
    ij = np.floor((xyz[:, :2] - lo) / cell).astype(np.int64) + reach + 1
    h, w = ij[:, 0].max() + reach + 2, ij[:, 1].max() + reach + 2
    flat = ij[:, 0] * w + ij[:, 1]
    sums = np.bincount(flat[ground], weights=xyz[ground, 2].astype(np.float64), minlength=h * w).reshape(h, w)
    counts = np.bincount(flat[ground], minlength=h * w).reshape(h, w).astype(np.float64)
    height = np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)
    for _ in range(reach):
        known = np.isfinite(height)
        if known.all():
            break
        v = np.where(known, height, 0.0)
        k = known.astype(np.float64)
        vs, ks = np.zeros_like(v), np.zeros_like(k)
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                vs[1:-1, 1:-1] += v[1 + di:h - 1 + di, 1 + dj:w - 1 + dj]
                ks[1:-1, 1:-1] += k[1 + di:h - 1 + di, 1 + dj:w - 1 + dj]
        fill = ~known & (ks > 0)
        height[fill] = vs[fill] / ks[fill]
    out[:] = height.reshape(-1)[flat]
    return out


class SemanticKITTIDataset:
    """SemanticKITTI scans (see the module's docstring). ``split``: train, val or test (the
    standard sequences), or a list of sequence names; ``sensor_height``: metres the velodyne
    frame is raised by; ``cache_dir``: derived frames cached there ("default":
    ``~/.cache/mtlfw/semantickitti``)."""

    def __init__(self, root: str | Path, split: str | list[str] = "train", sensor_height: float = SENSOR_HEIGHT,
                 cache_dir: str | Path | None = "default") -> None:
        self.root = Path(root)
        seq_dir = self.root / "sequences"
        if not seq_dir.is_dir():
            raise FileNotFoundError(f"SemanticKITTI: {seq_dir} not found (expected <root>/sequences/<NN>/velodyne)")
        if isinstance(split, str):
            if split not in SPLITS:
                raise ValueError(f"SemanticKITTI: split {split!r}: expected train, val, test or a list of sequences")
            sequences = SPLITS[split]
        else:
            sequences = [str(s) for s in split]
        self.split = split
        self.labelled = split != "test"
        self.items: list[tuple[str, str]] = []
        for seq in sequences:
            velo = seq_dir / seq / "velodyne"
            if velo.is_dir():
                self.items += [(seq, p.stem) for p in sorted(velo.glob("*.bin"))]
        if not self.items:
            raise FileNotFoundError(f"SemanticKITTI: no scan under {seq_dir}/<NN>/velodyne for sequences {sequences}")
        self.sensor_height = float(sensor_height)
        self.class_names: tuple[str, ...] = ()
        self.sem_classes = SEMANTICKITTI_CLASSES
        self.cache_dir = cache_folder(cache_dir, "semantickitti")
        self._poses: dict[str, np.ndarray | None] = {}

    def __len__(self) -> int:
        return len(self.items)

    @property
    def identity(self) -> str:
        items = hashlib.sha1(json.dumps(self.items).encode()).hexdigest()[:16]
        return f"semantickitti:{self.root.resolve()}:{items}:{self.sensor_height}:{LABEL_VERSION}"

    def _paths(self, seq: str, scan: str) -> tuple[Path, Path]:
        base = self.root / "sequences" / seq
        return base / "velodyne" / f"{scan}.bin", base / "labels" / f"{scan}.label"

    def _cache_path(self, seq: str, scan: str) -> Path | None:
        seq_dir = self.root / "sequences" / seq
        files = [*self._paths(seq, scan), seq_dir / "poses.txt", seq_dir / "calib.txt"]
        return source_keyed_path(self.cache_dir, files, v=LABEL_VERSION, h=self.sensor_height)

    def pose(self, seq: str, scan: str) -> np.ndarray | None:
        """The scan's ego pose (4, 4): world_SE3_ego with the sequence's first ego frame as the
        world, from ``poses.txt`` (camera poses) and ``calib.txt`` (``Tr``: velodyne to camera),
        or None without them."""
        if seq not in self._poses:
            self._poses[seq] = _read_poses(self.root / "sequences" / seq)
        poses = self._poses[seq]
        if poses is None:
            return None
        i = int(scan)
        if i >= len(poses):
            raise ValueError(f"SemanticKITTI: {self.root / 'sequences' / seq / 'poses.txt'} has {len(poses)} poses, "
                             f"none for scan {scan}")
        up = np.eye(4)
        up[2, 3] = self.sensor_height  # ego = velodyne raised by the sensor height, in both frames
        return up @ poses[i] @ np.linalg.inv(up)

    def __getitem__(self, index: int) -> Frame:
        if not 0 <= index < len(self.items):
            raise IndexError(f"SemanticKITTIDataset index {index} out of range [0, {len(self.items)})")
        seq, scan = self.items[index]
        return cached(self._cache_path(seq, scan), lambda: self._derive(seq, scan))

    def _derive(self, seq: str, scan: str) -> Frame:
        scan_path, label_path = self._paths(seq, scan)
        points = read_scan(scan_path).copy()
        points[:, 2] += self.sensor_height
        meta = {"source": "semantickitti", "sequence": seq, "scan": scan, "sweep": str(scan_path), "annotated_boxes": False}
        pose = self.pose(seq, scan)
        if not self.labelled:
            return Frame(points=points, class_names=self.class_names, pose=pose, meta=meta)
        sem, _ = read_label_file(label_path, len(points))
        unknown = np.isin(sem, UNLABELLED)
        ground = np.isin(sem, GROUND_IDS)

        def flag(ids) -> np.ndarray:
            out = np.isin(sem, ids).astype(np.int8)
            out[unknown] = -1
            return out

        gh = ground_height(points[:, :3], ground)
        gh[unknown] = np.nan
        table = lookup_table(SEMANTICKITTI_MAP, max(int(sem.max()) + 1, 260))
        labels = {"fg": flag(OBJECT_IDS), "gc": flag(GROUND_IDS), "da": flag(DRIVABLE_IDS), "gh": gh,
                  "sem": table[sem].astype(np.int8)}
        return Frame(points=points, labels=labels,
                     class_names=self.class_names, pose=pose, attributes={"semantic": sem.astype(np.int16)}, meta=meta)


def _read_poses(seq_dir: Path) -> np.ndarray | None:
    """(S, 4, 4) velodyne poses in the first scan's velodyne frame (``Tr^-1 P Tr``), or None."""
    poses_path, calib_path = seq_dir / "poses.txt", seq_dir / "calib.txt"
    if not (poses_path.is_file() and calib_path.is_file()):
        return None
    tr = None
    for line in calib_path.read_text().splitlines():
        if line.startswith("Tr:"):
            v = np.array([float(x) for x in line.split()[1:]])
            if v.size != 12:
                raise ValueError(f"SemanticKITTI: {calib_path}: Tr has {v.size} values, expected 12")
            tr = np.vstack([v.reshape(3, 4), [0, 0, 0, 1]])
    if tr is None:
        raise ValueError(f"SemanticKITTI: {calib_path} has no Tr (velodyne to camera)")
    out = []
    for n, line in enumerate(poses_path.read_text().splitlines(), 1):
        v = np.array([float(x) for x in line.split()])
        if v.size != 12:
            raise ValueError(f"SemanticKITTI: {poses_path} line {n} has {v.size} values, expected 12")
        out.append(np.linalg.inv(tr) @ np.vstack([v.reshape(3, 4), [0, 0, 0, 1]]) @ tr)
    return np.stack(out)
