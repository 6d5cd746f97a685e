"""The per-frame record every data source produces."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mtlfw.data.labels import LABELS, label_spec

DEFAULT_CLASSES = ("VEHICLE", "PEDESTRIAN")
#: ``meta`` keys that hold one entry per box (kept aligned when transforms drop or add boxes)
PER_BOX_META = ("difficulty", "types", "num_interior_pts", "num_lidar_pts", "categories")


def keep_boxes(frame: Frame, keep: np.ndarray) -> Frame:
    """``frame`` with only the boxes ``keep`` selects (a bool mask or indices), their per-box
    ``meta`` entries (:data:`PER_BOX_META`) with them."""
    from dataclasses import replace

    idx = np.flatnonzero(keep) if np.asarray(keep).dtype == np.bool_ else np.asarray(keep, np.int64)
    meta = dict(frame.meta)
    for k in PER_BOX_META:
        v = meta.get(k)
        if isinstance(v, list) and len(v) == len(frame.boxes):
            meta[k] = [v[i] for i in idx]
    return replace(frame, boxes=frame.boxes[idx], box_labels=frame.box_labels[idx], meta=meta)


@dataclass
class Frame:
    """One LiDAR sweep with whatever labels exist for it, in the ego frame (x fwd, y left, z up).

    points: (N, 4) float32 x, y, z, intensity.
    boxes: (M, 7) float32 (x, y, z_center, l, w, h, yaw); ``box_labels`` (M,) int64 index into
        ``class_names``.
    labels: per-point arrays of registered labels (:mod:`mtlfw.data.labels`), each of its
        spec's shape: ``fg``/``da``/``gc`` (N,) int8 in {0, 1} or -1 (unknown), ``ip`` (N, 3)
        float32 in [0, 1]^3 or NaN (not foreground), ``gh`` (N,) float32 ground height in
        metres or NaN (unknown), and any label a plugin registers. A missing key means the
        label does not exist for this frame.
    attributes: raw per-point facts that are not training targets, (N,) or (N, k) each: e.g.
        ``ring`` (the laser that fired), ``material`` (synthetic: what the ray hit). Transforms
        carry them like labels; label specs may derive labels from them.
    pose: (4, 4) float64 world_SE3_ego when known.
    meta: facts about the frame: ``source`` (its data set), ``dataset`` (its set in a mix),
        ``scored_view`` (the part of the scan its boxes annotate), ``annotated_boxes`` (False:
        the data set draws no boxes for this frame, so no box is not "no object": detection
        neither trains nor scores there; SemanticKITTI, unlabelled splits).
    """

    points: np.ndarray
    boxes: np.ndarray = field(default_factory=lambda: np.zeros((0, 7), np.float32))
    box_labels: np.ndarray = field(default_factory=lambda: np.zeros((0,), np.int64))
    labels: dict[str, np.ndarray] = field(default_factory=dict)
    class_names: tuple[str, ...] = DEFAULT_CLASSES
    pose: np.ndarray | None = None
    attributes: dict[str, np.ndarray] = field(default_factory=dict)
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        src = self.meta.get("source", "frame")
        p = self.points
        if not isinstance(p, np.ndarray) or p.ndim != 2 or p.shape[1] < 3:
            raise ValueError(f"{src}: points must be an (N, 3+) array, got shape {getattr(p, 'shape', None)}")
        n = p.shape[0]
        if self.boxes.ndim != 2 or self.boxes.shape[1] != 7:
            raise ValueError(f"{src}: boxes must be (M, 7), got {self.boxes.shape}")
        if self.box_labels.shape != (self.boxes.shape[0],):
            raise ValueError(f"{src}: box_labels must be ({self.boxes.shape[0]},), got {self.box_labels.shape}")
        if self.boxes.shape[0] and (self.box_labels.min() < 0 or self.box_labels.max() >= len(self.class_names)):
            raise ValueError(f"{src}: box_labels must index class_names {self.class_names}")
        if self.boxes.shape[0]:
            bad = ~(np.isfinite(self.boxes).all(axis=1) & (self.boxes[:, 3:6] > 0).all(axis=1))
            if bad.any():
                i = np.flatnonzero(bad)
                raise ValueError(f"{self._where()}: {i.size} of {self.boxes.shape[0]} boxes are not finite boxes with "
                                 f"positive sizes (rows {i[:5].tolist()}{' ...' if i.size > 5 else ''}: "
                                 f"{self.boxes[i[0]].tolist()} as x, y, z, l, w, h, yaw); fix or drop them in the data")
        if self.pose is not None and not (np.shape(self.pose) == (4, 4) and np.isfinite(self.pose).all()):
            raise ValueError(f"{self._where()}: pose must be a finite (4, 4) world_SE3_ego matrix, got "
                             f"{np.asarray(self.pose).tolist()}")
        for k, v in self.labels.items():
            if k not in LABELS:
                raise ValueError(f"{src}: unknown label {k!r}; registered labels: {', '.join(LABELS.names())} "
                                 "(a plugin registers its own with mtlfw.data.labels.register_label)")
            label_spec(k).check(v, n, src)
        for k, v in self.attributes.items():
            if not isinstance(v, np.ndarray) or v.ndim not in (1, 2) or v.shape[0] != n:
                raise ValueError(f"{src}: point attribute {k!r} must be an (N,) or (N, k) array with N = {n}, "
                                 f"got shape {getattr(v, 'shape', None)}")

    def _where(self) -> str:
        """The frame for messages: its source and, where known, its file, log and timestamp."""
        m = self.meta
        parts = [str(m.get(k)) for k in ("sweep", "log", "timestamp_ns", "seed") if m.get(k) is not None]
        return f"{m.get('source', 'frame')} ({', '.join(parts)})" if parts else str(m.get("source", "frame"))

    @property
    def annotated_boxes(self) -> bool:
        """Whether the frame's boxes are annotations (see ``meta``)."""
        return bool(self.meta.get("annotated_boxes", True))

    @property
    def num_points(self) -> int:
        return self.points.shape[0]
