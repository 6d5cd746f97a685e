"""Ground-truth sampling (SECOND / OpenPCDet ``gt_sampling``): a database of objects cut from
the training frames, pasted into other training frames.

The database is itself a :class:`~mtlfw.data.frame.Frame`: the points of every object with at
least ``min_points`` points, object after object, with their per-point labels and attributes,
the objects' boxes as its boxes and the ``gt_object`` attribute naming each point's box. It is
built once per data set and cached beside the frames (``python -m mtlfw.gt_database
data=...``, or on first use), atomically, like a frame.

:class:`GTSampling` pastes objects at the pose they were recorded in, into a frame where they
collide with no box (BEV overlap), moved in z onto the frame's ground under them; every
point-wise label travels through its spec: the object's own labels (FG 1, IP of its box, DA
and GC 0, a plugin's label) come along, height labels (GH) move with the object, and the
frame's points inside a pasted box are removed.
"""

from __future__ import annotations

import hashlib
import json
import logging
from collections.abc import Callable, Mapping, Sequence
from dataclasses import replace
from functools import partial
from pathlib import Path

import numpy as np
import torch

from mtlfw.data.cache import FRAME_SUFFIX, LOAD_ERRORS, cache_root, load_frame, save_frame
from mtlfw.data.frame import PER_BOX_META, Frame
from mtlfw.data.labels import LABELS, derive_labels, label_spec

log = logging.getLogger(__name__)

DATABASE_VERSION = 1
OBJECT_ATTRIBUTE = "gt_object"


def dataset_identity(ds) -> str:
    """What names a data set's frames for the database cache: its ``identity`` (the synthetic
    world and the AV2 reader have one), through ``torch.utils.data.Subset``."""
    from torch.utils.data import Subset

    if isinstance(ds, Subset):
        idx = hashlib.sha1(np.asarray(list(ds.indices), np.int64).tobytes()).hexdigest()[:12]
        return f"{dataset_identity(ds.dataset)}[subset {idx}]"
    ident = getattr(ds, "identity", None)
    if ident is None:
        raise ValueError(f"ground-truth sampling: the data set {type(ds).__name__} has no `identity` to cache its database "
                         "under; give gt_sampling.database=<path of a database file>")
    return str(ident)


def _dataset_cache_dir(ds) -> Path | None:
    from mtlfw.data.datamodule import source_attr

    d = source_attr(ds, "cache_dir")
    return Path(d) if d is not None else None


def database_path(ds, min_points: int, cache_dir: str | Path | None = "default") -> Path:
    """Where the database of data set ``ds`` lives: one file per data set, per ``min_points``
    and per set of registered labels (a plugin's new label makes a new database), under
    ``cache_dir``/gt_database; by default beside the data set's own cache (its ``cache_dir``),
    or under the cache root (``$MTLFW_CACHE_DIR`` or ``~/.cache/mtlfw``) when it has none."""
    key = json.dumps({"v": DATABASE_VERSION, "data": dataset_identity(ds), "min_points": int(min_points),
                      "labels": sorted(LABELS.names())}, sort_keys=True)
    if cache_dir in (None, "default"):
        root = _dataset_cache_dir(ds) or cache_root()
    else:
        root = Path(cache_dir)
    return root / "gt_database" / f"{hashlib.sha1(key.encode()).hexdigest()[:16]}{FRAME_SUFFIX}"


def _fill(dtype: np.dtype, shape: tuple[int, ...]) -> np.ndarray:
    return np.full(shape, -1 if np.issubdtype(dtype, np.integer) else np.nan, dtype=dtype)


def build_database(frames, min_points: int = 5, labels: Sequence[str] | None = None) -> Frame:
    """Cut every object with at least ``min_points`` points out of ``frames`` (any indexable
    of :class:`Frame`): its points (those inside its box, as FG counts them, less the ground
    returns, GC 1, where the frame has GC), their labels (the frame's own and those ``labels``
    derive; all registered labels by default) and attributes.
    A label or attribute a frame lacks is unknown (-1 / NaN) on its objects' points."""
    from mtlfw.geometry.boxes import points_in_boxes

    names = tuple(LABELS.names()) if labels is None else tuple(labels)
    objects: list[tuple[np.ndarray, dict, dict]] = []  # per object: points, labels, attributes
    boxes, cls, source = [], [], []
    dtypes: dict[str, tuple[np.dtype, tuple[int, ...]]] = {}  # attribute -> dtype, per-point shape
    class_names, width = None, None
    for fi in range(len(frames)):
        f = derive_labels(frames[fi], names)
        if class_names is None:
            class_names, width = f.class_names, f.points.shape[1]
        elif f.class_names != class_names or f.points.shape[1] != width:
            raise ValueError(f"ground-truth database: frame {fi} has classes {f.class_names} and {f.points.shape[1]} point "
                             f"columns, frame 0 has {class_names} and {width}")
        if f.boxes.shape[0] == 0:
            continue
        for k, v in f.attributes.items():
            dtypes.setdefault(k, (v.dtype, v.shape[1:]))
        idx = points_in_boxes(torch.from_numpy(np.ascontiguousarray(f.points)), torch.from_numpy(f.boxes)).numpy()
        order = np.argsort(idx, kind="stable")
        starts = np.searchsorted(idx[order], np.arange(f.boxes.shape[0] + 1))
        ground = f.labels["gc"] == 1 if "gc" in f.labels else np.zeros(f.num_points, bool)
        for b in range(f.boxes.shape[0]):
            sel = order[starts[b]:starts[b + 1]]
            sel = sel[~ground[sel]]  # the ground under an object stays where it is
            if sel.size < min_points:
                continue
            objects.append((f.points[sel], {k: v[sel] for k, v in f.labels.items()}, {k: v[sel] for k, v in f.attributes.items()}))
            boxes.append(f.boxes[b])
            cls.append(f.box_labels[b])
            source.append(fi)
    counts = [o[0].shape[0] for o in objects]
    label_names = sorted({k for o in objects for k in o[1]})
    labels = {k: np.concatenate([o[1][k] if k in o[1] else label_spec(k).unknown(n) for o, n in zip(objects, counts)])
              for k in label_names}
    attributes = {k: np.concatenate([o[2][k] if k in o[2] else _fill(dt, (n, *shape)) for o, n in zip(objects, counts)])
                  for k, (dt, shape) in dtypes.items() if objects}
    attributes[OBJECT_ATTRIBUTE] = np.repeat(np.arange(len(objects), dtype=np.int32), counts)
    return Frame(points=np.concatenate([o[0] for o in objects]) if objects else np.zeros((0, width or 4), np.float32),
                 boxes=np.stack(boxes).astype(np.float32) if boxes else np.zeros((0, 7), np.float32),
                 box_labels=np.asarray(cls, np.int64), labels=labels,
                 class_names=class_names or ("VEHICLE", "PEDESTRIAN"), attributes=attributes,
                 meta={"source": "ground-truth database", "source_frames": source, "min_points": int(min_points),
                       "frames": len(frames)})


def load_database(path: Path) -> Frame:
    """Read a database written by :func:`database_for`; a file that is not one is an error naming it."""
    try:
        db = load_frame(path)
    except LOAD_ERRORS as e:
        raise ValueError(f"ground-truth database {path}: cannot be read ({e}); delete it to rebuild") from e
    if OBJECT_ATTRIBUTE not in db.attributes:
        raise ValueError(f"ground-truth database {path}: no {OBJECT_ATTRIBUTE!r} attribute: not a database")
    return db


def _load_or_build(path: Path, build: Callable[[], Frame]) -> Frame:
    if path.exists():
        try:
            return load_database(path)
        except ValueError:
            log.warning("ground-truth database %s is unreadable; building it again", path)
            path.unlink(missing_ok=True)
    db = build()
    save_frame(db, path)
    log.info("ground-truth database: %d objects from %s frames -> %s", db.boxes.shape[0], db.meta.get("frames"), path)
    return db


def database_for(ds, min_points: int = 5, cache_dir: str | Path | None = "default", path: str | Path | None = None,
                 rebuild: bool = False) -> tuple[Path, Frame]:
    """The database of data set ``ds``, at ``path`` or cached per data set under ``cache_dir``:
    built and written atomically when missing, torn or ``rebuild``."""
    path = Path(path) if path is not None else database_path(ds, min_points, cache_dir)
    if rebuild:
        path.unlink(missing_ok=True)
    return path, _load_or_build(path, partial(build_database, ds, min_points))


class GTSampling:
    """Paste up to ``sample[class]`` database objects of each class into a training frame.

    Candidates are drawn without replacement; one is kept when its box overlaps (BEV IoU > 0)
    neither the frame's boxes nor those kept before it, and, where the frame and the database
    have the ``ground_label`` (a ``height`` label, GH), when the frame's ground under it is
    known: the median ground height of the frame's points within ``ground_radius`` metres of the
    box centre. The object moves in z by that minus the median ground height under its own
    points, and so do its height labels. The frame's points inside kept boxes are removed.

    ``database``: a database :class:`Frame` or the path of one (read on first use, so that a
    loader worker reads it itself); ``build``: makes the database when the path holds none
    (or a torn one), which is then written there.
    """

    def __init__(self, database: Frame | str | Path, sample: Mapping[str, int], ground_label: str | None = "gh",
                 ground_radius: float = 2.0, build: Callable[[], Frame] | None = None) -> None:
        self._db = database if isinstance(database, Frame) else None
        self.path = None if isinstance(database, Frame) else Path(database)
        self.build = build
        self.sample = {str(k): int(v) for k, v in sample.items()}
        if any(v < 0 for v in self.sample.values()):
            raise ValueError(f"gt_sampling.sample: counts must be >= 0, got {self.sample}")
        self.ground_label, self.ground_radius = ground_label, float(ground_radius)
        if self._db is not None:
            self._index(self._db)

    def __getstate__(self):
        state = dict(self.__dict__)
        if self.path is not None:  # workers read the file themselves
            state.update(_db=None, _starts=None, _by_class=None)
        return state

    def _index(self, db: Frame) -> None:
        unknown = sorted(set(self.sample) - set(db.class_names))
        if unknown:
            raise ValueError(f"gt_sampling.sample: unknown class(es) {unknown}; the database has {list(db.class_names)}")
        obj = db.attributes[OBJECT_ATTRIBUTE]
        self._starts = np.searchsorted(obj, np.arange(db.boxes.shape[0] + 1))
        self._by_class = {c: np.nonzero(db.box_labels == db.class_names.index(c))[0] for c in self.sample}
        self._db = db

    @property
    def database(self) -> Frame:
        """The database (read, or built and written, on first use)."""
        if self._db is None:
            if self.build is None:
                db = load_database(self.path)
            else:
                db = _load_or_build(self.path, self.build)
            self._index(db)
        return self._db

    def _ground(self, box: np.ndarray, by_x: tuple[np.ndarray, np.ndarray, np.ndarray]) -> float | None:
        """Median ground height of the frame's points within ``ground_radius`` of the box centre
        (in BEV); None where none is known. ``by_x``: the frame's points with a known ground
        height, sorted by x (:meth:`_by_x`), so that only a strip of them is measured."""
        xs, ys, gh = by_x
        r = self.ground_radius
        pad = r * (1 + 1e-5) + 1e-5  # the strip a little wider than the circle: the exact test decides
        s, e = np.searchsorted(xs, box[0] - pad, side="left"), np.searchsorted(xs, box[0] + pad, side="right")
        x, y, g = xs[s:e], ys[s:e], gh[s:e]
        near = (x - box[0]) ** 2 + (y - box[1]) ** 2 <= r**2
        return float(np.median(g[near])) if near.any() else None

    def _by_x(self, frame: Frame) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        gh = frame.labels[self.ground_label]
        known = np.flatnonzero(np.isfinite(gh))
        order = known[np.argsort(frame.points[known, 0])]
        return frame.points[order, 0], frame.points[order, 1], gh.take(order)

    def __call__(self, frame: Frame, rng: np.random.Generator) -> Frame:
        from mtlfw.geometry.boxes import points_in_boxes
        from mtlfw.geometry.iou import box_iou_bev

        db = self.database
        if db.class_names != frame.class_names:
            raise ValueError(f"gt_sampling: the database has classes {db.class_names}, the frame {frame.class_names}")
        if db.points.shape[1] != frame.points.shape[1]:
            raise ValueError(f"gt_sampling: database points have {db.points.shape[1]} columns, the frame's {frame.points.shape[1]}")
        cand = np.concatenate([rng.choice(ids, min(n, ids.size), replace=False) for c, n in self.sample.items()
                               if (ids := self._by_class[c]).size and n > 0] or [np.zeros(0, np.int64)])
        if cand.size == 0:
            return frame
        placed = torch.from_numpy(frame.boxes.astype(np.float32))
        cb = torch.from_numpy(db.boxes[cand].astype(np.float32))
        free = ~(box_iou_bev(cb, placed) > 0).any(dim=1).numpy() if placed.shape[0] else np.ones(cand.size, dtype=bool)
        pair = (box_iou_bev(cb, cb) > 0).numpy()
        ground = self.ground_label is not None and self.ground_label in frame.labels and self.ground_label in db.labels
        by_x = None  # sorted on the first candidate that needs it
        kept, shifts = [], []
        for j in range(cand.size):
            if not free[j] or pair[j, kept].any():
                continue
            dz = 0.0
            if ground:
                by_x = self._by_x(frame) if by_x is None else by_x
                g = self._ground(db.boxes[cand[j]], by_x)
                if g is None:  # no ground known under it: it cannot be placed
                    continue
                s, e = self._starts[cand[j]], self._starts[cand[j] + 1]
                own = db.labels[self.ground_label][s:e]
                own = own[np.isfinite(own)]
                dz = g - float(np.median(own)) if own.size else 0.0
            kept.append(j)
            shifts.append(dz)
        if not kept:
            return frame
        ids = cand[kept]
        new_boxes = db.boxes[ids].copy()
        new_boxes[:, 2] += np.asarray(shifts, np.float32)
        inside = points_in_boxes(torch.from_numpy(np.ascontiguousarray(frame.points)), torch.from_numpy(new_boxes)).numpy()
        keep = np.flatnonzero(inside < 0)  # rows by index: a take is ~10x a boolean mask's speed
        sl = [np.arange(self._starts[i], self._starts[i + 1]) for i in ids]
        rows = np.concatenate(sl)
        dz_pt = np.repeat(np.asarray(shifts, np.float32), [s.size for s in sl])
        pts = db.points[rows].copy()
        pts[:, 2] += dz_pt
        labels = {}
        for k, v in frame.labels.items():
            spec = label_spec(k)
            obj = spec.translate_z(db.labels[k][rows], dz_pt) if k in db.labels else spec.unknown(rows.size)
            labels[k] = np.concatenate([v.take(keep, axis=0), obj.astype(v.dtype, copy=False)])
        attributes = {}
        for k, v in frame.attributes.items():
            obj = db.attributes[k][rows] if k in db.attributes else _fill(v.dtype, (rows.size, *v.shape[1:]))
            attributes[k] = np.concatenate([v.take(keep, axis=0), obj.astype(v.dtype, copy=False)])
        meta = dict(frame.meta)
        for k in PER_BOX_META:  # the pasted boxes' per-box facts are not known here
            if isinstance(meta.get(k), list) and len(meta[k]) == len(frame.boxes):
                meta[k] = [*meta[k], *[None] * len(ids)]
        return replace(frame, points=np.concatenate([frame.points.take(keep, axis=0), pts.astype(frame.points.dtype, copy=False)]),
                       boxes=np.concatenate([frame.boxes, new_boxes]).astype(np.float32),
                       box_labels=np.concatenate([frame.box_labels, db.box_labels[ids]]), labels=labels, attributes=attributes,
                       meta=meta)
