"""Point-wise metrics of the LidarMTL paper, as torchmetrics Metrics (DDP-safe states)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor
from torchmetrics import Metric
from torchmetrics.classification import BinaryAccuracy, BinaryAveragePrecision, BinaryJaccardIndex

RANGE_BINS: tuple[tuple[float, float], ...] = ((0.0, 30.0), (30.0, 50.0), (50.0, 70.0))


def bin_name(lo: float, hi: float) -> str:
    return f"{lo:g}-{hi:g}m"


class BinarySegmentationMetrics(Metric):
    """AP, IoU = TP / (TP + FP + FN) and accuracy at 0.5, per point; labels < 0 are ignored.

    ``thresholds=None`` keeps every score (exact AP, list state); an int bins the scores
    (fixed-size state, for large evaluation sets).
    """

    full_state_update = False

    def __init__(self, thresholds: int | None = None, **kwargs) -> None:
        super().__init__(**kwargs)
        self.ap = BinaryAveragePrecision(thresholds=thresholds)
        self.iou = BinaryJaccardIndex()
        self.acc = BinaryAccuracy()

    def update(self, probs: Tensor, labels: Tensor) -> None:  # type: ignore[override]
        keep = (labels >= 0) & torch.isfinite(probs)
        p, y = probs[keep].float(), labels[keep].long()
        if y.numel():
            self.ap.update(p, y)
            self.iou.update(p, y)
            self.acc.update(p, y)

    def compute(self) -> dict[str, Tensor]:
        return {"ap": self.ap.compute(), "iou": self.iou.compute(), "acc": self.acc.compute()}

    def reset(self) -> None:
        super().reset()
        for m in (self.ap, self.iou, self.acc):
            m.reset()


class BinnedErrors(Metric):
    """RMSE and MAE overall and per range bin, times ``scale`` (100: metres -> cm, or box
    fractions -> the paper's x100). Sum states, so DDP reduction is exact."""

    full_state_update = False

    def __init__(self, scale: float = 100.0, bins: Sequence[tuple[float, float]] = RANGE_BINS, **kwargs) -> None:
        super().__init__(**kwargs)
        self.scale = scale
        self.bins = tuple(tuple(b) for b in bins)
        k = len(self.bins) + 1
        self.add_state("sq", default=torch.zeros(k, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("ab", default=torch.zeros(k, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("n", default=torch.zeros(k, dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, pred: Tensor, target: Tensor, ranges: Tensor) -> None:  # type: ignore[override]
        """pred/target (N,) or (N, D) (errors summed over D as separate samples); ranges (N,) metres."""
        err = (pred.double() - target.double()).reshape(pred.shape[0], -1)
        ok = torch.isfinite(err).all(dim=1)
        err, r = err[ok], ranges[ok].double()
        d = err.shape[1]
        masks = [torch.ones_like(r, dtype=torch.bool)] + [(r >= lo) & (r < hi) for lo, hi in self.bins]
        for i, m in enumerate(masks):
            e = err[m]
            self.sq[i] += (e * e).sum()
            self.ab[i] += e.abs().sum()
            self.n[i] += e.shape[0] * d

    def compute(self) -> dict[str, Tensor]:
        out = {}
        names = ["all"] + [bin_name(*b) for b in self.bins]
        for i, name in enumerate(names):
            n = self.n[i]
            out[f"rmse_{name}"] = torch.sqrt(self.sq[i] / n) * self.scale if n > 0 else torch.tensor(float("nan"))
            out[f"mae_{name}"] = self.ab[i] / n * self.scale if n > 0 else torch.tensor(float("nan"))
        return out


class GroundHeightMetrics(Metric):
    """GH in cm: RMSE/MAE over all points and over foreground points, overall and by range,
    for the prediction and for the ground-plane baseline (the plane z = 0 of the ego frame,
    i.e. the ground plane given by the ego pose), as the paper reports."""

    full_state_update = False

    def __init__(self, bins: Sequence[tuple[float, float]] = RANGE_BINS, **kwargs) -> None:
        super().__init__(**kwargs)
        self.pred_all = BinnedErrors(100.0, bins)
        self.pred_fg = BinnedErrors(100.0, bins)
        self.plane_all = BinnedErrors(100.0, bins)
        self.plane_fg = BinnedErrors(100.0, bins)

    def update(self, pred: Tensor, target: Tensor, ranges: Tensor, fg: Tensor | None = None) -> None:  # type: ignore[override]
        plane = torch.zeros_like(target)
        self.pred_all.update(pred, target, ranges)
        self.plane_all.update(plane, target, ranges)
        if fg is not None:
            m = fg == 1
            self.pred_fg.update(pred[m], target[m], ranges[m])
            self.plane_fg.update(plane[m], target[m], ranges[m])

    def compute(self) -> dict[str, Tensor]:
        out = {}
        for prefix, m in (("", self.pred_all), ("fg_", self.pred_fg), ("plane_", self.plane_all), ("plane_fg_", self.plane_fg)):
            out.update({f"{prefix}{k}": v for k, v in m.compute().items()})
        out["rmse"] = out["rmse_all"] / 100.0  # metres, the training-time headline
        return out

    def reset(self) -> None:
        super().reset()
        for m in (self.pred_all, self.pred_fg, self.plane_all, self.plane_fg):
            m.reset()


class PartLocationMetrics(Metric):
    """IP: RMSE/MAE of the [0, 1]^3 part locations x100 over foreground points, overall and by range."""

    full_state_update = False

    def __init__(self, bins: Sequence[tuple[float, float]] = RANGE_BINS, **kwargs) -> None:
        super().__init__(**kwargs)
        self.err = BinnedErrors(100.0, bins)

    def update(self, pred: Tensor, target: Tensor, ranges: Tensor) -> None:  # type: ignore[override]
        self.err.update(pred, target, ranges)

    def compute(self) -> dict[str, Tensor]:
        out = self.err.compute()
        out["rmse"] = out["rmse_all"] / 100.0
        return out

    def reset(self) -> None:
        super().reset()
        self.err.reset()
