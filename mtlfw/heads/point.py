"""The five point-wise heads of LidarMTL: FG, IP, DA, GC, GH."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mtlfw.backbones.base import Features
from mtlfw.data.batch import Batch
from mtlfw.heads.base import PointHead, sigmoid_focal_loss
from mtlfw.metrics import BinarySegmentationMetrics, GroundHeightMetrics, PartLocationMetrics
from mtlfw.registry import HEADS


def _ranges(batch: Batch) -> Tensor:
    return torch.linalg.norm(batch.points[:, :2], dim=1)


class BinaryPointHead(PointHead):
    """Binary segmentation per point; labels in {0, 1}, -1 = ignore."""

    def _targets(self, outputs: Tensor, batch: Batch):
        logits, y, _ = self.targets(outputs, batch)
        return logits, y.float()

    def decode(self, outputs: Tensor, batch: Batch) -> Tensor:
        """Probability per point; NaN for points without a voxel."""
        prob, has = self.point_outputs(torch.sigmoid(outputs[:, 0]), batch)
        return torch.where(has, prob, torch.full_like(prob, float("nan")))

    def metrics(self, exact: bool = False) -> BinarySegmentationMetrics:
        """AP / IoU / accuracy per point; AP from 1001 score bins unless ``exact``."""
        return BinarySegmentationMetrics(thresholds=None if exact else 1001)

    def update_metrics(self, metrics: BinarySegmentationMetrics, outputs: Tensor, batch: Batch) -> None:
        logits, y = self._targets(outputs, batch)
        if y.numel():
            metrics.update(torch.sigmoid(logits.detach()), y.long())


@HEADS.register("fg")
class ForegroundHead(BinaryPointHead):
    """Foreground (inside an object box); sigmoid focal loss (alpha 0.25, gamma 2) normalised
    by the number of foreground points."""

    task = "fg"

    def __init__(self, in_channels: int = 16, alpha: float = 0.25, gamma: float = 2.0) -> None:
        super().__init__(in_channels)
        self.alpha, self.gamma = alpha, gamma
        # start from a low foreground prior, as for focal-loss detectors
        torch.nn.init.constant_(self.fc.bias, -2.19)

    def loss(self, outputs: Tensor, batch: Batch) -> Tensor:
        logits, y = self._targets(outputs, batch)
        return sigmoid_focal_loss(logits, y, self.alpha, self.gamma).sum() / y.sum().clamp(min=1.0)


class _BCEPointHead(BinaryPointHead):
    def loss(self, outputs: Tensor, batch: Batch) -> Tensor:
        logits, y = self._targets(outputs, batch)
        if y.numel() == 0:
            return outputs.sum() * 0.0
        return F.binary_cross_entropy_with_logits(logits, y)


@HEADS.register("da")
class DrivableAreaHead(_BCEPointHead):
    """Drivable area per point (on the drivable surface and not an object); BCE."""

    task = "da"


@HEADS.register("gc")
class GroundHead(_BCEPointHead):
    """Ground classification per point; BCE."""

    task = "gc"


@HEADS.register("ip")
class PartLocationHead(PointHead):
    """Intra-object part location: three sigmoid outputs in [0, 1]^3 (position in the object's
    box), trained with BCE on foreground points only."""

    task = "ip"
    out_channels = 3

    def loss(self, outputs: Tensor, batch: Batch) -> Tensor:
        logits, y, _ = self.targets(outputs, batch)
        if y.numel() == 0:
            return outputs.sum() * 0.0
        return F.binary_cross_entropy_with_logits(logits, y)

    def decode(self, outputs: Tensor, batch: Batch) -> Tensor:
        v, has = self.point_outputs(torch.sigmoid(outputs), batch)
        return torch.where(has[:, None], v, torch.full_like(v, float("nan")))

    def metrics(self, exact: bool = False) -> PartLocationMetrics:
        return PartLocationMetrics()

    def update_metrics(self, metrics: PartLocationMetrics, outputs: Tensor, batch: Batch) -> None:
        logits, y, valid = self.targets(outputs, batch)
        if y.numel():
            metrics.update(torch.sigmoid(logits.detach()), y, _ranges(batch)[valid])


@HEADS.register("gh")
class GroundHeightHead(PointHead):
    """Ground height regression per point (metres, ego frame); L1 loss; NaN = ignore.

    The 1x1x1 layer sees the decoder features and, with ``use_height`` (default), the voxel's
    mean point height z: for ground returns the answer is z itself, which the deep features
    alone carry only after long training. The layer starts at zero, i.e. at the ego's ground
    plane (z = 0), and learns the terrain from there instead of from a random offset."""

    task = "gh"

    def __init__(self, in_channels: int = 16, use_height: bool = True) -> None:
        self.use_height = use_height
        super().__init__(in_channels)
        if use_height:
            self.fc = nn.Linear(in_channels + 1, 1)
        torch.nn.init.zeros_(self.fc.weight)
        torch.nn.init.zeros_(self.fc.bias)

    def forward(self, features: Features) -> Tensor:
        f = features.voxel.features
        if self.use_height:
            if features.inputs is None:
                raise ValueError("gh head with use_height=True needs Features.inputs (the voxel tensor) from the backbone")
            f = torch.cat([f, features.inputs.features[:, 2:3]], dim=1)
        return self.fc(f)

    def loss(self, outputs: Tensor, batch: Batch) -> Tensor:
        pred, y, _ = self.targets(outputs, batch)
        if y.numel() == 0:
            return outputs.sum() * 0.0
        return F.l1_loss(pred, y)

    def decode(self, outputs: Tensor, batch: Batch) -> Tensor:
        v, has = self.point_outputs(outputs[:, 0], batch)
        return torch.where(has, v, torch.full_like(v, float("nan")))

    def metrics(self, exact: bool = False) -> GroundHeightMetrics:
        return GroundHeightMetrics()

    def update_metrics(self, metrics: GroundHeightMetrics, outputs: Tensor, batch: Batch) -> None:
        pred, y, valid = self.targets(outputs, batch)
        if y.numel():
            fg = batch.labels["fg"][valid] if "fg" in batch.labels else None
            metrics.update(pred.detach(), y, _ranges(batch)[valid], fg)
