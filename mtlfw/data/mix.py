"""Training across data sets: the frames of several readers in one run (``data=mix``).

Every frame keeps exactly the labels its data set gives (a head trains and is scored only where
its labels exist); its boxes' classes are re-indexed onto the run's one class list (each set
names its classes through its own ``class_map``), and ``meta["dataset"]`` names its set, so that
validation reports every metric per data set (``val/<set>/<task>/...``) beside the metrics over
all of them.
"""

from __future__ import annotations

import bisect
import logging
from collections.abc import Sequence
from dataclasses import replace

import numpy as np
from torch.utils.data import Dataset

from mtlfw.data.frame import Frame

log = logging.getLogger("mtlfw.data")


class MixedFrames(Dataset):
    """The frames of ``parts`` ((set name, frames) each) one after the other, their boxes'
    classes onto ``classes``. A set whose semantic class list (its ``sem_classes``) is not
    ``sem_classes`` gives no ``sem`` label here (its ids index another list). ``point_features``:
    the columns of every point; a set with fewer gets zeros appended (a time lag of 0 where a set
    merges no sweeps), one with more is an error."""

    def __init__(self, parts: Sequence[tuple[str, Dataset]], classes: Sequence[str],
                 sem_classes: Sequence[str] | None = None, own_sem: dict[str, Sequence[str] | None] | None = None,
                 point_features: int | None = None) -> None:
        self.parts = [(str(n), ds) for n, ds in parts]
        self.point_features = None if point_features is None else int(point_features)
        self.classes = tuple(classes)
        self.sem_classes = tuple(sem_classes) if sem_classes is not None else None
        own_sem = own_sem or {}
        self._drop_sem = {n for n, _ in self.parts if own_sem.get(n) is not None and
                          (self.sem_classes is None or tuple(own_sem[n]) != self.sem_classes)}
        self.offsets = np.cumsum([0] + [len(ds) for _, ds in self.parts]).tolist()
        self._maps: dict[tuple[str, tuple[str, ...]], np.ndarray] = {}

    def __len__(self) -> int:
        return self.offsets[-1]

    @property
    def identity(self) -> str:
        from mtlfw.data.gt_database import dataset_identity

        return "mix:" + "|".join(f"{n}={dataset_identity(ds)}" for n, ds in self.parts) + f":{list(self.classes)}"

    def groups(self) -> list[tuple[str, range]]:
        """(set name, its frames' indices) for every set, in order."""
        return [(n, range(self.offsets[k], self.offsets[k + 1])) for k, (n, _) in enumerate(self.parts)]

    def set_of(self, index: int) -> str:
        return self.parts[bisect.bisect_right(self.offsets, index) - 1][0]

    def _class_map(self, name: str, class_names: tuple[str, ...]) -> np.ndarray:
        key = (name, class_names)
        if key not in self._maps:
            missing = [c for c in class_names if c not in self.classes]
            if missing:
                raise ValueError(f"data=mix: set {name!r} has box classes {missing} that are not among the run's classes "
                                 f"{list(self.classes)} (data.classes); map them onto those with the set's class_map")
            self._maps[key] = np.array([self.classes.index(c) for c in class_names], np.int64)
        return self._maps[key]

    def __getitem__(self, index: int) -> Frame:
        if not 0 <= index < len(self):
            raise IndexError(f"MixedFrames index {index} out of range [0, {len(self)})")
        k = bisect.bisect_right(self.offsets, index) - 1
        name, ds = self.parts[k]
        f = ds[index - self.offsets[k]]
        labels = {n: v for n, v in f.labels.items() if not (n == "sem" and name in self._drop_sem)}
        box_labels = self._class_map(name, tuple(f.class_names))[f.box_labels] if len(f.box_labels) else f.box_labels
        points = f.points
        if self.point_features is not None and points.shape[1] != self.point_features:
            if points.shape[1] > self.point_features:
                raise ValueError(f"data=mix: set {name!r} gives {points.shape[1]} values per point, the mix "
                                 f"{self.point_features} (data.point_features): set it to the most of its sets'")
            points = np.pad(points, ((0, 0), (0, self.point_features - points.shape[1])))
        return replace(f, points=points, box_labels=box_labels, class_names=self.classes, labels=labels,
                       meta={**f.meta, "dataset": name})

    def set_weights(self, weights: dict[str, float]) -> np.ndarray:
        """Per frame, its probability of being drawn so that set s gets weight_s of the draws
        (weights normalised over the sets; a set of 0 frames draws nothing)."""
        w = np.zeros(len(self), np.float64)
        total = sum(float(weights[n]) for n, ds in self.parts if len(ds))
        if total <= 0:
            raise ValueError(f"data=mix: the sets' weights {weights} sum to {total}; at least one must be > 0")
        for (n, r) in self.groups():
            if len(r):
                w[r.start:r.stop] = float(weights[n]) / total / len(r)
        return w
