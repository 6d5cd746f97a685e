"""nuScenes: LIDAR_TOP keyframes with their boxes and, with nuScenes-lidarseg, a class per point.

The official layout, read from its JSON tables (no devkit needed)::

    <root>/<version>/{sample,sample_data,ego_pose,calibrated_sensor,sample_annotation,instance,
                      category,scene,log,map}.json    (and lidarseg.json with nuScenes-lidarseg)
    <root>/samples/LIDAR_TOP/*.pcd.bin                float32 x, y, z, intensity, ring per point
    <root>/sweeps/LIDAR_TOP/*.pcd.bin                 the sweeps between keyframes (data.sweeps)
    <root>/lidarseg/<version>/*_lidarseg.bin          uint8 category index per keyframe point

Splits: the official scene lists (``train``, ``val``, ``test``; ``mini_train``, ``mini_val``, and
``train`` / ``val`` of ``v1.0-mini`` are those), from the nuScenes devkit
(``nuscenes/utils/splits.py``, Apache-2.0, copied into ``nuscenes_splits.json``), or a list of
scene names.

Frames come out in the ego frame of the keyframe (nuScenes' ego frame: x forward, y left, z up,
z = 0 on the ground): points through the lidar's ``calibrated_sensor``, boxes from the global
frame through ``ego_pose`` (``size`` is w, l, h there; here l, w, h). Intensity on mtlfw's [0, 1]
scale (nuScenes stores 0-255). Every point has a fifth column, its time lag in seconds behind the
keyframe (0 for the keyframe's own points): ``sweeps=K`` adds the K previous sweeps moved into
the keyframe's ego frame through their ego poses, as nuScenes detectors do (points within 1 m of
the sensor, the ego vehicle's own roof, dropped from the sweeps); sweep points carry no label
(unknown), only the keyframe is annotated.

Labels: boxes with ``num_lidar_pts == 0`` are not objects; categories through ``class_map``
(shell patterns: ``vehicle.*`` -> VEHICLE, ``human.pedestrian.*`` -> PEDESTRIAN). With lidarseg:
FG = the 10 thing classes of the 16 (:data:`mtlfw.data.semantic.NUSCENES_CLASSES`), GC =
``flat.*``, DA = ``flat.driveable_surface``, GH from the scan's ground points (as SemanticKITTI:
:func:`mtlfw.data.semantickitti.ground_height`), ``sem`` the 16 classes, IP from the boxes; noise
is unknown for every task, categories outside the 16 (animals, strollers, ...) unknown for FG
and ``sem``. Without lidarseg: FG and IP from the boxes (points in an unmapped or empty box
unknown), DA, GC, GH and ``sem`` absent.
"""

from __future__ import annotations

import fnmatch
import json
from importlib.resources import files
from pathlib import Path

import numpy as np
import torch

from mtlfw.data.cache import cache_folder, cached, source_keyed_path
from mtlfw.data.frame import Frame
from mtlfw.data.geometry import quat_to_matrix
from mtlfw.data.semantic import NUSCENES_CLASSES, NUSCENES_MAP
from mtlfw.geometry.boxes import box_local_coords, points_in_boxes

#: bump when the derived frames change (their cache is keyed by it)
LABEL_VERSION = 1
TABLES = ("sample", "sample_data", "ego_pose", "calibrated_sensor", "sample_annotation", "instance", "category", "scene",
          "log", "map")
DEFAULT_CLASS_MAP = {"VEHICLE": ["vehicle.*"], "PEDESTRIAN": ["human.pedestrian.*"]}
LIDAR = "LIDAR_TOP"
#: points of a sweep closer than this to the sensor (metres, in x-y) are the ego vehicle's own
SWEEP_MIN_RANGE = 1.0
N_THINGS = 10  # the first 10 of NUSCENES_CLASSES are objects


def official_splits() -> dict[str, list[str]]:
    """The official scene lists by split name (train, val, test, mini_train, mini_val)."""
    return json.loads((files("mtlfw.data") / "nuscenes_splits.json").read_text())


class NuScenesTables:
    """The JSON tables of one nuScenes version, read on first use; every field read through
    :meth:`get`, so that a record without a key is an error naming the file and the key."""

    def __init__(self, root: str | Path, version: str) -> None:
        self.root = Path(root)
        self.version = version
        self.dir = self.root / version
        if not self.dir.is_dir():
            raise FileNotFoundError(f"nuScenes: {self.dir} not found (expected <root>/<version>/*.json, version "
                                    f"{version!r}: data.version)")
        self._tables: dict[str, list[dict]] = {}
        self._index: dict[str, dict[str, dict]] = {}

    def path(self, name: str) -> Path:
        return self.dir / f"{name}.json"

    def has(self, name: str) -> bool:
        return self.path(name).is_file()

    def table(self, name: str) -> list[dict]:
        if name not in self._tables:
            p = self.path(name)
            if not p.is_file():
                raise FileNotFoundError(f"nuScenes: table {p} not found (the {self.version} tables: {', '.join(TABLES)})")
            try:
                rows = json.loads(p.read_text())
            except json.JSONDecodeError as e:
                raise ValueError(f"nuScenes: {p} is not valid JSON: {e}") from None
            if not isinstance(rows, list) or not all(isinstance(r, dict) for r in rows):
                raise ValueError(f"nuScenes: {p} must hold a list of records (JSON objects)")
            self._tables[name] = rows
        return self._tables[name]

    def get(self, name: str, record: dict, key: str):
        """``record[key]`` of table ``name``; a missing key names the file, the record and the key."""
        try:
            return record[key]
        except KeyError:
            raise ValueError(f"nuScenes: {self.path(name)}: record {record.get('token', '?')!r} has no key {key!r}") from None

    def by_token(self, name: str) -> dict[str, dict]:
        if name not in self._index:
            self._index[name] = {self.get(name, r, "token"): r for r in self.table(name)}
        return self._index[name]

    def record(self, name: str, token: str) -> dict:
        rec = self.by_token(name).get(token)
        if rec is None:
            raise ValueError(f"nuScenes: {self.path(name)} has no record with token {token!r}")
        return rec

    def pose(self, name: str, token: str) -> np.ndarray:
        """(4, 4) float64 transform of an ``ego_pose`` or ``calibrated_sensor`` record."""
        rec = self.record(name, token)
        t = np.asarray(self.get(name, rec, "translation"), np.float64)
        q = np.asarray(self.get(name, rec, "rotation"), np.float64)
        if t.shape != (3,) or q.shape != (4,):
            raise ValueError(f"nuScenes: {self.path(name)}: record {token!r} needs translation [x, y, z] and rotation "
                             f"[w, x, y, z], got {t.tolist()} and {q.tolist()}")
        m = np.eye(4)
        m[:3, :3] = quat_to_matrix(*q)
        m[:3, 3] = t
        return m


def read_pcd_bin(path: Path) -> np.ndarray:
    """(N, 5) float32 x, y, z, intensity, ring of a nuScenes ``.pcd.bin``."""
    if not path.is_file():
        raise FileNotFoundError(f"nuScenes: lidar file {path} not found (expected <root>/samples/LIDAR_TOP/*.pcd.bin "
                                "or sweeps/LIDAR_TOP/)")
    raw = np.fromfile(path, dtype=np.float32)
    if raw.size % 5:
        raise ValueError(f"nuScenes: {path} holds {raw.size * 4} bytes, not a whole number of points "
                         "(x, y, z, intensity, ring: 20 bytes each)")
    return raw.reshape(-1, 5)


class NuScenesDataset:
    """nuScenes LIDAR_TOP keyframes (see the module's docstring). ``split``: an official split
    name or a list of scene names; ``sweeps``: previous sweeps merged into each keyframe;
    ``lidarseg``: read nuScenes-lidarseg where present ("auto"), or ignore it (False)."""

    def __init__(self, root: str | Path, version: str = "v1.0-trainval", split: str | list[str] = "train",
                 class_map: dict | None = None, sweeps: int = 0, cache_dir: str | Path | None = "default",
                 lidarseg: str | bool = "auto") -> None:
        self.root = Path(root)
        self.tables = NuScenesTables(self.root, version)
        self.version = version
        self.sweeps = int(sweeps)
        if self.sweeps < 0:
            raise ValueError(f"nuScenes: sweeps must be >= 0, got {sweeps}")
        self.class_map = {str(k): [str(p) for p in v] for k, v in (class_map or DEFAULT_CLASS_MAP).items()}
        self.class_names = tuple(self.class_map)
        self.cache_dir = cache_folder(cache_dir, "nuscenes")
        self.scenes = self._scenes(split)
        t = self.tables
        key_lidar: dict[str, dict] = {}
        for sd in t.table("sample_data"):
            if t.get("sample_data", sd, "is_key_frame") and f"/{LIDAR}/" in str(t.get("sample_data", sd, "filename")):
                key_lidar[t.get("sample_data", sd, "sample_token")] = sd
        self.samples: list[tuple[str, dict]] = []  # (scene name, sample) in scene order
        by_scene = {t.get("scene", s, "token"): t.get("scene", s, "name") for s in t.table("scene")}
        samples = t.by_token("sample")
        for scene_token, name in by_scene.items():
            if name not in self.scenes:
                continue
            token = t.get("scene", t.record("scene", scene_token), "first_sample_token")
            while token:
                s = samples.get(token)
                if s is None:
                    raise ValueError(f"nuScenes: {t.path('sample')} has no sample {token!r} (scene {name})")
                if token not in key_lidar:
                    raise ValueError(f"nuScenes: sample {token!r} (scene {name}) has no {LIDAR} keyframe in "
                                     f"{t.path('sample_data')}")
                self.samples.append((name, s))
                token = t.get("sample", s, "next")
        if not self.samples:
            raise ValueError(f"nuScenes: no sample of the split's {len(self.scenes)} scenes is in {t.dir}")
        self._key_lidar = key_lidar
        self.labelled = t.has("sample_annotation") and bool(t.table("sample_annotation"))
        seg = t.has("lidarseg") if lidarseg == "auto" else bool(lidarseg)
        if seg and not t.has("lidarseg"):
            raise FileNotFoundError(f"nuScenes: lidarseg=true but {t.path('lidarseg')} is missing")
        self.lidarseg = {t.get("lidarseg", r, "sample_data_token"): r for r in t.table("lidarseg")} if seg else None
        self.sem_classes = NUSCENES_CLASSES if self.lidarseg is not None else None
        self._annotations: dict[str, list[dict]] | None = None

    def _scenes(self, split) -> set[str]:
        if not isinstance(split, str):
            return {str(s) for s in split}
        splits = official_splits()
        name = f"mini_{split}" if self.version.endswith("mini") and split in ("train", "val") else split
        if name not in splits:
            raise ValueError(f"nuScenes: split {split!r}: expected one of {sorted(splits)} or a list of scene names")
        return set(splits[name])

    def __len__(self) -> int:
        return len(self.samples)

    @property
    def identity(self) -> str:
        tokens = [s["token"] for _, s in self.samples]
        return (f"nuscenes:{self.root.resolve()}:{self.version}:{len(tokens)}:{tokens[:1]}:{tokens[-1:]}:{self.sweeps}:"
                f"{sorted(self.class_map.items())}:{self.lidarseg is not None}:{LABEL_VERSION}")

    def _sweep_chain(self, sd: dict) -> list[dict]:
        out, t = [], self.tables
        token = t.get("sample_data", sd, "prev")
        while token and len(out) < self.sweeps:
            rec = t.record("sample_data", token)
            out.append(rec)
            token = t.get("sample_data", rec, "prev")
        return out

    def _cache_path(self, sd: dict) -> Path | None:
        sources = [self.root / sd["filename"], *(self.root / s["filename"] for s in self._sweep_chain(sd))]
        sources += [self.tables.path(n) for n in (*TABLES, "lidarseg")]
        if self.lidarseg is not None and sd["token"] in self.lidarseg:
            sources.append(self.root / self.lidarseg[sd["token"]]["filename"])
        return source_keyed_path(self.cache_dir, sources, v=LABEL_VERSION, classes=sorted(self.class_map.items()),
                                 sweeps=self.sweeps, seg=self.lidarseg is not None)

    def __getitem__(self, index: int) -> Frame:
        if not 0 <= index < len(self.samples):
            raise IndexError(f"NuScenesDataset index {index} out of range [0, {len(self.samples)})")
        sd = self._key_lidar[self.samples[index][1]["token"]]
        return cached(self._cache_path(sd), lambda: self._derive(index))

    def _sensor_points(self, sd: dict) -> np.ndarray:
        """The points of one sample_data in its ego frame, x, y, z, intensity (0-1), ring."""
        t = self.tables
        raw = read_pcd_bin(self.root / t.get("sample_data", sd, "filename"))
        cal = t.pose("calibrated_sensor", t.get("sample_data", sd, "calibrated_sensor_token"))
        out = raw.astype(np.float64)
        out[:, :3] = raw[:, :3].astype(np.float64) @ cal[:3, :3].T + cal[:3, 3]
        out[:, 3] = raw[:, 3] / 255.0
        return out

    def _annotations_of(self, sample_token: str) -> list[dict]:
        if self._annotations is None:
            self._annotations = {}
            for a in self.tables.table("sample_annotation") if self.tables.has("sample_annotation") else []:
                self._annotations.setdefault(self.tables.get("sample_annotation", a, "sample_token"), []).append(a)
        return self._annotations.get(sample_token, [])

    def _class_of(self, category: str) -> int:
        for i, patterns in enumerate(self.class_map.values()):
            if any(fnmatch.fnmatchcase(category, p) for p in patterns):
                return i
        return -1

    def _boxes(self, sample_token: str, global_to_ego: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str]]:
        """(boxes (M, 7) of every annotation in the ego frame, class index or -1, lidar point count, categories)."""
        t, rows, cls, npts, cats = self.tables, [], [], [], []
        for a in self._annotations_of(sample_token):
            inst = t.record("instance", t.get("sample_annotation", a, "instance_token"))
            cat = str(t.get("category", t.record("category", t.get("instance", inst, "category_token")), "name"))
            center = np.asarray(t.get("sample_annotation", a, "translation"), np.float64)
            w, length, h = (float(v) for v in t.get("sample_annotation", a, "size"))
            rot = global_to_ego[:3, :3] @ quat_to_matrix(*np.asarray(t.get("sample_annotation", a, "rotation"), np.float64))
            c = global_to_ego[:3, :3] @ center + global_to_ego[:3, 3]
            rows.append([c[0], c[1], c[2], length, w, h, np.arctan2(rot[1, 0], rot[0, 0])])
            cls.append(self._class_of(cat))
            npts.append(int(t.get("sample_annotation", a, "num_lidar_pts")))
            cats.append(cat)
        return (np.asarray(rows, np.float32).reshape(-1, 7), np.asarray(cls, np.int64), np.asarray(npts, np.int64), cats)

    def _derive(self, index: int) -> Frame:
        from mtlfw.data.semantickitti import ground_height

        t = self.tables
        scene, sample = self.samples[index]
        sd = self._key_lidar[sample["token"]]
        key_pose = t.pose("ego_pose", t.get("sample_data", sd, "ego_pose_token"))
        key_time = int(t.get("sample_data", sd, "timestamp"))
        key = self._sensor_points(sd)
        n = len(key)
        parts, lags = [key], [np.zeros(n)]
        to_key = np.linalg.inv(key_pose)
        for s in self._sweep_chain(sd):
            p = self._sensor_points(s)
            cal = t.pose("calibrated_sensor", t.get("sample_data", s, "calibrated_sensor_token"))
            p = p[np.hypot(p[:, 0] - cal[0, 3], p[:, 1] - cal[1, 3]) >= SWEEP_MIN_RANGE]
            m = to_key @ t.pose("ego_pose", t.get("sample_data", s, "ego_pose_token"))
            p[:, :3] = p[:, :3] @ m[:3, :3].T + m[:3, 3]
            parts.append(p)
            lags.append(np.full(len(p), (key_time - int(t.get("sample_data", s, "timestamp"))) * 1e-6))
        allp = np.concatenate(parts)
        points = np.c_[allp[:, :4], np.concatenate(lags)].astype(np.float32)
        attributes = {"ring": allp[:, 4].astype(np.int16)}
        meta = {"source": "nuscenes", "scene": scene, "sample": sample["token"], "timestamp_us": key_time,
                "sweep": str(self.root / sd["filename"]), "sweeps": len(parts) - 1}
        total = len(points)

        def pad(label: np.ndarray, fill) -> np.ndarray:  # sweep points carry no label
            out = np.full((total, *label.shape[1:]), fill, dtype=label.dtype)
            out[:n] = label
            return out

        if not self.labelled:
            return Frame(points=points, class_names=self.class_names, pose=key_pose, attributes=attributes,
                         meta={**meta, "annotated_boxes": False})
        boxes_all, cls, npts, cats = self._boxes(sample["token"], to_key)
        mapped = (cls >= 0) & (npts > 0)
        boxes = boxes_all[mapped]
        tp = torch.from_numpy(points[:n, :3])
        hit = points_in_boxes(tp, torch.from_numpy(np.concatenate([boxes, boxes_all[~mapped]])))
        inside = torch.where(hit < len(boxes), hit, torch.full_like(hit, -1))
        fg = (inside >= 0).numpy()
        ip = box_local_coords(tp, torch.from_numpy(boxes), inside).numpy().astype(np.float32)
        labels: dict[str, np.ndarray] = {}
        seg_rec = self.lidarseg.get(sd["token"]) if self.lidarseg is not None else None
        if seg_rec is not None:
            cat_ids = self._lidarseg_categories(seg_rec, n)
            names = self._category_names()
            table = np.full(max(len(names), int(cat_ids.max()) + 1), -1, np.int16)
            for idx, name in names.items():
                table[idx] = NUSCENES_MAP.get(name, -1)
            sem = table[cat_ids]
            noise = np.array([names.get(int(i), "noise") == "noise" for i in range(len(table))])[cat_ids]
            flat = np.array([names.get(int(i), "").startswith("flat.") for i in range(len(table))])[cat_ids]
            drive = np.array([names.get(int(i), "") == "flat.driveable_surface" for i in range(len(table))])[cat_ids]
            fg_seg = np.where(sem >= 0, sem < N_THINGS, -1).astype(np.int8)
            gc = np.where(noise, -1, flat).astype(np.int8)
            da = np.where(noise, -1, drive).astype(np.int8)
            gh = ground_height(points[:n, :3], gc == 1)
            gh[noise] = np.nan
            ip[fg_seg != 1] = np.nan
            labels = {"fg": pad(fg_seg, -1), "gc": pad(gc, -1), "da": pad(da, -1), "gh": pad(gh, np.nan),
                      "sem": pad(sem.astype(np.int8), -1), "ip": pad(ip, np.nan)}
        else:
            fg_lab = fg.astype(np.int8)
            fg_lab[(hit >= len(boxes)).numpy() & ~fg] = -1  # inside only an unmapped or empty box: unknown
            labels = {"fg": pad(fg_lab, -1), "ip": pad(ip, np.nan)}
        meta.update({"num_lidar_pts": npts[mapped].tolist(), "categories": [c for c, m in zip(cats, mapped, strict=True) if m]})
        return Frame(points=points, boxes=boxes, box_labels=cls[mapped], labels=labels, class_names=self.class_names,
                     pose=key_pose, attributes=attributes, meta=meta)

    def _category_names(self) -> dict[int, str]:
        """lidarseg index -> category name (category.json's ``index``)."""
        t = self.tables
        return {int(t.get("category", c, "index")): str(t.get("category", c, "name")) for c in t.table("category")}

    def _lidarseg_categories(self, rec: dict, n: int) -> np.ndarray:
        path = self.root / self.tables.get("lidarseg", rec, "filename")
        if not path.is_file():
            raise FileNotFoundError(f"nuScenes: lidarseg file {path} not found (named by {self.tables.path('lidarseg')})")
        ids = np.fromfile(path, dtype=np.uint8)
        if ids.size != n:
            raise ValueError(f"nuScenes: {path} holds {ids.size} labels for a scan of {n} points (one uint8 per point)")
        return ids.astype(np.int64)
