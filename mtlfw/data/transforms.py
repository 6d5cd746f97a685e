"""Frame transforms: range crop and training augmentation, applied consistently to the
points, the boxes and every point-wise label."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import numpy as np

from mtlfw.data.frame import Frame, keep_boxes
from mtlfw.data.labels import label_spec

FRONT_VIEW_RANGE = (0.0, -40.0, -1.5, 70.4, 40.0, 4.0)
FULL_RANGE = (-70.4, -70.4, -1.5, 70.4, 70.4, 4.0)


def _select(frame: Frame, keep: np.ndarray) -> Frame:
    idx = np.flatnonzero(keep) if keep.dtype == bool else keep  # a take by index: ~10x a boolean mask's speed
    return replace(frame, points=frame.points.take(idx, axis=0), labels={k: v.take(idx, axis=0) for k, v in frame.labels.items()},
                   attributes={k: v.take(idx, axis=0) for k, v in frame.attributes.items()})


def _in_range(xyz: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """lo <= p < hi on every axis, column by column (numpy broadcasts (N, 3) against (3,) slowly)."""
    keep = (xyz[:, 0] >= lo[0]) & (xyz[:, 0] < hi[0])
    for a in range(1, lo.shape[0]):
        keep &= (xyz[:, a] >= lo[a]) & (xyz[:, a] < hi[a])
    return keep


def _labels(frame: Frame, how) -> dict[str, np.ndarray]:
    """Every label through its spec's rule: ``how(spec, value) -> value``."""
    return {k: how(label_spec(k), v) for k, v in frame.labels.items()}


class RangeCrop:
    """Keep points with ``min <= p < max`` on every axis, and boxes whose centre is in range."""

    def __init__(self, point_cloud_range: Sequence[float]) -> None:
        if len(point_cloud_range) != 6:
            raise ValueError(f"point_cloud_range must have 6 values, got {list(point_cloud_range)}")
        self.range = np.asarray(point_cloud_range, dtype=np.float32)

    def __call__(self, frame: Frame, rng: np.random.Generator | None = None) -> Frame:
        lo, hi = self.range[:3], self.range[3:]
        out = _select(frame, _in_range(frame.points, lo, hi))
        if frame.boxes.shape[0]:
            out = keep_boxes(out, _in_range(frame.boxes, lo[:2], hi[:2]))
        return out


class RandomFlipX:
    """Mirror about the x axis (y -> -y) with probability ``p``."""

    def __init__(self, p: float = 0.5) -> None:
        if not 0.0 <= float(p) <= 1.0:
            raise ValueError(f"augment.flip must be a probability in [0, 1], got {p}")
        self.p = float(p)

    def __call__(self, frame: Frame, rng: np.random.Generator) -> Frame:
        if rng.random() >= self.p:
            return frame
        pts = frame.points.copy()
        pts[:, 1] = -pts[:, 1]
        boxes = frame.boxes.copy()
        boxes[:, 1] = -boxes[:, 1]
        boxes[:, 6] = -boxes[:, 6]
        # each label as its spec says (ip: the box frame is mirrored too, its y axis flips)
        return replace(frame, points=pts, boxes=boxes, labels=_labels(frame, lambda spec, v: spec.flip_y(v)))


class GlobalRotation:
    """Rotate about z by an angle uniform in ``[-max_angle, max_angle]`` radians."""

    def __init__(self, max_angle: float = np.pi / 4) -> None:
        if not (np.isfinite(max_angle) and 0.0 <= float(max_angle) <= np.pi):
            raise ValueError(f"augment.rotation must be the largest turn in radians, in [0, pi], got {max_angle}")
        self.max_angle = float(max_angle)

    def __call__(self, frame: Frame, rng: np.random.Generator) -> Frame:
        a = rng.uniform(-self.max_angle, self.max_angle)
        c, s = np.cos(a), np.sin(a)
        rot = np.array([[c, -s], [s, c]], dtype=np.float32)
        pts = frame.points.copy()
        pts[:, :2] = pts[:, :2] @ rot.T
        boxes = frame.boxes.copy()
        boxes[:, :2] = boxes[:, :2] @ rot.T
        boxes[:, 6] = np.angle(np.exp(1j * (boxes[:, 6] + a)))
        # vector labels turn with the frame; ip (box frame) and gh (a height) are invariant
        return replace(frame, points=pts, boxes=boxes, labels=_labels(frame, lambda spec, v: spec.rotate_z(v, a)))


class GlobalScaling:
    """Scale the scene by a factor uniform in ``[lo, hi]``; heights and sizes scale with it."""

    def __init__(self, lo: float = 0.95, hi: float = 1.05) -> None:
        if not (np.isfinite([lo, hi]).all() and 0.0 < float(lo) <= float(hi)):
            raise ValueError(f"augment.scaling must be [low, high] factors with 0 < low <= high, got [{lo}, {hi}]")
        self.lo, self.hi = float(lo), float(hi)

    def __call__(self, frame: Frame, rng: np.random.Generator) -> Frame:
        f = np.float32(rng.uniform(self.lo, self.hi))
        pts = frame.points.copy()
        pts[:, :3] *= f
        boxes = frame.boxes.copy()
        boxes[:, :6] *= f
        return replace(frame, points=pts, boxes=boxes, labels=_labels(frame, lambda spec, v: spec.scale(v, f)))


class DropEmptyBoxes:
    """Drop boxes holding fewer than ``min_points`` points of the frame (after the crop: points
    out of range do not count). An object the sensor does not see cannot be learnt or found,
    and the benchmarks do not score it (Argoverse 2, nuScenes and Waymo drop boxes without a
    LiDAR point). ``min_points=0`` keeps every box."""

    def __init__(self, min_points: int = 1) -> None:
        if min_points < 0:
            raise ValueError(f"min_box_points must be >= 0, got {min_points}")
        self.min_points = int(min_points)

    def __call__(self, frame: Frame, rng: np.random.Generator | None = None) -> Frame:
        if self.min_points == 0 or frame.boxes.shape[0] == 0:
            return frame
        import torch

        from mtlfw.geometry.boxes import points_in_boxes

        idx = points_in_boxes(torch.from_numpy(np.ascontiguousarray(frame.points)), torch.from_numpy(frame.boxes)).numpy()
        counts = np.bincount(idx[idx >= 0], minlength=frame.boxes.shape[0])
        keep = counts >= self.min_points
        if keep.all():
            return frame
        return keep_boxes(frame, keep)


class Sparsify:
    """A sparser sensor's view of a frame: ``beams`` of the frame's rings kept, every k-th by
    elevation (rings ordered by the mean elevation of their points, so a 64-beam scan kept to
    16 beams is what a 16-beam sensor with the same field of view would see), then each
    remaining point dropped with probability ``drop``. Point-wise labels travel with their
    points; the boxes stay (those left without a point go with ``min_box_points``). Needs the
    frame's ``ring`` attribute for ``beams``."""

    def __init__(self, beams: int | None = None, drop: float = 0.0) -> None:
        if beams is not None and int(beams) < 1:
            raise ValueError(f"density.beams must be >= 1 (or null: every beam), got {beams}")
        if not 0.0 <= float(drop) < 1.0:
            raise ValueError(f"density.drop must be in [0, 1): the share of points dropped, got {drop}")
        self.beams, self.drop = (None if beams is None else int(beams)), float(drop)

    def __call__(self, frame: Frame, rng: np.random.Generator) -> Frame:
        keep = np.ones(frame.points.shape[0], dtype=bool)
        if self.beams is not None:
            ring = frame.attributes.get("ring")
            if ring is None:
                raise ValueError(f"density.beams={self.beams}: the frame has no per-point `ring` attribute (the laser "
                                 f"that fired); its attributes: {sorted(frame.attributes)}")
            rings, inverse = np.unique(ring, return_inverse=True)
            if self.beams < len(rings):
                p = frame.points
                elevation = np.arctan2(p[:, 2], np.hypot(p[:, 0], p[:, 1]))
                mean_el = np.bincount(inverse, weights=elevation) / np.bincount(inverse)
                step = len(rings) / self.beams
                kept = np.zeros(len(rings), dtype=bool)
                kept[np.argsort(mean_el)[(np.arange(self.beams) * step).astype(int)]] = True
                keep &= kept[inverse]
        if self.drop > 0:
            keep &= rng.random(keep.shape[0]) >= self.drop
        return frame if keep.all() else _select(frame, keep)


class Compose:
    def __init__(self, transforms: Sequence) -> None:
        self.transforms = list(transforms)

    def __call__(self, frame: Frame, rng: np.random.Generator) -> Frame:
        for t in self.transforms:
            frame = t(frame, rng)
        return frame


def build_transforms(point_cloud_range: Sequence[float], augment: bool, flip: float = 0.5,
                     rotation: float = np.pi / 4, scaling: tuple[float, float] = (0.95, 1.05),
                     min_box_points: int = 0, density: dict | None = None) -> Compose:
    """A sparser input (``density``: :class:`Sparsify`'s ``beams`` / ``drop``), augmentation
    (when ``augment``), the range crop, then (``min_box_points`` > 0) the boxes with fewer
    points dropped: a training or evaluation pipeline."""
    ts: list = []
    if density:
        unknown = sorted(set(density) - {"beams", "drop"})
        if unknown:
            raise ValueError(f"data.density: unknown key(s) {unknown}; known: beams (rings kept), drop (share of points dropped)")
        if density.get("beams") is not None or float(density.get("drop") or 0.0) > 0:
            ts.append(Sparsify(density.get("beams"), float(density.get("drop") or 0.0)))
    if augment:
        flip_t, rot_t = RandomFlipX(flip), GlobalRotation(rotation)  # checked whether used or not
        if flip_t.p > 0:
            ts.append(flip_t)
        if rot_t.max_angle > 0:
            ts.append(rot_t)
        if scaling is not None:
            if isinstance(scaling, (str, bytes)) or len(scaling) != 2:
                raise ValueError(f"augment.scaling must be [low, high] (two factors), got {scaling!r}")
            scale_t = GlobalScaling(*scaling)
            if (scale_t.lo, scale_t.hi) != (1.0, 1.0):
                ts.append(scale_t)
    ts.append(RangeCrop(point_cloud_range))
    if min_box_points > 0:
        ts.append(DropEmptyBoxes(min_box_points))
    return Compose(ts)
