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


def bin_names(bins: Sequence[tuple[float, float]] = RANGE_BINS) -> list[str]:
    """"all" and each range bin's name, as the binned metrics key them."""
    return ["all"] + [bin_name(*b) for b in bins]


class BinarySegmentationMetrics(Metric):
    """AP, IoU = TP / (TP + FP + FN) and accuracy at 0.5, per point; labels < 0 are ignored.
    ``positive_rate``: the share of positive points, which is the AP of a predictor that
    gives every point the same score (one that learns nothing).

    ``thresholds=None`` keeps every score (exact AP, list state); an int bins the scores
    (fixed-size state, for large evaluation sets).
    """

    full_state_update = False

    def __init__(self, thresholds: int | None = None, **kwargs) -> None:
        super().__init__(**kwargs)
        self.ap = BinaryAveragePrecision(thresholds=thresholds)
        self.iou = BinaryJaccardIndex()
        self.acc = BinaryAccuracy()
        self.add_state("positives", default=torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("labelled", default=torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, probs: Tensor, labels: Tensor) -> None:  # type: ignore[override]
        keep = (labels >= 0) & torch.isfinite(probs)
        p, y = probs[keep].float(), labels[keep].long()
        if y.numel():
            self.ap.update(p, y)
            self.iou.update(p, y)
            self.acc.update(p, y)
            self.positives += (y == 1).sum()
            self.labelled += y.numel()

    def compute(self) -> dict[str, Tensor]:
        rate = self.positives / self.labelled if self.labelled > 0 else torch.tensor(float("nan"))
        return {"ap": self.ap.compute(), "iou": self.iou.compute(), "acc": self.acc.compute(), "positive_rate": rate.float()}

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
        """pred/target (N,) or (N, D) (errors summed over D as separate samples); ranges (N,) metres.
        N = 0 (a frame without objects, for a foreground subset) adds nothing."""
        if pred.shape[0] == 0:
            return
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
        for i, name in enumerate(bin_names(self.bins)):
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
    """IP: RMSE/MAE of the [0, 1]^3 part locations x100 over foreground points, overall and by
    range; beside them two predictors that learn nothing: the constant 0.5 (``const_``) and the
    per-axis mean of the labels seen (``mean_``: its RMSE is the labels' standard deviation;
    its MAE is not defined without a second pass, so only the RMSE is given)."""

    full_state_update = False

    def __init__(self, bins: Sequence[tuple[float, float]] = RANGE_BINS, **kwargs) -> None:
        super().__init__(**kwargs)
        self.bins = tuple(tuple(b) for b in bins)
        self.err = BinnedErrors(100.0, bins)
        self.const = BinnedErrors(100.0, bins)
        k = len(self.bins) + 1
        self.add_state("y_sum", default=torch.zeros(k, 3, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("y_sq", default=torch.zeros(k, 3, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("y_n", default=torch.zeros(k, dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, pred: Tensor, target: Tensor, ranges: Tensor) -> None:  # type: ignore[override]
        if target.shape[0] == 0:  # a frame without objects
            return
        self.err.update(pred, target, ranges)
        self.const.update(torch.full_like(target, 0.5), target, ranges)
        y = target.double().reshape(target.shape[0], -1)
        ok = torch.isfinite(y).all(dim=1)
        y, r = y[ok], ranges[ok].double()
        masks = [torch.ones_like(r, dtype=torch.bool)] + [(r >= lo) & (r < hi) for lo, hi in self.bins]
        for i, m in enumerate(masks):
            self.y_sum[i] += y[m].sum(dim=0)
            self.y_sq[i] += (y[m] * y[m]).sum(dim=0)
            self.y_n[i] += m.sum()

    def compute(self) -> dict[str, Tensor]:
        out = self.err.compute()
        out.update({f"const_{k}": v for k, v in self.const.compute().items()})
        for i, name in enumerate(bin_names(self.bins)):
            n = self.y_n[i]
            if n > 0:
                var = (self.y_sq[i] - self.y_sum[i] ** 2 / n).clamp(min=0).sum() / (3 * n)
                out[f"mean_rmse_{name}"] = torch.sqrt(var) * 100.0
            else:
                out[f"mean_rmse_{name}"] = torch.tensor(float("nan"))
        out["rmse"] = out["rmse_all"] / 100.0
        return out

    def reset(self) -> None:
        super().reset()
        self.err.reset()
        self.const.reset()
