"""3D object detection AP (BEV and 3D) by class and range, KITTI-style interpolation."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import torch
from torch import Tensor
from torchmetrics import Metric

from mtlfw.geometry.iou import box_iou_3d, box_iou_bev
from mtlfw.metrics.point import RANGE_BINS, bin_name

DEFAULT_IOU = {"VEHICLE": 0.7, "PEDESTRIAN": 0.5, "CYCLIST": 0.5}
#: the second, looser IoU threshold per class (KITTI's "moderate" overlap for easy comparison)
LOOSE_IOU = {"VEHICLE": 0.5, "PEDESTRIAN": 0.25, "CYCLIST": 0.25}
#: KITTI's difficulty levels; a box of level d counts at d and every harder level
DIFFICULTIES = ("easy", "moderate", "hard")
NO_DIFFICULTY = -2  # a box from a data set without difficulty levels (KITTI's own "none of them" is -1)


def interpolated_ap(scores: Tensor, tp: Tensor, num_gt: int, recall_points: int = 40,
                    similarity: Tensor | None = None) -> float:
    """AP from scored detections (tp: 1 true, 0 false positive) against ``num_gt`` objects.

    KITTI interpolation: the mean over recall levels r of the maximum precision at recall >= r;
    R40 uses r = 1/40, 2/40, ..., 1, R11 uses r = 0, 0.1, ..., 1. Detections with equal
    scores are taken together (a tie cannot be ordered in favour of the true positive).
    With ``similarity`` (per detection, in [0, 1]; 0 for false positives) the precision counts
    each true positive by its similarity instead of 1: KITTI's average orientation similarity
    (AOS) with the heading similarity (1 + cos dyaw) / 2.
    """
    if num_gt == 0:
        return float("nan")
    if scores.numel() == 0:
        return 0.0
    order = torch.argsort(scores, descending=True, stable=True)
    s, t = scores[order].double(), tp[order].double()
    ctp, cfp = torch.cumsum(t, 0), torch.cumsum(1 - t, 0)
    csim = ctp if similarity is None else torch.cumsum(similarity[order].double(), 0)
    last = torch.ones_like(s, dtype=torch.bool)  # evaluate only after the last of each tie group
    last[:-1] = s[1:] != s[:-1]
    ctp, cfp, csim = ctp[last], cfp[last], csim[last]
    recall = ctp / num_gt
    precision = csim / (ctp + cfp)
    # max precision at recall >= r: a suffix maximum
    pmax = torch.flip(torch.cummax(torch.flip(precision, [0]), 0).values, [0])
    levels = (torch.arange(1, recall_points + 1, dtype=torch.float64) / recall_points if recall_points == 40
              else torch.linspace(0, 1, recall_points, dtype=torch.float64))
    idx = torch.searchsorted(recall, levels - 1e-12)
    vals = torch.where(idx < recall.numel(), pmax[idx.clamp(max=recall.numel() - 1)], torch.zeros_like(levels))
    return float(vals.mean())


def match_frame(pred: Tensor, scores: Tensor, gt: Tensor, iou: Tensor, thr: float,
                pred_in: Tensor, gt_in: Tensor):
    """Greedy matching in decreasing score; returns (scores, tp, pairs) of the detections that
    count, ``pairs`` their (detection index, ground-truth index; -1 for a false positive).

    Each ground truth is matched at most once, to the highest-scored detection with IoU >=
    ``thr``. Counting for one range bin: ground truth outside the bin (``gt_in`` False) is
    ignored — a detection matched to it is neither a true nor a false positive; an unmatched
    detection counts as a false positive only if it lies inside the bin (``pred_in``).
    """
    order = torch.argsort(scores, descending=True, stable=True)
    taken = torch.zeros(gt.shape[0], dtype=torch.bool)
    keep_s, keep_t, pairs = [], [], []
    for i in order.tolist():
        best, best_j = thr, -1
        if gt.shape[0]:
            cand = iou[i].clone()
            cand[taken] = -1
            j = int(torch.argmax(cand))
            if cand[j] >= best:
                best_j = j
        if best_j >= 0:
            taken[best_j] = True
            if gt_in[best_j]:
                keep_s.append(float(scores[i]))
                keep_t.append(1.0)
                pairs.append((i, best_j))
        elif pred_in[i]:
            keep_s.append(float(scores[i]))
            keep_t.append(0.0)
            pairs.append((i, -1))
    return keep_s, keep_t, pairs


class DetectionAP(Metric):
    """AP_BEV and AP_3D per class and range bin, and mAP over classes and ranges.

    update() takes one list entry per frame: predicted boxes (P, 7), scores (P,), labels (P,)
    and ground-truth boxes (G, 7), labels (G,). States are lists with one tensor per frame
    (packed boxes + score + label), so frame borders survive DDP gathering.

    Range of an object or detection: the BEV distance of its centre from the sensor. In a
    range bin, ground truth outside the bin is ignored, and so are detections matched to it;
    unmatched detections outside the bin are ignored too (see :func:`match_frame`).

    Keys: ``ap_{bev,3d}/<class>/<bin>`` and ``map_{bev,3d}`` at the class's ``iou_thresholds``
    (VEHICLE 0.7, PEDESTRIAN 0.5); at the ``loose_iou_thresholds`` (VEHICLE 0.5, PEDESTRIAN
    0.25) the same with the threshold in the key, ``ap_bev@0.5/VEHICLE/0-30m``, and
    ``map_{bev,3d}_loose``. ``loose_iou_thresholds=None`` leaves those out.

    KITTI's table, where ground truth comes with KITTI difficulty levels (0 easy, 1 moderate,
    2 hard, -1 none: ``gt_difficulty`` in :meth:`update`): ``kitti_ap_{bev,3d}/<class>/<level>``
    over the whole range, at the class's IoU threshold (Car 0.7, Pedestrian and Cyclist 0.5),
    R40; at level d the boxes of harder levels (and of none) are ignored as KITTI's evaluation
    ignores them (not missed; a detection matched to one is neither true nor false). KITTI's
    other rule, that detections less than the level's least 2D height are ignored, needs the
    image boxes of the detections and is not applied.

    AP cannot see a box turned by 180 degrees (its IoU is the same), so the heading is scored
    apart, on the BEV matches at the class's IoU threshold: ``aos_bev/<class>/<bin>`` (KITTI's
    average orientation similarity: AP with each true positive counted by (1 + cos dyaw) / 2;
    equal to AP when every heading is right, half of it when they are random), ``maos_bev``
    over classes and bins, and ``heading_acc/<class>``, the share of true positives (over the
    range bins) whose heading is within 90 degrees of the ground truth's.
    """

    full_state_update = False

    def __init__(self, class_names: Sequence[str] = ("VEHICLE", "PEDESTRIAN"), iou_thresholds: Mapping[str, float] | None = None,
                 range_bins: Sequence[tuple[float, float]] = RANGE_BINS, recall_points: int = 40,
                 loose_iou_thresholds: Mapping[str, float] | None = LOOSE_IOU, **kwargs) -> None:
        super().__init__(**kwargs)
        if recall_points not in (40, 11):
            raise ValueError(f"recall_points must be 40 (R40) or 11 (R11), got {recall_points}")
        self.class_names = tuple(class_names)
        thr = dict(DEFAULT_IOU, **(iou_thresholds or {}))
        missing = [c for c in self.class_names if c not in thr]
        if missing:
            raise ValueError(f"DetectionAP: no IoU threshold for class(es) {missing}")
        self.thr = {c: float(thr[c]) for c in self.class_names}
        self.loose_thr = None
        if loose_iou_thresholds is not None:
            missing = [c for c in self.class_names if c not in loose_iou_thresholds]
            if missing:
                raise ValueError(f"DetectionAP: no loose IoU threshold for class(es) {missing}")
            self.loose_thr = {c: float(loose_iou_thresholds[c]) for c in self.class_names}
        self.range_bins = tuple(tuple(b) for b in range_bins)
        self.recall_points = recall_points
        self.add_state("preds", default=[], dist_reduce_fx="cat")
        self.add_state("gts", default=[], dist_reduce_fx="cat")
        self.add_state("frame_sizes", default=[], dist_reduce_fx="cat")
        self.add_state("graded", default=[], dist_reduce_fx="cat")  # per frame: 1 where its boxes have KITTI levels

    def update(self, pred_boxes: Sequence[Tensor], pred_scores: Sequence[Tensor], pred_labels: Sequence[Tensor],  # type: ignore[override]
               gt_boxes: Sequence[Tensor], gt_labels: Sequence[Tensor],
               gt_difficulty: Sequence[Tensor | None] | None = None) -> None:
        """One entry per frame; ``gt_difficulty``: per frame, the KITTI difficulty of each box
        (None: the frame's data set has none)."""
        diffs = list(gt_difficulty) if gt_difficulty is not None else [None] * len(gt_boxes)
        for pb, ps, pl, gb, gl, gd in zip(pred_boxes, pred_scores, pred_labels, gt_boxes, gt_labels, diffs, strict=True):
            if pb.ndim != 2 or pb.shape[1] != 7 or gb.ndim != 2 or gb.shape[1] != 7:
                raise ValueError(f"DetectionAP: boxes must be (N, 7), got {tuple(pb.shape)} and {tuple(gb.shape)}")
            d = gb.new_full((gb.shape[0],), float(NO_DIFFICULTY)) if gd is None else gd.to(gb.device).float()
            self.preds.append(torch.cat([pb.float(), ps.float()[:, None], pl.float()[:, None]], 1).reshape(-1))
            self.gts.append(torch.cat([gb.float(), gl.float()[:, None], d[:, None]], 1).reshape(-1))
            self.frame_sizes.append(torch.tensor([pb.shape[0], gb.shape[0]], device=pb.device))
            self.graded.append(torch.tensor([float(gd is not None)], device=pb.device))

    def _frames(self):
        preds, gts, sizes = self.preds, self.gts, self.frame_sizes
        if isinstance(sizes, Tensor):  # after a DDP gather the lists arrive concatenated
            sizes = sizes.view(-1, 2)
            p_all, g_all = preds, gts
            po = go = 0
            for np_, ng in sizes.tolist():
                yield p_all[po : po + 9 * np_].view(-1, 9), g_all[go : go + 9 * ng].view(-1, 9)
                po += 9 * np_
                go += 9 * ng
        else:
            for p, g in zip(preds, gts):
                yield p.view(-1, 9), g.view(-1, 9)

    def compute(self) -> dict[str, Tensor]:
        frames = [(p.cpu(), g.cpu()) for p, g in self._frames()]
        out: dict[str, Tensor] = {}
        levels = [(self.thr, "", "")] + ([(self.loose_thr, "@{t:g}", "_loose")] if self.loose_thr else [])
        aoss: list[float] = []
        for mode, iou_fn in (("bev", box_iou_bev), ("3d", box_iou_3d)):
            ious = [iou_fn(p[:, :7], g[:, :7]) for p, g in frames]
            for thr, key_fmt, map_suffix in levels:
                aps = []
                heading = mode == "bev" and not map_suffix
                for ci, cname in enumerate(self.class_names):
                    key = f"ap_{mode}{key_fmt.format(t=thr[cname])}/{cname}"
                    right = matched = 0
                    for lo, hi in self.range_bins:
                        all_s, all_t, all_sim, n_gt = [], [], [], 0
                        for (p, g), iou in zip(frames, ious):
                            pm, gm = p[:, 8] == ci, g[:, 7] == ci
                            pp, gg = p[pm], g[gm]
                            pr, gr = torch.linalg.norm(pp[:, :2], dim=1), torch.linalg.norm(gg[:, :2], dim=1)
                            gt_in = (gr >= lo) & (gr < hi)
                            n_gt += int(gt_in.sum())
                            s, t, pairs = match_frame(pp[:, :7], pp[:, 7], gg[:, :7], iou[pm][:, gm], thr[cname],
                                                      (pr >= lo) & (pr < hi), gt_in)
                            all_s += s
                            all_t += t
                            if heading:
                                all_sim += [0.0 if j < 0 else (1 + math.cos(float(pp[i, 6] - gg[j, 6]))) / 2 for i, j in pairs]
                        ap = interpolated_ap(torch.tensor(all_s), torch.tensor(all_t), n_gt, self.recall_points)
                        out[f"{key}/{bin_name(lo, hi)}"] = torch.tensor(ap)
                        if heading:  # how many objects each AP rests on (few: a noisy AP)
                            out[f"num_gt/{cname}/{bin_name(lo, hi)}"] = torch.tensor(float(n_gt))
                        if not math.isnan(ap):  # a bin without ground truth does not enter the mean
                            aps.append(ap)
                        if heading:
                            aos = interpolated_ap(torch.tensor(all_s), torch.tensor(all_t), n_gt, self.recall_points,
                                                  similarity=torch.tensor(all_sim))
                            out[f"aos_bev/{cname}/{bin_name(lo, hi)}"] = torch.tensor(aos)
                            if not math.isnan(aos):
                                aoss.append(aos)
                            sim = [v for v, tp in zip(all_sim, all_t) if tp]
                            right, matched = right + sum(v > 0.5 for v in sim), matched + len(sim)
                    if heading:
                        out[f"heading_acc/{cname}"] = torch.tensor(right / matched if matched else float("nan"))
                out[f"map_{mode}{map_suffix}"] = torch.tensor(sum(aps) / len(aps) if aps else float("nan"))
        out["maos_bev"] = torch.tensor(sum(aoss) / len(aoss) if aoss else float("nan"))
        graded = self.graded.tolist() if isinstance(self.graded, Tensor) else [float(t) for t in self.graded]
        if any(graded):
            out.update(self._kitti([f for f, k in zip(frames, graded, strict=True) if k]))
        return out

    def _kitti(self, frames) -> dict[str, Tensor]:
        """KITTI's AP per difficulty (see the class docstring), over the frames with difficulty levels."""
        out: dict[str, Tensor] = {}
        for mode, iou_fn in (("bev", box_iou_bev), ("3d", box_iou_3d)):
            ious = [iou_fn(p[:, :7], g[:, :7]) for p, g in frames]
            for ci, cname in enumerate(self.class_names):
                for level, lname in enumerate(DIFFICULTIES):
                    all_s, all_t, n_gt = [], [], 0
                    for (p, g), iou in zip(frames, ious, strict=True):
                        pm, gm = p[:, 8] == ci, g[:, 7] == ci
                        pp, gg = p[pm], g[gm]
                        gt_in = (gg[:, 8] >= 0) & (gg[:, 8] <= level)
                        n_gt += int(gt_in.sum())
                        s, t, _ = match_frame(pp[:, :7], pp[:, 7], gg[:, :7], iou[pm][:, gm], self.thr[cname],
                                              torch.ones(pp.shape[0], dtype=torch.bool), gt_in)
                        all_s += s
                        all_t += t
                    ap = interpolated_ap(torch.tensor(all_s), torch.tensor(all_t), n_gt, self.recall_points)
                    out[f"kitti_ap_{mode}/{cname}/{lname}"] = torch.tensor(ap)
                    if mode == "bev":
                        out[f"kitti_num_gt/{cname}/{lname}"] = torch.tensor(float(n_gt))
        return out
