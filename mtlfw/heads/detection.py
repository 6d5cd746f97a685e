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
    fmt,
    sigmoid_focal_loss,
    zero_loss,
)
from mtlfw.metrics import RANGE_BINS, DetectionAP
from mtlfw.metrics.detection import DEFAULT_IOU, DIFFICULTIES
from mtlfw.metrics.point import bin_name
from mtlfw.registry import HEADS
from mtlfw.viz import BoxLayer

DEFAULT_SIZES = {"VEHICLE": (4.6, 1.95, 1.75), "PEDESTRIAN": (0.65, 0.62, 1.70), "CYCLIST": (1.76, 0.6, 1.73)}


def _difficulty(meta, boxes: Tensor) -> Tensor | None:
    """The KITTI difficulty of each box of a frame (None: its data set has none; a pasted box, -1)."""
    d = meta.get("difficulty") if isinstance(meta, dict) else None
    if not isinstance(d, list) or len(d) != boxes.shape[0]:
        return None
    return torch.tensor([-1 if v is None else int(v) for v in d], dtype=torch.float32, device=boxes.device)


def in_view(xy: Tensor, view: dict) -> Tensor:
    """(N,) bool: the BEV points ``xy`` (N, 2) inside a frame's scored view, a wedge from
    ``origin`` (x, y) between the bearings ``right`` and ``left`` (radians from x towards y)."""
    ox, oy = view["origin"]
    bearing = torch.atan2(xy[:, 1] - oy, xy[:, 0] - ox)
    return (bearing >= view["right"]) & (bearing <= view["left"])


class DetectionHead(Head):
    """What every detection head shares: boxes for every frame as its labels, mAP_BEV as
    its primary score, the detection tables by class and range, boxes in predict, and the
    post-processing that makes every decoded box plausible (:meth:`postprocess`)."""

    primary = "map_bev"
    headline = (Headline("map_bev", "mAP_BEV"), Headline("map_3d", "mAP_3D"), Headline("map_bev_loose", "mAP_BEV (loose IoU)"),
                Headline("maos_bev", "mAOS_BEV (heading-weighted)"))
    class_names: tuple[str, ...] = ()

    @classmethod
    def from_spec(cls, spec: BackboneSpec, **cfg) -> DetectionHead:
        """A BEV head on a backbone whose BEV map is final (PointPillars) gets no 2D BEV backbone."""
        if cls.requires == "bev" and spec.bev_is_final:
            cfg["bev_backbone"] = False  # the backbone already ends in its own 2D backbone
        return super().from_spec(spec, **cfg)

    def setup_postprocess(self, point_cloud_range: Sequence[float] | None, score_threshold: float | Mapping[str, float],
                          nms_iou: float, pre_nms: int, max_boxes: int, center_margin: Sequence[float],
                          sizes: Mapping[str, Sequence[float]], size_factor: float) -> None:
        """Per-class score thresholds (a number for all, or class -> number), rotated NMS (IoU,
        boxes kept before and after it), the range box centres must lie in (the point cloud
        range widened by ``center_margin`` (x, y, z) metres, OpenPCDet's post-center limit
        range) and the size limits: each class's prior size (its anchor) divided and
        multiplied by ``size_factor``."""
        if isinstance(score_threshold, Mapping):
            unknown = sorted(set(score_threshold) - set(self.class_names))
            if unknown:
                raise ValueError(f"detection head: score_threshold for unknown class(es) {unknown}; classes {list(self.class_names)}")
            thr = [float(score_threshold.get(c, 0.1)) for c in self.class_names]
        else:
            thr = [float(score_threshold)] * len(self.class_names)
        if size_factor <= 1:
            raise ValueError(f"detection head: size_factor must be > 1, got {size_factor}")
        self.register_buffer("score_thresholds", torch.tensor(thr), persistent=False)
        prior = torch.tensor([list(sizes.get(c, DEFAULT_SIZES.get(c, (4.6, 1.95, 1.75)))) for c in self.class_names],
                             dtype=torch.float32)
        self.register_buffer("size_min", prior / size_factor, persistent=False)
        self.register_buffer("size_max", prior * size_factor, persistent=False)
        self.max_log_size = math.log(size_factor)
        self.nms_iou, self.pre_nms, self.max_boxes = float(nms_iou), int(pre_nms), int(max_boxes)
        if point_cloud_range is not None:
            m = [float(v) for v in center_margin]
            r = [float(v) for v in point_cloud_range]
            self.center_range = (r[0] - m[0], r[1] - m[1], r[2] - m[2], r[3] + m[0], r[4] + m[1], r[5] + m[2])
        else:
            self.center_range = None

    def postprocess(self, boxes: Tensor, scores: Tensor, labels: Tensor) -> dict[str, Tensor]:
        """Keep finite boxes scoring at least their class's threshold, with the centre inside
        the centre range and the size inside the class's limits; the ``pre_nms`` best go
        through per-class rotated NMS; the ``max_boxes`` best remain, ranked by score."""
        ok = torch.isfinite(boxes).all(dim=1) & torch.isfinite(scores) & (scores >= self.score_thresholds[labels])
        if self.center_range is not None:
            lo = boxes.new_tensor(self.center_range[:3])
            hi = boxes.new_tensor(self.center_range[3:])
            ok &= ((boxes[:, :3] >= lo) & (boxes[:, :3] <= hi)).all(dim=1)
        eps = 1e-4
        ok &= ((boxes[:, 3:6] >= self.size_min[labels] * (1 - eps)) & (boxes[:, 3:6] <= self.size_max[labels] * (1 + eps))).all(dim=1)
        keep = torch.nonzero(ok).squeeze(1)
        if keep.numel() > self.pre_nms:
            keep = keep[torch.topk(scores[keep], self.pre_nms).indices]
        b, s, lab = boxes[keep], scores[keep], labels[keep]
        b[:, 6] = torch.remainder(b[:, 6] + math.pi, 2 * math.pi) - math.pi
        kept = nms_rotated(b, s, self.nms_iou, lab)[: self.max_boxes]
        return {"boxes": b[kept], "scores": s[kept], "labels": lab[kept]}

    def has_labels(self, batch: Batch) -> bool:
        """Some frame of the batch has annotated boxes (possibly none: a scene without objects)."""
        return len(batch.boxes) == batch.batch_size and bool(batch.box_frames())

    def metrics(self, exact: bool = False) -> DetectionAP:
        return DetectionAP(self.class_names)

    def update_metrics(self, metrics: DetectionAP, outputs, batch: Batch) -> None:
        """Every frame's detections against its boxes; a frame whose data set annotates only part
        of the scan (``meta["scored_view"]``: KITTI's front camera) is scored there alone, as the
        data set's own evaluation does: detections and boxes outside it count neither way."""
        dets = self.decode(outputs, batch)
        frames = batch.box_frames()  # frames without box annotations are not scored
        pb, ps, pl = [dets[i]["boxes"] for i in frames], [dets[i]["scores"] for i in frames], [dets[i]["labels"] for i in frames]
        gb, gl = [batch.boxes[i] for i in frames], [batch.box_labels[i] for i in frames]
        gd = [_difficulty(batch.meta[i] if i < len(batch.meta) else None, gb[j]) for j, i in enumerate(frames)]
        for j, i in enumerate(frames):
            meta = batch.meta[i] if i < len(batch.meta) else None
            view = meta.get("scored_view") if isinstance(meta, dict) else None
            if view is None:
                continue
            keep = in_view(pb[j][:, :2], view)
            pb[j], ps[j], pl[j] = pb[j][keep], ps[j][keep], pl[j][keep]
            keep = in_view(gb[j][:, :2], view)
            gb[j], gl[j] = gb[j][keep], gl[j][keep]
            gd[j] = gd[j][keep] if gd[j] is not None else None
        if frames:
            metrics.update(pb, ps, pl, gb, gl, gd)

    def columns(self, metrics) -> list[Headline]:
        """mAP_BEV, mAP_3D, then AP_BEV of each class by range (at the class's IoU)."""
        classes = sorted({k.split("/")[1] for k in metrics if k.startswith("ap_bev/")})
        cols = [Headline("map_bev", "mAP_BEV"), Headline("map_3d", "mAP_3D")]
        cols += [Headline(f"ap_bev/{c}/{bin_name(*b)}", f"AP_BEV {c} {bin_name(*b)}") for c in classes for b in RANGE_BINS]
        return [c for c in cols if c.key in metrics]

    def report(self, metrics, name: str) -> list[ReportTable]:
        """AP by class and range at the class's IoU threshold and at the looser one, and mAP."""
        classes = sorted({k.split("/")[1] for k in metrics if k.startswith("ap_bev/")})
        rbins = [bin_name(*b) for b in RANGE_BINS]
        rows = []
        for mode in ("bev", "3d"):
            for c in classes:
                loose = sorted({k.split("/")[0] for k in metrics if k.startswith(f"ap_{mode}@") and k.split("/")[1] == c})
                strict = DEFAULT_IOU.get(c)
                label = f"AP_{mode.upper()} {c}" + (f" @{strict:g}" if strict is not None else "")
                rows.append([label, *(fmt(metrics.get(f"ap_{mode}/{c}/{b}"), 100) for b in rbins)])
                for key in loose:
                    rows.append([f"AP_{mode.upper()} {c} @{key.split('@')[1]}",
                                 *(fmt(metrics.get(f"{key}/{c}/{b}"), 100) for b in rbins)])
            rows.append([f"mAP_{mode.upper()}", fmt(metrics.get(f"map_{mode}"), 100), "", ""])
            if f"map_{mode}_loose" in metrics:
                rows.append([f"mAP_{mode.upper()} (loose IoU)", fmt(metrics.get(f"map_{mode}_loose"), 100), "", ""])
        # the heading, which IoU cannot see: AOS (AP with each match counted by its heading's
        # similarity, (1 + cos dyaw) / 2) and the share of matches facing the right way
        for c in classes:
            if f"aos_bev/{c}/{rbins[0]}" in metrics:
                rows.append([f"AOS_BEV {c}", *(fmt(metrics.get(f"aos_bev/{c}/{b}"), 100) for b in rbins)])
        for c in classes:
            if f"num_gt/{c}/{rbins[0]}" in metrics:  # what each AP above rests on
                rows.append([f"{c} ground-truth objects", *(fmt(metrics.get(f"num_gt/{c}/{b}"), 1, 0) for b in rbins)])
        for c in classes:
            if f"heading_acc/{c}" in metrics:
                rows.append([f"{c} matches facing the right way (%)", fmt(metrics.get(f"heading_acc/{c}"), 100), "", ""])
        tables = [ReportTable(f"Object detection ({name}), AP %, R40", ["", *rbins], rows)]
        kitti = sorted({k.split("/")[1] for k in metrics if k.startswith("kitti_ap_bev/")})
        if kitti:  # KITTI's own table: by difficulty, over the camera's view
            krows = [[f"AP_{mode.upper()} {c} @{DEFAULT_IOU.get(c, 0.5):g}",
                      *(fmt(metrics.get(f"kitti_ap_{mode}/{c}/{lv}"), 100) for lv in DIFFICULTIES)]
                     for mode in ("3d", "bev") for c in kitti]
            krows += [[f"{c} ground-truth objects", *(fmt(metrics.get(f"kitti_num_gt/{c}/{lv}"), 1, 0) for lv in DIFFICULTIES)]
                      for c in kitti]
            tables.append(ReportTable(f"KITTI ({name}), AP %, R40, by difficulty", ["", *DIFFICULTIES], krows))
        return tables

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
    1 / 2 / 0.2 as OpenPCDet. Decoding: size residuals clamped to ``size_factor`` times the
    anchor, then :meth:`DetectionHead.postprocess` (per-class score thresholds, centre range,
    top-k, per-class rotated NMS), with OpenPCDet's defaults (score 0.1, 4096 boxes before NMS,
    500 after) but NMS IoU 0.1 (OpenPCDet's 0.01 on KITTI suppresses neighbours among the
    bumper-to-bumper parked cars of the synthetic world).
    """

    task = "od"
    requires = "bev"

    def __init__(self, in_channels: int, point_cloud_range: Sequence[float], class_names: Sequence[str] = ("VEHICLE", "PEDESTRIAN"),
                 anchors: Mapping[str, Mapping] | None = None, thresholds: Mapping[str, Sequence[float]] | None = None,
                 bev_backbone: Mapping | bool | None = None, score_threshold: float | Mapping[str, float] = 0.1,
                 nms_iou: float = 0.1, pre_nms: int = 4096, max_boxes: int = 500, loss_weights: Sequence[float] = (1.0, 2.0, 0.2),
                 center_margin: Sequence[float] = (10.0, 10.0, 5.0), size_factor: float = 3.0) -> None:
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
        self.setup_postprocess(self.point_cloud_range, score_threshold, nms_iou, pre_nms, max_boxes, center_margin,
                               {c: anchors[c]["size"] for c in self.class_names}, size_factor)
        self.loss_weights = tuple(loss_weights)
        self._anchor_cache: dict = {}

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
        frames = batch.box_frames()  # frames without box annotations: no target, not even background
        for i in frames:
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
        zero = zero_loss(outputs["box"])
        n = max(len(frames), 1)
        return {"cls": (sum(cls_l) if cls_l else zero_loss(outputs["cls"])) / n, "box": (sum(box_l) if box_l else zero) / n,
                "dir": (sum(dir_l) if dir_l else zero) / n}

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
            scores, labels = torch.sigmoid(outputs["cls"][i].float()).max(dim=1)
            keep = torch.nonzero(scores >= self.score_thresholds[labels]).squeeze(1)
            boxes = decode_boxes(outputs["box"][i][keep].float(), anchors[keep], self.max_log_size)
            boxes[:, 6] = apply_direction(boxes[:, 6], outputs["dir"][i][keep].argmax(dim=1))
            out.append(self.postprocess(boxes, scores[keep], labels[keep]))
        return out


@HEADS.register("od_voxel")
class VoxelDetectionHead(DetectionHead):
    """LidarMTL's anchor-free UNet3D-OD: per decoder voxel, class scores and a box regressed
    from the voxel's mean point position p: (centre - p, log l, log w, log h, sin yaw, cos yaw).

    A voxel is positive for the class of the box that contains p. Sigmoid focal loss over all
    voxels (normalised by positives) and smooth L1 on the positives' boxes. Decoding clamps
    each box's size to its class's prior size (``anchors``) divided and multiplied by
    ``size_factor``, then :meth:`DetectionHead.postprocess`.
    """

    task = "od"
    requires = "voxel"

    def __init__(self, in_channels: int = 16, class_names: Sequence[str] = ("VEHICLE", "PEDESTRIAN"),
                 score_threshold: float | Mapping[str, float] = 0.2, nms_iou: float = 0.1, max_boxes: int = 500,
                 pre_nms: int = 4096, point_cloud_range: Sequence[float] | None = None,
                 anchors: Mapping[str, Mapping] | None = None, center_margin: Sequence[float] = (10.0, 10.0, 5.0),
                 size_factor: float = 3.0) -> None:
        super().__init__()
        self.class_names = tuple(class_names)
        k = len(self.class_names)
        self.cls = nn.Linear(in_channels, k)
        self.reg = nn.Linear(in_channels, 8)
        nn.init.constant_(self.cls.bias, -math.log((1 - 0.01) / 0.01))
        sizes = {c: (anchors or {}).get(c, {}).get("size", DEFAULT_SIZES.get(c, (4.6, 1.95, 1.75))) for c in self.class_names}
        self.setup_postprocess(point_cloud_range, score_threshold, nms_iou, pre_nms, max_boxes, center_margin, sizes, size_factor)

    def forward(self, features: Features) -> dict[str, Tensor]:
        f = features.voxel.features
        return {"cls": self.cls(f), "reg": self.reg(f)}

    @staticmethod
    def _reference(batch: Batch) -> tuple[Tensor, Tensor]:
        return batch.voxels.features[:, :3], batch.voxels.indices[:, 0].long()

    def _targets(self, batch: Batch):
        """(class per voxel, -1 background, -2 no annotation: a frame without boxes; its box)."""
        from mtlfw.geometry.boxes import points_in_boxes

        p, frame = self._reference(batch)
        cls = torch.full((p.shape[0],), -1, dtype=torch.long, device=p.device)
        boxes = torch.zeros(p.shape[0], 7, device=p.device)
        frames = batch.box_frames()
        for i in range(batch.batch_size):
            if i not in frames:
                cls[frame == i] = -2
                continue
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
        pos, care = cls >= 0, cls >= -1
        npos = pos.sum().clamp(min=1).float()
        onehot = F.one_hot(cls.clamp(min=0), len(self.class_names)).float() * pos[:, None]
        focal = sigmoid_focal_loss(outputs["cls"], onehot) * care[:, None]
        parts = {"cls": focal.sum() / npos, "box": zero_loss(outputs["reg"])}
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
        scores, labels = torch.sigmoid(outputs["cls"].float()).max(dim=1)
        r = outputs["reg"].float()
        size = torch.minimum(torch.maximum(torch.exp(r[:, 3:6].clamp(-30, 30)), self.size_min[labels]), self.size_max[labels])
        boxes = torch.cat([p + r[:, :3], size, torch.atan2(r[:, 6:7], r[:, 7:8])], 1)
        return [self.postprocess(boxes[frame == i], scores[frame == i], labels[frame == i]) for i in range(batch.batch_size)]
