"""The head contract: a head is its whole task, and the shared point-wise machinery.

A head declares which features it consumes (``requires``), the label it learns from
(``task``), and everything its task reports: its losses as named parts, its metrics, its
primary score for ``val/score``, the rows it adds to the training metrics table
(``headline``), its tables in the evaluate report (``report``) and what the predict command
writes for it (``export``). The apps name no task: what a task reports, its head says.
"""

from __future__ import annotations

import math
from abc import ABCMeta, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from mtlfw.backbones.base import BackboneSpec, Features
from mtlfw.data.batch import Batch
from mtlfw.viz import BoxLayer, PointLayer, point_layer

#: the initial bias of a focal-loss classifier's logits (CenterPoint's ``init_bias``): about
#: -log((1 - p) / p) for a prior p = 0.1 that a cell or point is positive, so that the first steps'
#: loss is not swamped by the many negatives
FOCAL_PRIOR_BIAS = -2.19


@dataclass(frozen=True)
class Headline:
    """One row a head adds to the metrics table: metric ``key`` (a key of its metrics'
    ``compute()``), shown as ``label`` times ``scale``, beside the ``baseline`` key's value (a
    predictor that learns nothing) when there is one; ``higher``: whether higher is better (the
    studies rank networks by it)."""

    key: str
    label: str | None = None
    scale: float = 1.0
    baseline: str | None = None
    higher: bool = True


@dataclass
class ReportTable:
    """A table of the evaluate report; tables of several heads with the same title and header
    are merged into one (e.g. the segmentation table of FG, DA and GC)."""

    title: str
    header: list[str]
    rows: list[list[str]]


@dataclass
class Export:
    """What the predict command writes for one head and one frame: ``arrays`` into the frame's
    ``.npz``, ``record`` (JSON-able) into its ``.json`` under the task's name, and picture
    layers: point colours (a panel each) and boxes (drawn on every panel)."""

    arrays: dict[str, np.ndarray] = field(default_factory=dict)
    record: Any = None
    points: list[PointLayer] = field(default_factory=list)
    boxes: list[BoxLayer] = field(default_factory=list)


def feat_channels(feat) -> int:
    """The channels of a declared feature, or the reason the backbone could not say."""
    if feat.channels is None:
        raise ValueError(feat.why or "the backbone does not know the channels of this feature")
    return feat.channels


def fmt(v: float | None, scale: float = 1.0, digits: int = 2) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v * scale:.{digits}f}"


class Head(nn.Module, metaclass=ABCMeta):
    """A task: its layers, loss, target encoding, decoding, metrics and reports.

    ``task``: the label key it learns from (``batch.labels[task]``); ``extra_labels``: labels it
    also reads when a frame has them. ``requires``: the :class:`Features` field it consumes
    ("voxel" or "bev"), its ``in_channels``; a head whose config makes it read more declares
    them in :meth:`required_features`. Building a model whose backbone does not declare one
    fails naming both. ``primary``: the metric its :meth:`primary_score` reads.

    A subclass must write (abstract): :meth:`forward`, :meth:`loss`, :meth:`decode`,
    :meth:`metrics` and :meth:`update_metrics`, and set ``task`` and ``primary``. Optional
    hooks, with defaults that fit most tasks: :meth:`total_loss` (the parts' sum),
    :meth:`primary_score`, ``headline`` and :meth:`table_rows` (the metrics table),
    :meth:`columns` (a study's table), :meth:`report` (the evaluate report), :meth:`export`
    (what predict writes), :meth:`required_features`, :meth:`label_names`, :meth:`has_labels`.
    """

    task: str = ""
    extra_labels: tuple[str, ...] = ()
    requires: str = "voxel"
    primary: str = ""
    headline: tuple[Headline, ...] = ()

    @classmethod
    def required_features(cls, **cfg: Any) -> tuple[str, ...]:
        """Every :class:`Features` field the head built from ``cfg`` reads: ``requires`` first."""
        return (cls.requires,)

    @classmethod
    def from_spec(cls, spec: BackboneSpec, **cfg: Any) -> Head:
        """Build from the backbone's declared outputs: ``in_channels`` from the required feature."""
        for kind in cls.required_features(**cfg):  # checked by the model with both names first; a direct call gets this
            if spec.get(kind) is None:
                raise ValueError(f"{cls.__name__} needs {kind!r} features; the backbone provides {list(spec.provides)}")
        if "in_channels" not in cfg:
            cfg["in_channels"] = feat_channels(spec.get(cls.requires))
        return cls(**cfg)

    def label_names(self) -> tuple[str, ...]:
        """Every label this head reads: the data pipeline derives those a data set lacks."""
        return tuple(dict.fromkeys(((self.task,) if self.task else ()) + tuple(self.extra_labels)))

    def has_labels(self, batch: Batch) -> bool:
        """Whether this batch carries this head's labels (a task without them is skipped)."""
        return batch.has(self.task)

    @abstractmethod
    def forward(self, features: Features) -> Any:
        """The head's raw outputs from the backbone's features (what :meth:`loss` and
        :meth:`decode` read)."""

    @abstractmethod
    def loss(self, outputs: Any, batch: Batch) -> dict[str, Tensor]:
        """The task's loss as named parts (logged as ``train/loss_<task>_<part>``); a batch
        with nothing to learn from gives :func:`zero_loss` parts, connected to the graph."""

    def total_loss(self, parts: Mapping[str, Tensor]) -> Tensor:
        """The task's loss from its parts: their sum, unless the head weighs them."""
        return sum(parts.values())  # type: ignore[return-value]

    @abstractmethod
    def decode(self, outputs: Any, batch: Batch) -> Any:
        """Predictions from the raw outputs: per point (aligned with ``batch.points``) or per
        frame (e.g. a list of box dicts)."""

    @abstractmethod
    def metrics(self, exact: bool = False):
        """A fresh torchmetrics ``Metric`` (or collection) whose ``compute()`` gives a dict of
        named values; ``exact``: exact AP (every score kept) for evaluation."""

    @abstractmethod
    def update_metrics(self, metrics, outputs: Any, batch: Batch) -> None:
        """Feed one batch's outputs and labels to ``metrics`` (the object :meth:`metrics` built)."""

    def primary_score(self, metrics: Mapping[str, float]) -> float:
        """The task's headline on a 0..1 scale, higher is better (for ``val/score``): the
        ``primary`` metric itself; NaN (nothing to score yet) counts as 0."""
        if self.primary not in metrics:
            raise KeyError(f"head {type(self).__name__} (task {self.task!r}): primary metric {self.primary!r} is not among "
                           f"its metrics {sorted(metrics)}; set `primary` or override primary_score")
        v = float(metrics[self.primary])
        return 0.0 if math.isnan(v) else v

    def table_rows(self, metrics: Mapping[str, float]) -> list[tuple[str, str, str]]:
        """(metric, value, baseline) rows for the training metrics table, from ``headline``."""
        rows = []
        for h in self.headline:
            if h.key not in metrics:
                continue
            base = fmt(metrics.get(h.baseline), h.scale, 4) if h.baseline else ""
            rows.append((h.label or h.key, fmt(metrics[h.key], h.scale, 4), base))
        return rows

    def columns(self, metrics: Mapping[str, float]) -> list[Headline]:
        """The columns of this task's table in a study's report (one row per network): the
        headline, unless the head reports more (by range, by class). The first is the one a
        study ranks networks by."""
        return [h for h in self.headline if h.key in metrics]

    def report(self, metrics: Mapping[str, float], name: str) -> list[ReportTable]:
        """The evaluate report's tables for this task (``name``: its key in the model)."""
        rows = [[m, v, b] for m, v, b in self.table_rows(metrics)]
        return [ReportTable(f"{name.upper()}", ["metric", "value", "learns-nothing baseline"], rows)] if rows else []

    def export(self, prediction: Any, batch: Batch, i: int, name: str) -> Export:
        """What predict writes for frame ``i`` of ``batch`` (``prediction``: this head's
        :meth:`decode` output for the batch): per-point predictions and a picture panel."""
        sel = batch.frame_points(i)
        v = prediction[sel].cpu().numpy()
        return Export(arrays={f"pred_{name}": v}, points=[point_layer(f"{name.upper()} predicted", v)])


def zero_loss(outputs: Tensor) -> Tensor:
    """A loss of 0 that still depends on ``outputs`` (their sum times 0), for a batch with
    nothing to learn from: backward then reaches every parameter with a zero gradient, as DDP
    needs (a bare constant would leave them out of the graph)."""
    return outputs.sum() * 0.0


def to_points(voxel_values: Tensor, batch: Batch) -> tuple[Tensor, Tensor]:
    """Hand voxel predictions back to points: (values per point, mask of points that have a voxel)."""
    p2v = batch.point2voxel
    has = p2v >= 0
    if voxel_values.shape[0] == 0:  # no point of the batch in range (or all NaN): nothing to hand back
        return voxel_values.new_zeros((p2v.shape[0], *voxel_values.shape[1:])), has
    # index_select, not voxel_values[idx]: many points share a voxel, and the backward of
    # advanced indexing accumulates with float atomics on the CPU (not reproducible)
    return voxel_values.index_select(0, p2v.clamp(min=0)), has


class PointHead(Head):
    """A 1x1x1 (linear) layer on the decoder's voxel features (the paper's heads), or with
    ``hidden`` > 0 a small MLP (linear, BN, ReLU, linear); predictions are made per voxel and
    handed to every point of that voxel; losses and metrics are computed per point."""

    out_channels = 1

    def __init__(self, in_channels: int = 16, hidden: int = 0, out_channels: int | None = None) -> None:
        super().__init__()
        self.in_channels = in_channels
        if out_channels is not None:
            self.out_channels = int(out_channels)
        if hidden > 0:
            self.fc = nn.Sequential(nn.Linear(in_channels, hidden, bias=False), nn.BatchNorm1d(hidden, eps=1e-3),
                                    nn.ReLU(), nn.Linear(hidden, self.out_channels))
        else:
            self.fc = nn.Linear(in_channels, self.out_channels)

    def forward(self, features: Features) -> Tensor:
        return self.fc(features.voxel.features)

    def point_outputs(self, outputs: Tensor, batch: Batch) -> tuple[Tensor, Tensor]:
        return to_points(outputs, batch)

    def targets(self, outputs: Tensor, batch: Batch) -> tuple[Tensor, Tensor, Tensor]:
        """(predictions, labels, mask) over the points that have a voxel and a known label
        (integer labels >= 0, float labels finite in every component)."""
        pred, has = self.point_outputs(outputs if self.out_channels > 1 else outputs[:, 0], batch)
        y = batch.labels[self.task]
        known = torch.isfinite(y) if y.is_floating_point() else y >= 0
        if known.ndim > 1:
            known = known.all(dim=1)
        valid = has & known
        return pred[valid], y[valid], valid


def sigmoid_focal_loss(logits: Tensor, targets: Tensor, alpha: float = 0.25, gamma: float = 2.0) -> Tensor:
    """Element-wise sigmoid focal loss (Lin et al.), summed by the caller."""
    p = torch.sigmoid(logits)
    ce = nn.functional.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    p_t = p * targets + (1 - p) * (1 - targets)
    loss = ce * (1 - p_t) ** gamma
    if alpha >= 0:
        loss = (alpha * targets + (1 - alpha) * (1 - targets)) * loss
    return loss
