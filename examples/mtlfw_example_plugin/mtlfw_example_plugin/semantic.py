"""A whole new task from outside mtlfw: per-point semantic classes.

Its label ``sem`` is derived from the synthetic world's per-point ``material`` attribute (what
each ray hit); its head is a softmax over the classes on the decoder's voxel features, trained
with cross entropy, scored by mIoU beside the predictor that learns nothing (every point the
most frequent class). Nothing in mtlfw names it.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor
from torchmetrics import Metric
from torchmetrics.classification import MulticlassConfusionMatrix

from mtlfw.data.labels import LabelSpec, register_label
from mtlfw.heads.base import Headline, PointHead, ReportTable, fmt, zero_loss
from mtlfw.registry import HEADS

CLASSES = ("ground", "vehicle", "pedestrian", "building", "vegetation", "pole")
# synthetic materials: ground, curb, building, pole, trunk, crown, vehicle, pedestrian
_FROM_MATERIAL = np.array([0, 0, 3, 5, 4, 4, 1, 2], np.int8)


def semantic_from_material(frame) -> np.ndarray | None:
    """The class of each point from what the ray hit; None where the data set has no material."""
    m = frame.attributes.get("material")
    if m is None:
        return None
    return np.where(m >= 0, _FROM_MATERIAL[np.clip(m, 0, len(_FROM_MATERIAL) - 1)], -1).astype(np.int8)


register_label(LabelSpec("sem", "int", doc="semantic class: " + ", ".join(CLASSES), derive=semantic_from_material))


class SemanticMetrics(Metric):
    """mIoU, accuracy and per-class IoU from a confusion matrix (torchmetrics), and the mIoU of
    always predicting the most frequent class."""

    full_state_update = False

    def __init__(self, num_classes: int, **kwargs) -> None:
        super().__init__(**kwargs)
        self.confmat = MulticlassConfusionMatrix(num_classes)

    def update(self, preds: Tensor, target: Tensor) -> None:  # type: ignore[override]
        if target.numel():
            self.confmat.update(preds, target)

    def compute(self) -> dict[str, Tensor]:
        cm = self.confmat.compute().double()  # rows: truth, columns: prediction
        tp, truth, pred = cm.diag(), cm.sum(1), cm.sum(0)
        seen = truth > 0
        iou = tp / (truth + pred - tp).clamp(min=1)
        out = {"miou": iou[seen].mean(), "acc": tp.sum() / cm.sum().clamp(min=1),
               "majority_miou": truth.max() / cm.sum().clamp(min=1) / seen.sum().clamp(min=1)}
        out.update({f"iou/{c}": iou[i] for i, c in enumerate(CLASSES[: cm.shape[0]])})
        return {k: v.float() for k, v in out.items()}

    def reset(self) -> None:
        super().reset()
        self.confmat.reset()


@HEADS.register("sem")
class SemanticHead(PointHead):
    task = "sem"
    out_channels = len(CLASSES)
    primary = "miou"
    headline = (Headline("miou", "mIoU", baseline="majority_miou"), Headline("acc", "accuracy"))

    def loss(self, outputs: Tensor, batch) -> dict[str, Tensor]:
        logits, y, _ = self.targets(outputs, batch)
        if y.numel() == 0:
            return {"ce": zero_loss(outputs)}
        return {"ce": F.cross_entropy(logits, y)}

    def decode(self, outputs: Tensor, batch) -> Tensor:
        """Class per point; -1 for points without a voxel."""
        cls, has = self.point_outputs(outputs.argmax(dim=1), batch)
        return torch.where(has, cls, torch.full_like(cls, -1))

    def metrics(self, exact: bool = False) -> SemanticMetrics:
        return SemanticMetrics(len(CLASSES))

    def update_metrics(self, metrics: SemanticMetrics, outputs: Tensor, batch) -> None:
        logits, y, _ = self.targets(outputs, batch)
        metrics.update(logits.detach().argmax(dim=1), y)

    def report(self, metrics, name: str) -> list[ReportTable]:
        header = ["", "mIoU", *CLASSES]
        return [ReportTable(f"Semantic classes ({name}), IoU %", header,
                            [["predicted", fmt(metrics.get("miou"), 100), *(fmt(metrics.get(f"iou/{c}"), 100) for c in CLASSES)],
                             ["most frequent class", fmt(metrics.get("majority_miou"), 100), *[""] * len(CLASSES)]])]

