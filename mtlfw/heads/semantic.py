"""Per-point semantic classes (``+task=sem``): a softmax over the data set's classes on the
decoder's voxel features, trained with cross entropy, scored by mIoU and per-class IoU beside
the predictor that learns nothing (every point the most frequent class)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor
from torchmetrics import Metric
from torchmetrics.classification import MulticlassConfusionMatrix

from mtlfw.data.batch import Batch
from mtlfw.heads.base import Export, Headline, PointHead, ReportTable, fmt, zero_loss
from mtlfw.registry import HEADS
from mtlfw.viz import point_layer


class SemanticMetrics(Metric):
    """mIoU, accuracy and per-class IoU (``iou/<class>``) from a confusion matrix (torchmetrics),
    and ``majority_miou``: the mIoU of calling every point the most frequent class. The mean is
    over the classes that occur in the labels (a class never seen has no IoU: NaN)."""

    full_state_update = False

    def __init__(self, classes: Sequence[str], **kwargs) -> None:
        super().__init__(**kwargs)
        self.classes = tuple(classes)
        self.confmat = MulticlassConfusionMatrix(len(self.classes))

    def update(self, preds: Tensor, target: Tensor) -> None:  # type: ignore[override]
        if target.numel():
            self.confmat.update(preds, target)

    def compute(self) -> dict[str, Tensor]:
        cm = self.confmat.compute().double()  # rows: truth, columns: prediction
        total = cm.sum()
        if total == 0:
            raise ValueError("no labelled point seen")
        tp, truth, pred = cm.diag(), cm.sum(1), cm.sum(0)
        seen = truth > 0
        iou = torch.where(seen, tp / (truth + pred - tp).clamp(min=1), torch.full_like(tp, float("nan")))
        out = {"miou": iou[seen].mean(), "acc": tp.sum() / total,
               # the most frequent class's IoU is its share of the points; every other class's is 0
               "majority_miou": truth.max() / total / seen.sum()}
        out.update({f"iou/{c}": iou[i] for i, c in enumerate(self.classes)})
        return {k: v.float() for k, v in out.items()}

    def reset(self) -> None:
        super().reset()
        self.confmat.reset()


@HEADS.register("sem")
class SemanticHead(PointHead):
    """Semantic class per point over ``classes`` (the data set's list: ``data.sem_classes``)."""

    task = "sem"
    primary = "miou"
    headline = (Headline("miou", "mIoU", baseline="majority_miou"), Headline("acc", "accuracy"))

    def __init__(self, in_channels: int = 16, classes: Sequence[str] | None = None, hidden: int = 0) -> None:
        if not classes:
            raise ValueError(f"head {self.task!r}: no class list (classes); this data set gives no semantic classes "
                             "(data.sem_classes is null: synthetic, semantickitti and nuscenes (lidarseg) have them)")
        self.classes = tuple(str(c) for c in classes)
        super().__init__(in_channels, hidden, out_channels=len(self.classes))

    def loss(self, outputs: Tensor, batch: Batch) -> dict[str, Tensor]:
        logits, y, _ = self.targets(outputs, batch)
        if y.numel() == 0:
            return {"ce": zero_loss(outputs)}
        if int(y.max()) >= len(self.classes):
            raise ValueError(f"head {self.task!r}: a label {int(y.max())} is outside the {len(self.classes)} classes "
                             f"{list(self.classes)} (does data.sem_classes belong to this data set?)")
        return {"ce": F.cross_entropy(logits, y)}

    def decode(self, outputs: Tensor, batch: Batch) -> Tensor:
        """Class per point; -1 for points without a voxel."""
        cls, has = self.point_outputs(outputs.argmax(dim=1), batch)
        return torch.where(has, cls, torch.full_like(cls, -1))

    def metrics(self, exact: bool = False) -> SemanticMetrics:
        return SemanticMetrics(self.classes)

    def update_metrics(self, metrics: SemanticMetrics, outputs: Tensor, batch: Batch) -> None:
        logits, y, _ = self.targets(outputs, batch)
        metrics.update(logits.detach().argmax(dim=1), y)

    def columns(self, metrics) -> list[Headline]:
        return [*super().columns(metrics), *(Headline(f"iou/{c}", f"IoU {c}") for c in self.classes
                                             if f"iou/{c}" in metrics)]

    def report(self, metrics, name: str) -> list[ReportTable]:
        rows = [[c, fmt(metrics.get(f"iou/{c}"), 100)] for c in self.classes]
        return [ReportTable(f"Semantic classes ({name.upper()}), IoU %", ["class", "IoU %"],
                            [["mIoU", fmt(metrics.get("miou"), 100)], *rows,
                             ["accuracy", fmt(metrics.get("acc"), 100)],
                             ["most frequent class: mIoU", fmt(metrics.get("majority_miou"), 100)]])]

    def export(self, prediction: Tensor, batch: Batch, i: int, name: str) -> Export:
        sel = batch.frame_points(i)
        v = prediction[sel].cpu().numpy()
        return Export(arrays={f"pred_{name}": v}, record={"classes": list(self.classes)},
                      points=[point_layer(f"{name.upper()} predicted", v)])
