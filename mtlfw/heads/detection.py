"""The BEV anchor detection head of LidarMTL (OpenPCDet's BaseBEVBackbone + AnchorHeadSingle)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mtlfw.backbones.base import BackboneSpec, Features
from mtlfw.backbones.bev2d import BEVBackbone2D
from mtlfw.data.batch import Batch
from mtlfw.geometry.iou import nms_rotated
from mtlfw.heads.anchors import (
    AnchorSpec,
    apply_direction,
    assign_targets,
    class_of_anchor,
    decode_boxes,
    make_anchors,
)
from mtlfw.heads.base import (
    Export,
    Head,
    Headline,
    ReportTable,
    feat_channels,
    fmt,
    sigmoid_focal_loss,
)
from mtlfw.metrics import RANGE_BINS, DetectionAP
from mtlfw.metrics.point import bin_name
from mtlfw.registry import HEADS
from mtlfw.viz import BoxLayer


class DetectionHead(Head):
    """What every detection head shares: boxes for every frame as its labels, mAP_BEV as
    its primary score, the detection tables by class and range, boxes in predict."""

    primary = "map_bev"
    headline = (Headline("map_bev", "mAP_BEV"), Headline("map_3d", "mAP_3D"))
    class_names: tuple[str, ...] = ()

    def has_labels(self, batch: Batch) -> bool:
        return len(batch.boxes) == batch.batch_size  # boxes (possibly none) exist for every frame

    def metrics(self, exact: bool = False) -> DetectionAP:
        return DetectionAP(self.class_names)

    def update_metrics(self, metrics: DetectionAP, outputs, batch: Batch) -> None:
        dets = self.decode(outputs, batch)
        metrics.update([d["boxes"] for d in dets], [d["scores"] for d in dets], [d["labels"] for d in dets],
                       batch.boxes, batch.box_labels)

    def report(self, metrics, name: str) -> list[ReportTable]:
        classes = sorted({k.split("/")[1] for k in metrics if k.startswith("ap_bev/")})
        rbins = [bin_name(*b) for b in RANGE_BINS]
        rows = []
        for mode in ("bev", "3d"):
            for c in classes:
                rows.append([f"AP_{mode.upper()} {c}", *(fmt(metrics.get(f"ap_{mode}/{c}/{b}"), 100) for b in rbins)])
            rows.append([f"mAP_{mode.upper()}", fmt(metrics.get(f"map_{mode}"), 100), "", ""])
        return [ReportTable(f"Object detection ({name}), AP %, R40", ["", *rbins], rows)]

    def export(self, prediction, batch: Batch, i: int, name: str) -> Export:
        d = {k: v.cpu().numpy() for k, v in prediction[i].items()}
        names = batch.class_names
        record = [{"box": b.tolist(), "score": float(s), "class": names[int(c)]}
                  for b, s, c in zip(d["boxes"], d["scores"], d["labels"])]
        return Export(arrays={f"{name}_{k}": v for k, v in d.items()}, record=record,
                      boxes=[BoxLayer(d["boxes"], (255, 220, 0), [f"{s:.2f}" for s in d["scores"]])])


@HEADS.register("od")
class AnchorDetectionHead(DetectionHead):
    """3D boxes from the BEV map: a :class:`BEVBackbone2D`, then 1x1 convs for class scores,
    box residuals and a direction classifier, over two anchors (yaw 0 and 90 deg) per class
    and BEV cell.

    Losses: sigmoid focal loss for classes, smooth L1 for boxes (with the sin-difference yaw
    encoding), cross entropy for direction, each normalised by the positives, weighted
    1 / 2 / 0.2 as OpenPCDet. Decoding: score threshold, top-k, per-class rotated NMS.
    """

    task = "od"
    requires = "bev"

    def __init__(self, in_channels: int, point_cloud_range: Sequence[float], class_names: Sequence[str] = ("VEHICLE", "PEDESTRIAN"),
                 anchors: Mapping[str, Mapping] | None = None, thresholds: Mapping[str, Sequence[float]] | None = None,
                 bev_backbone: Mapping | bool | None = None, score_threshold: float = 0.1, nms_iou: float = 0.1,
                 pre_nms: int = 1000, max_boxes: int = 100, loss_weights: Sequence[float] = (1.0, 2.0, 0.2)) -> None:
        super().__init__()
        self.class_names = tuple(class_names)
        anchors = anchors or {"VEHICLE": {"size": [4.6, 1.95, 1.75], "z": 0.875},
                              "PEDESTRIAN": {"size": [0.65, 0.62, 1.70], "z": 0.85}}
        missing = [c for c in self.class_names if c not in anchors]
        if missing:
            raise ValueError(f"od head: no anchor for class(es) {missing}; anchors are given for {sorted(anchors)}")
        self.specs = [AnchorSpec(tuple(anchors[c]["size"]), float(anchors[c]["z"])) for c in self.class_names]
        thr = {"VEHICLE": (0.6, 0.45), "PEDESTRIAN": (0.5, 0.35), **{k: tuple(v) for k, v in (thresholds or {}).items()}}
        self.thresholds = {i: thr.get(c, (0.6, 0.45)) for i, c in enumerate(self.class_names)}
        self.point_cloud_range = tuple(float(v) for v in point_cloud_range)
        # bev_backbone=False: the backbone's BEV map is final (PointPillars), use it as is
        self.bev = nn.Identity() if bev_backbone is False else BEVBackbone2D(in_channels, **(bev_backbone or {}))
        self.num_anchors = sum(len(s.rotations) for s in self.specs)
        c = in_channels if bev_backbone is False else self.bev.out_channels
        self.conv_cls = nn.Conv2d(c, self.num_anchors * len(self.class_names), 1)
        self.conv_box = nn.Conv2d(c, self.num_anchors * 7, 1)
        self.conv_dir = nn.Conv2d(c, self.num_anchors * 2, 1)
        nn.init.constant_(self.conv_cls.bias, -math.log((1 - 0.01) / 0.01))
        nn.init.normal_(self.conv_box.weight, std=0.001)
        self.score_threshold, self.nms_iou, self.pre_nms, self.max_boxes = score_threshold, nms_iou, pre_nms, max_boxes
        self.loss_weights = tuple(loss_weights)
        self._anchor_cache: dict = {}

    @classmethod
    def from_spec(cls, spec: BackboneSpec, **cfg) -> AnchorDetectionHead:
        if "in_channels" not in cfg:
            cfg["in_channels"] = feat_channels(spec.bev)
        if spec.bev_is_final:
            cfg["bev_backbone"] = False  # the backbone already ends in its own 2D backbone
        return cls(**cfg)

    def anchors_for(self, bev_shape: tuple[int, int], device) -> tuple[Tensor, Tensor]:
        key = (bev_shape, str(device))
        if key not in self._anchor_cache:
            a = make_anchors(self.specs, bev_shape, self.point_cloud_range, device).reshape(-1, 7)
            cls = class_of_anchor(self.specs).to(device).repeat(bev_shape[0] * bev_shape[1])
            self._anchor_cache[key] = (a, cls)
        return self._anchor_cache[key]

    def forward(self, features: Features) -> dict[str, Tensor]:
        x = self.bev(features.bev)
        b, _, h, w = x.shape
        k = len(self.class_names)
        return {
            "cls": self.conv_cls(x).permute(0, 2, 3, 1).reshape(b, h * w * self.num_anchors, k),
            "box": self.conv_box(x).permute(0, 2, 3, 1).reshape(b, h * w * self.num_anchors, 7),
            "dir": self.conv_dir(x).permute(0, 2, 3, 1).reshape(b, h * w * self.num_anchors, 2),
            "shape": torch.tensor([h, w]),
        }

    def loss(self, outputs: dict[str, Tensor], batch: Batch) -> dict[str, Tensor]:
        h, w = (int(v) for v in outputs["shape"])
        anchors, acls = self.anchors_for((h, w), outputs["cls"].device)
        k = len(self.class_names)
        cls_l, box_l, dir_l = [], [], []
        for i in range(batch.batch_size):
            t = assign_targets(anchors, acls, batch.boxes[i], batch.box_labels[i], self.thresholds)
            pos, care = t.labels > 0, t.labels >= 0
            npos = pos.sum().clamp(min=1).float()
            onehot = F.one_hot(t.labels.clamp(min=0), k + 1)[:, 1:].float()
            cls_l.append(sigmoid_focal_loss(outputs["cls"][i][care], onehot[care]).sum() / npos)
            if bool(pos.any()):
                pb, tb = outputs["box"][i][pos], t.box_codes[pos]
                # sin-difference: compare sin(p - t) through sin(p)cos(t) vs cos(p)sin(t)
                p_r = torch.sin(pb[:, 6:7]) * torch.cos(tb[:, 6:7])
                t_r = torch.cos(pb[:, 6:7]) * torch.sin(tb[:, 6:7])
                box_l.append(F.smooth_l1_loss(torch.cat([pb[:, :6], p_r], 1), torch.cat([tb[:, :6], t_r], 1),
                                              beta=1 / 9, reduction="sum") / npos)
                dir_l.append(F.cross_entropy(outputs["dir"][i][pos], t.dir_bins[pos], reduction="sum") / npos)
        zero = outputs["box"].sum() * 0.0
        n = batch.batch_size
        return {"cls": sum(cls_l) / n, "box": (sum(box_l) if box_l else zero) / n, "dir": (sum(dir_l) if dir_l else zero) / n}

    def total_loss(self, parts) -> Tensor:
        wc, wb, wd = self.loss_weights
        return wc * parts["cls"] + wb * parts["box"] + wd * parts["dir"]

    @torch.no_grad()
    def decode(self, outputs: dict[str, Tensor], batch: Batch) -> list[dict[str, Tensor]]:
        """Per frame: ``boxes`` (M, 7), ``scores`` (M,), ``labels`` (M,), ranked by score."""
        h, w = (int(v) for v in outputs["shape"])
        anchors, _ = self.anchors_for((h, w), outputs["cls"].device)
        out = []
        for i in range(outputs["cls"].shape[0]):
            scores, labels = torch.sigmoid(outputs["cls"][i]).max(dim=1)
            keep = torch.nonzero(scores >= self.score_threshold).squeeze(1)
            if keep.numel() > self.pre_nms:
                keep = keep[torch.topk(scores[keep], self.pre_nms).indices]
            boxes = decode_boxes(outputs["box"][i][keep], anchors[keep])
            boxes[:, 6] = apply_direction(boxes[:, 6], outputs["dir"][i][keep].argmax(dim=1))
            boxes[:, 6] = torch.remainder(boxes[:, 6] + math.pi, 2 * math.pi) - math.pi
            s, lab = scores[keep], labels[keep]
            kept = nms_rotated(boxes, s, self.nms_iou, lab)[: self.max_boxes]
            out.append({"boxes": boxes[kept], "scores": s[kept], "labels": lab[kept]})
        return out


@HEADS.register("od_voxel")
class VoxelDetectionHead(DetectionHead):
    """LidarMTL's anchor-free UNet3D-OD: per decoder voxel, class scores and a box regressed
    from the voxel's mean point position p: (centre - p, log l, log w, log h, sin yaw, cos yaw).

    A voxel is positive for the class of the box that contains p. Sigmoid focal loss over all
    voxels (normalised by positives) and smooth L1 on the positives' boxes; decoding keeps
    voxels above ``score_threshold`` and runs per-class rotated NMS.
    """

    task = "od"
    requires = "voxel"

    def __init__(self, in_channels: int = 16, class_names: Sequence[str] = ("VEHICLE", "PEDESTRIAN"),
                 score_threshold: float = 0.2, nms_iou: float = 0.1, max_boxes: int = 100, pre_nms: int = 2000) -> None:
        super().__init__()
        self.class_names = tuple(class_names)
        k = len(self.class_names)
        self.cls = nn.Linear(in_channels, k)
        self.reg = nn.Linear(in_channels, 8)
        nn.init.constant_(self.cls.bias, -math.log((1 - 0.01) / 0.01))
        self.score_threshold, self.nms_iou, self.max_boxes, self.pre_nms = score_threshold, nms_iou, max_boxes, pre_nms

    def forward(self, features: Features) -> dict[str, Tensor]:
        f = features.voxel.features
        return {"cls": self.cls(f), "reg": self.reg(f)}

    @staticmethod
    def _reference(batch: Batch) -> tuple[Tensor, Tensor]:
        return batch.voxels.features[:, :3], batch.voxels.indices[:, 0].long()

    def _targets(self, batch: Batch):
        from mtlfw.geometry.boxes import points_in_boxes

        p, frame = self._reference(batch)
        cls = torch.full((p.shape[0],), -1, dtype=torch.long, device=p.device)
        boxes = torch.zeros(p.shape[0], 7, device=p.device)
        for i in range(batch.batch_size):
            sel = torch.nonzero(frame == i).squeeze(1)
            if sel.numel() == 0 or batch.boxes[i].shape[0] == 0:
                continue
            idx = points_in_boxes(p[sel], batch.boxes[i])
            hit = idx >= 0
            cls[sel[hit]] = batch.box_labels[i][idx[hit]]
            boxes[sel[hit]] = batch.boxes[i][idx[hit]]
        return cls, boxes

    def loss(self, outputs: dict[str, Tensor], batch: Batch) -> dict[str, Tensor]:
        cls, boxes = self._targets(batch)
        pos = cls >= 0
        npos = pos.sum().clamp(min=1).float()
        onehot = F.one_hot(cls.clamp(min=0), len(self.class_names)).float() * pos[:, None]
        parts = {"cls": sigmoid_focal_loss(outputs["cls"], onehot).sum() / npos, "box": outputs["reg"].sum() * 0.0}
        if bool(pos.any()):
            p, _ = self._reference(batch)
            b = boxes[pos]
            target = torch.cat([b[:, :3] - p[pos], torch.log(b[:, 3:6]), torch.sin(b[:, 6:7]), torch.cos(b[:, 6:7])], 1)
            parts["box"] = F.smooth_l1_loss(outputs["reg"][pos], target, beta=1 / 9, reduction="sum") / npos
        return parts

    def total_loss(self, parts) -> Tensor:
        return parts["cls"] + 2.0 * parts["box"]

    @torch.no_grad()
    def decode(self, outputs: dict[str, Tensor], batch: Batch) -> list[dict[str, Tensor]]:
        p, frame = self._reference(batch)
        scores, labels = torch.sigmoid(outputs["cls"]).max(dim=1)
        r = outputs["reg"]
        boxes = torch.cat([p + r[:, :3], torch.exp(r[:, 3:6].clamp(max=4)), torch.atan2(r[:, 6:7], r[:, 7:8])], 1)
        out = []
        for i in range(batch.batch_size):
            keep = torch.nonzero((frame == i) & (scores >= self.score_threshold)).squeeze(1)
            if keep.numel() > self.pre_nms:
                keep = keep[torch.topk(scores[keep], self.pre_nms).indices]
            kept = nms_rotated(boxes[keep], scores[keep], self.nms_iou, labels[keep])[: self.max_boxes]
            out.append({"boxes": boxes[keep][kept], "scores": scores[keep][kept], "labels": labels[keep][kept]})
        return out
