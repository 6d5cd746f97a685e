"""The head contract and the shared point-wise machinery."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from mtlfw.backbones.base import Features
from mtlfw.data.batch import Batch


class Head(nn.Module):
    """A task: its layers, loss, target encoding, decoding and metrics.

    ``task``: the label key it learns from (``batch.labels[task]``). ``requires``: which
    :class:`Features` field it consumes ("voxel" or "bev"); building a model whose backbone
    does not provide it fails with a clear message.
    """

    task: str = ""
    requires: str = "voxel"

    def forward(self, features: Features) -> Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def has_labels(self, batch: Batch) -> bool:
        """Whether this batch carries this head's labels (a task without them is skipped)."""
        return batch.has(self.task)

    def loss(self, outputs: Tensor, batch: Batch) -> Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def decode(self, outputs: Tensor, batch: Batch) -> Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def metrics(self):  # pragma: no cover - abstract
        raise NotImplementedError

    def update_metrics(self, metrics, outputs: Tensor, batch: Batch) -> None:  # pragma: no cover - abstract
        raise NotImplementedError


def to_points(voxel_values: Tensor, batch: Batch) -> tuple[Tensor, Tensor]:
    """Hand voxel predictions back to points: (values per point, mask of points that have a voxel)."""
    p2v = batch.point2voxel
    has = p2v >= 0
    return voxel_values[p2v.clamp(min=0)], has


class PointHead(Head):
    """A 1x1x1 (linear) layer on the decoder's voxel features; predictions are made per voxel
    and handed to every point of that voxel; losses and metrics are computed per point."""

    out_channels = 1

    def __init__(self, in_channels: int = 16) -> None:
        super().__init__()
        self.in_channels = in_channels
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
