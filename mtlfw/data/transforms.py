"""Frame transforms: range crop and training augmentation, applied consistently to the
points, the boxes and every point-wise label."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import numpy as np

from mtlfw.data.frame import Frame
from mtlfw.data.labels import label_spec

FRONT_VIEW_RANGE = (0.0, -40.0, -1.5, 70.4, 40.0, 4.0)
FULL_RANGE = (-70.4, -70.4, -1.5, 70.4, 70.4, 4.0)


def _select(frame: Frame, keep: np.ndarray) -> Frame:
    return replace(frame, points=frame.points[keep], labels={k: v[keep] for k, v in frame.labels.items()},
                   attributes={k: v[keep] for k, v in frame.attributes.items()})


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
        p = frame.points[:, :3]
        keep = np.all((p >= lo) & (p < hi), axis=1)
        out = _select(frame, keep)
        if frame.boxes.shape[0]:
            c = frame.boxes[:, :3]
            kb = np.all((c[:, :2] >= lo[:2]) & (c[:, :2] < hi[:2]), axis=1)
            out = replace(out, boxes=frame.boxes[kb], box_labels=frame.box_labels[kb])
        return out


class RandomFlipX:
    """Mirror about the x axis (y -> -y) with probability ``p``."""

    def __init__(self, p: float = 0.5) -> None:
        self.p = p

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
        self.max_angle = max_angle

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
        self.lo, self.hi = lo, hi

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

        idx = points_in_boxes(torch.from_numpy(np.ascontiguousarray(frame.points[:, :3])), torch.from_numpy(frame.boxes)).numpy()
        counts = np.bincount(idx[idx >= 0], minlength=frame.boxes.shape[0])
        keep = counts >= self.min_points
        if keep.all():
            return frame
        return replace(frame, boxes=frame.boxes[keep], box_labels=frame.box_labels[keep])


class Compose:
    def __init__(self, transforms: Sequence) -> None:
        self.transforms = list(transforms)

    def __call__(self, frame: Frame, rng: np.random.Generator) -> Frame:
        for t in self.transforms:
            frame = t(frame, rng)
        return frame


def build_transforms(point_cloud_range: Sequence[float], augment: bool, flip: float = 0.5,
                     rotation: float = np.pi / 4, scaling: tuple[float, float] = (0.95, 1.05),
                     min_box_points: int = 0) -> Compose:
    """Augmentation (when ``augment``), the range crop, then (``min_box_points`` > 0) the boxes
    with fewer points dropped: a training or evaluation pipeline."""
    ts: list = []
    if augment:
        if flip > 0:
            ts.append(RandomFlipX(flip))
        if rotation > 0:
            ts.append(GlobalRotation(rotation))
        if scaling is not None and tuple(scaling) != (1.0, 1.0):
            ts.append(GlobalScaling(*scaling))
    ts.append(RangeCrop(point_cloud_range))
    if min_box_points > 0:
        ts.append(DropEmptyBoxes(min_box_points))
    return Compose(ts)
