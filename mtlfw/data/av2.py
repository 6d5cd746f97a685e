"""Argoverse 2 sensor-log reader."""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import torch

from mtlfw.data.cache import cache_folder, cached, source_keyed_path
from mtlfw.data.frame import DEFAULT_CLASSES, Frame
from mtlfw.data.geometry import PolygonGrid, quat_to_matrix, quat_to_yaw
from mtlfw.geometry.boxes import box_local_coords, points_in_boxes

#: the version of the label derivation; cached frames of another version are derived again
LABEL_VERSION = 2  # 2: intensity on [0, 1]


def read_feather(path: str | Path, columns: list[str] | None = None, optional: tuple[str, ...] = ()) -> dict[str, np.ndarray]:
    """Read a feather file into a dict of numpy columns; names the file and missing columns
    (those in ``optional`` may be missing: they are left out)."""
    from pyarrow import feather

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"Argoverse 2: expected a feather file at {path}")
    try:
        table = feather.read_table(path)
    except Exception as e:
        raise ValueError(f"Argoverse 2: {path} is not a readable feather file: {e}") from e
    names = table.schema.names
    if columns is not None:
        missing = [c for c in columns if c not in names and c not in optional]
        if missing:
            raise ValueError(f"Argoverse 2: {path} lacks column(s) {missing}; it has {names}")
    return {c: table.column(c).to_numpy() for c in (columns or names) if c in names}


#: Argoverse 2 stores intensity as 0-255; mtlfw's scale, which KITTI's reflectance has, is [0, 1]
INTENSITY_SCALE = 1.0 / 255.0


def read_lidar_sweep(path: str | Path, attributes: bool = False):
    """(N, 4) float32 x, y, z, intensity of one sweep, in the ego-vehicle frame, intensity on
    mtlfw's [0, 1] scale; with ``attributes``, also ``{"ring": laser_number}`` per point (when
    the sweep has it)."""
    cols = read_feather(path, ["x", "y", "z", "intensity"] + (["laser_number"] if attributes else []), optional=("laser_number",))
    points = np.stack([cols["x"], cols["y"], cols["z"], cols["intensity"]], axis=1).astype(np.float32)
    points[:, 3] *= np.float32(INTENSITY_SCALE)
    if not attributes:
        return points
    extra = {"ring": cols["laser_number"].astype(np.int16)} if "laser_number" in cols else {}
    return points, extra



#: Argoverse 2 categories mapped onto mtlfw's classes (configurable per data set)
DEFAULT_CLASS_MAP = {
    "VEHICLE": ["REGULAR_VEHICLE", "LARGE_VEHICLE", "BUS", "BOX_TRUCK", "TRUCK", "TRUCK_CAB", "VEHICULAR_TRAILER",
                "ARTICULATED_BUS", "SCHOOL_BUS", "MESSAGE_BOARD_TRAILER"],
    "PEDESTRIAN": ["PEDESTRIAN", "OFFICIAL_SIGNALER"],
}
#: the Argoverse map API's ground rule: within this many metres of the ground-height raster
GROUND_THRESHOLD = 0.3


def _one(folder: Path, pattern: str, what: str) -> Path:
    hits = sorted(folder.glob(pattern))
    if not hits:
        raise FileNotFoundError(f"Argoverse 2: no {what} matching {folder / pattern}")
    return hits[0]


@dataclass
class LogMap:
    """A log's map: ground-height raster (city frame) and drivable-area polygons."""

    ground: np.ndarray  # (H, W) city z, NaN where unknown
    scale: float
    rot: np.ndarray  # (2, 2) Sim2 rotation city -> raster
    trans: np.ndarray  # (2,) Sim2 translation
    drivable: list[np.ndarray]  # polygons in city xy

    @classmethod
    def load(cls, log_dir: Path) -> LogMap:
        mdir = log_dir / "map"
        gpath = _one(mdir, "*ground_height_surface*.npy", "ground-height raster")
        spath = _one(mdir, "*Sim2_city.json", "raster Sim2 transform")
        apath = _one(mdir, "log_map_archive_*.json", "vector map archive")
        try:
            ground = np.load(gpath).astype(np.float32)
        except (OSError, ValueError) as e:
            raise ValueError(f"Argoverse 2: {gpath} is not a readable .npy raster: {e}") from e
        if ground.ndim != 2:
            raise ValueError(f"Argoverse 2: {gpath} must be a 2-d height raster, got shape {ground.shape}")
        try:
            sim2 = json.loads(spath.read_text())
            rot = np.asarray(sim2["R"], dtype=np.float64).reshape(2, 2)
            trans = np.asarray(sim2["t"], dtype=np.float64).reshape(2)
            scale = float(sim2["s"])
        except (ValueError, KeyError, TypeError) as e:
            raise ValueError(f"Argoverse 2: {spath} must be JSON with R (4 values), t (2) and s: {e}") from e
        try:
            archive = json.loads(apath.read_text())
            areas = archive["drivable_areas"]
            polys = [np.array([[p["x"], p["y"]] for p in a["area_boundary"]], dtype=np.float64) for a in areas.values()]
        except (ValueError, KeyError, TypeError) as e:
            raise ValueError(f"Argoverse 2: {apath} must hold drivable_areas with area_boundary x/y points: {e}") from e
        return cls(ground, scale, rot, trans, polys)

    def height_at(self, xy_city: np.ndarray) -> np.ndarray:
        """Raster height at city (x, y) as the Argoverse map API reads it; NaN outside the raster."""
        # column by column: numpy broadcasts an (N, 2) array against a (2,) one slowly
        x, y = xy_city[:, 0], xy_city[:, 1]
        (r00, r01), (r10, r11) = self.rot
        u = ((r00 * x + r01 * y + self.trans[0]) * self.scale).astype(np.int64)  # truncation, as the map API
        v = ((r10 * x + r11 * y + self.trans[1]) * self.scale).astype(np.int64)
        h, w = self.ground.shape
        ok = (u >= 0) & (u < w) & (v >= 0) & (v < h)
        if not ok.any():  # an empty raster too
            return np.full(x.shape[0], np.nan, dtype=np.float32)
        return np.where(ok, self.ground.ravel()[np.where(ok, v * w + u, 0)], np.float32(np.nan))

    @cached_property
    def drivable_grid(self) -> PolygonGrid:
        """The drivable-area polygons' grid index, built on first use (tens of ms a log)."""
        return PolygonGrid(self.drivable)

    def on_drivable(self, xy_city: np.ndarray) -> np.ndarray:
        """(N,) bool: inside a drivable-area polygon (even-odd per polygon, a union over them)."""
        return self.drivable_grid.contains(xy_city)


class AV2Dataset:
    """Argoverse 2 sensor sweeps with every mtlfw label derived.

    ``root``: a log folder (with ``sensors/lidar/``) or a data root holding
    ``sensor/<split>/<log_id>/``. Labels per sweep (ego frame):

    * boxes of the categories in ``class_map`` (others' interior points get fg = da = -1);
    * fg: inside a mapped box; ip: position in that box in [0, 1]^3;
    * gh: the map's ground-height raster at the point's (x, y), moved into the ego frame;
    * gc: |z - ground height| <= 0.3 m in the city frame (the map API's rule);
    * da: inside a drivable-area polygon and not inside an object.

    Where the raster has no value the point's gh is NaN and gc/da are -1 (ignored).
    ``meta["num_interior_pts"]`` keeps the annotation's own point count per kept box.

    ``cache_dir``: derived frames are cached there as ``.frame`` files ("default": under
    ``~/.cache/mtlfw/av2``; None: no cache), keyed by the sweep's and its log's files (path,
    size, modification time), the class map and :data:`LABEL_VERSION`, so a later epoch reads
    a sweep with all its labels in a few milliseconds instead of deriving them again.
    """

    def __init__(self, root: str | Path, split: str | None = None, class_map: dict[str, list[str]] | None = None,
                 cache_dir: str | Path | None = "default") -> None:
        root = Path(root)
        if not root.exists():
            raise FileNotFoundError(f"Argoverse 2: root {root} does not exist")
        if (root / "sensors" / "lidar").is_dir():
            logs = [root]
        else:
            base = root / "sensor"
            if not base.is_dir():
                raise FileNotFoundError(f"Argoverse 2: expected {root}/sensors/lidar (a log) or {base}/<split>/<log_id>")
            splits = [split] if split else sorted(p.name for p in base.iterdir() if p.is_dir())
            logs = sorted(d for s in splits for d in (base / s).glob("*") if (d / "sensors" / "lidar").is_dir())
            if not logs:
                raise FileNotFoundError(f"Argoverse 2: no logs under {base} for split {split!r}")
        self.class_map = class_map or DEFAULT_CLASS_MAP
        self.class_names = tuple(self.class_map) if class_map else DEFAULT_CLASSES
        self._cat_to_class = {c: i for i, (_, cats) in enumerate(self.class_map.items()) for c in cats}
        self.items: list[tuple[Path, int]] = []
        for log in logs:
            sweeps = sorted((log / "sensors" / "lidar").glob("*.feather"))
            if not sweeps:
                raise FileNotFoundError(f"Argoverse 2: {log / 'sensors' / 'lidar'} holds no sweep (<timestamp_ns>.feather)")
            for f in sweeps:
                try:
                    ts = int(f.stem)
                except ValueError:
                    raise ValueError(f"Argoverse 2: sweep file {f} must be named <timestamp_ns>.feather") from None
                self.items.append((log, ts))
        self.cache_dir = cache_folder(cache_dir, "av2")
        self._maps: dict[Path, LogMap] = {}
        self._ann: dict[Path, dict[str, np.ndarray]] = {}
        self._poses: dict[Path, dict[str, np.ndarray]] = {}

    def __len__(self) -> int:
        return len(self.items)

    @property
    def identity(self) -> str:
        """Names these sweeps and how they are labelled (the ground-truth database's cache key)."""
        sweeps = hashlib.sha1(json.dumps([[str(log.resolve()), ts] for log, ts in self.items]).encode()).hexdigest()[:16]
        return f"av2:{sweeps}:{json.dumps(self.class_map, sort_keys=True)}:{LABEL_VERSION}"

    def _log(self, log: Path):
        if log not in self._maps:
            self._maps[log] = LogMap.load(log)
            self._ann[log] = read_feather(log / "annotations.feather", [
                "timestamp_ns", "category", "length_m", "width_m", "height_m", "qw", "qx", "qy", "qz",
                "tx_m", "ty_m", "tz_m", "num_interior_pts"])
            self._poses[log] = read_feather(log / "city_SE3_egovehicle.feather",
                                            ["timestamp_ns", "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m"])
        return self._maps[log], self._ann[log], self._poses[log]

    def pose(self, log: Path, ts: int) -> np.ndarray:
        _, _, poses = self._log(log)
        hit = np.nonzero(poses["timestamp_ns"] == ts)[0]
        if hit.size == 0:
            raise ValueError(f"Argoverse 2: {log / 'city_SE3_egovehicle.feather'} has no pose for timestamp {ts}")
        i = hit[0]
        q = np.array([poses[k][i] for k in ("qw", "qx", "qy", "qz")], dtype=np.float64)
        t = np.array([poses[k][i] for k in ("tx_m", "ty_m", "tz_m")], dtype=np.float64)
        if not (np.isfinite(q).all() and np.isfinite(t).all()) or abs(np.linalg.norm(q) - 1.0) > 1e-3:
            raise ValueError(f"Argoverse 2: {log / 'city_SE3_egovehicle.feather'}: the pose of timestamp {ts} is not a "
                             f"rigid transform (qw, qx, qy, qz = {q.tolist()}, tx_m, ty_m, tz_m = {t.tolist()}; expected "
                             "finite values and a unit quaternion): every label derived through it would be wrong")
        m = np.eye(4)
        m[:3, :3] = quat_to_matrix(*q)
        m[:3, 3] = t
        return m

    def _cache_path(self, log: Path, ts: int) -> Path | None:
        if self.cache_dir is None:
            return None
        files = [log / "sensors" / "lidar" / f"{ts}.feather", log / "annotations.feather", log / "city_SE3_egovehicle.feather",
                 *sorted((log / "map").glob("*"))]
        return source_keyed_path(self.cache_dir, files, v=LABEL_VERSION, classes=self.class_map)

    def __getitem__(self, index: int) -> Frame:
        if not 0 <= index < len(self.items):
            raise IndexError(f"AV2Dataset index {index} out of range [0, {len(self.items)})")
        log, ts = self.items[index]
        return cached(self._cache_path(log, ts), lambda: self._derive(log, ts))

    def _derive(self, log: Path, ts: int) -> Frame:
        lmap, ann, _ = self._log(log)
        sweep = log / "sensors" / "lidar" / f"{ts}.feather"
        points, attributes = read_lidar_sweep(sweep, attributes=True)
        pose = self.pose(log, ts)
        sel = ann["timestamp_ns"] == ts
        cats = ann["category"][sel]
        boxes_all = np.stack([ann["tx_m"][sel], ann["ty_m"][sel], ann["tz_m"][sel], ann["length_m"][sel], ann["width_m"][sel],
                              ann["height_m"][sel], quat_to_yaw(ann["qw"][sel], ann["qx"][sel], ann["qy"][sel], ann["qz"][sel])],
                             axis=1).astype(np.float32).reshape(-1, 7)
        cls = np.array([self._cat_to_class.get(str(c), -1) for c in cats], dtype=np.int64)
        mapped = cls >= 0
        boxes, box_labels = boxes_all[mapped], cls[mapped]
        tp = torch.from_numpy(points[:, :3])
        # one pass over the mapped boxes then the others: the lowest index wins, so a point is
        # foreground where any mapped box holds it, and "other" only where nothing mapped does
        hit = points_in_boxes(tp, torch.from_numpy(np.concatenate([boxes, boxes_all[~mapped]])))
        n_mapped = boxes.shape[0]
        inside = torch.where(hit < n_mapped, hit, torch.full_like(hit, -1))
        fg = (inside >= 0).numpy()
        other = (hit >= n_mapped).numpy()
        ip = box_local_coords(tp, torch.from_numpy(boxes), inside).numpy().astype(np.float32)
        # ground height: raster in the city frame, moved into the ego frame
        rot, trans = pose[:3, :3], pose[:3, 3]
        # (3, N) layout: numpy broadcasts an (N, 3) array against a (3,) one slowly
        city = rot @ points[:, :3].T.astype(np.float64) + trans[:, None]
        xy_city = city[:2].T
        h_city = lmap.height_at(xy_city).astype(np.float64)
        known = np.isfinite(h_city)
        # the ground point (x, y, h) in the city frame, back in the ego frame: its z
        gh = (rot[0, 2] * (city[0] - trans[0]) + rot[1, 2] * (city[1] - trans[1]) + rot[2, 2] * (h_city - trans[2]))
        gh = gh.astype(np.float32)
        gh[~known] = np.nan
        gc = np.where(known, np.abs(city[2] - h_city) <= GROUND_THRESHOLD, -1).astype(np.int8)
        on_da = lmap.on_drivable(xy_city)
        da = np.where(known, on_da & ~fg, -1).astype(np.int8)
        fg_lab = fg.astype(np.int8)
        fg_lab[other & ~fg] = -1
        da[other & ~fg] = -1
        return Frame(points=points, boxes=boxes, box_labels=box_labels,
                     labels={"fg": fg_lab, "ip": ip, "gh": gh, "gc": gc, "da": da}, class_names=self.class_names, pose=pose,
                     attributes=attributes,
                     meta={"source": "av2", "log": log.name, "timestamp_ns": ts, "sweep": str(sweep),
                           "num_interior_pts": ann["num_interior_pts"][sel][mapped].astype(np.int64).tolist(),
                           "categories": [str(c) for c in cats[mapped]]})


def read_flow_ground(log_dir: str | Path) -> np.ndarray:
    """``is_ground_0`` of the log's ``flow_labels.feather`` (per point of its first sweep)."""
    return read_feather(Path(log_dir) / "flow_labels.feather", ["is_ground_0"])["is_ground_0"].astype(bool)
