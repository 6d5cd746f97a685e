"""A centre-heatmap detection head on the BEV map (CenterPoint's CenterHead, one task group).

Each object is a Gaussian peak at its centre's BEV cell in a per-class heatmap; at the peak
cell the head regresses the box: the centre's sub-cell offset, its height, its size relative
to the class's prior size (the anchor size) and its axis as the doubled angle. Which way the
box faces along that axis is told by comparing the BEV features at its two ends. No anchors,
no IoU target assignment: the targets are drawn straight from the boxes.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mtlfw.backbones.base import Features
from mtlfw.backbones.bev2d import BEVBackbone2D
from mtlfw.data.batch import Batch
from mtlfw.heads.base import FOCAL_PRIOR_BIAS, zero_loss
from mtlfw.heads.detection import DEFAULT_SIZES, DetectionHead
from mtlfw.ops.dense import FoldingSequential
from mtlfw.registry import HEADS


def gaussian_radius(length: Tensor, width: Tensor, min_overlap: float = 0.1) -> Tensor:
    """CenterNet's radius (in cells) of the Gaussian around an object of ``length`` x ``width``
    cells: the smallest of the three corner-shift cases that keep IoU >= ``min_overlap``."""
    h, w = length, width
    b1 = h + w
    c1 = w * h * (1 - min_overlap) / (1 + min_overlap)
    r1 = (b1 + torch.sqrt(b1**2 - 4 * c1)) / 2
    b2 = 2 * (h + w)
    c2 = (1 - min_overlap) * w * h
    r2 = (b2 + torch.sqrt(b2**2 - 16 * c2)) / 2
    a3 = 4 * min_overlap
    b3 = -2 * min_overlap * (h + w)
    c3 = (min_overlap - 1) * w * h
    r3 = (b3 + torch.sqrt(b3**2 - 4 * a3 * c3)) / 2
    return torch.minimum(torch.minimum(r1, r2), r3)


def _branch(cin: int, cout: int, hidden: int, bias: float | None = None) -> nn.Sequential:
    seq = FoldingSequential(nn.Conv2d(cin, hidden, 3, padding=1, bias=False), nn.BatchNorm2d(hidden, eps=1e-3), nn.ReLU(),
                            nn.Conv2d(hidden, cout, 1))
    if bias is not None:
        nn.init.constant_(seq[-1].bias, bias)
    else:
        nn.init.normal_(seq[-1].weight, std=0.001)
        nn.init.zeros_(seq[-1].bias)
    return seq


@HEADS.register("od_center")
class CenterDetectionHead(DetectionHead):
    """3D boxes from per-class centre heatmaps (CenterPoint).

    Layers: the BEV 2D backbone (as the anchor head's), a shared 3x3 conv, then a heatmap
    branch (one channel per class), a regression branch (8 channels: x, y offset in cells,
    z - prior z in metres, log(size / prior size) x 3, sin 2yaw, cos 2yaw) and a facing MLP.
    The box's axis is regressed as the doubled angle, which a box that looks the same both ways
    round has one value of (CenterPoint's sin/cos of the heading itself has two, whose mean is
    no angle). Which way it faces is read along that axis: the shared features are sampled
    (bilinearly) at ``facing_samples`` points evenly spread over the box's length, the facing
    MLP scores the profile in one order and in the other, and the box faces the way that
    scores higher. A classifier at the centre cell (the anchor head's direction bins) has to
    learn the front of an object once per heading it can have, from a few hundred objects;
    the profile along the axis asks one question whatever the heading, "which end looks like
    a front" (on the synthetic world, the cell's direction logits stayed at chance, 48 % of
    the vehicle boxes facing backwards).

    Targets: for each box, a Gaussian of CenterNet's radius (``min_overlap``, at least
    ``min_radius`` cells) at its centre cell of its class's heatmap, element-wise max where
    objects overlap; the box at its centre cell (and, with ``reg_radius`` r > 0, at every cell
    within r cells of it, its offset taken from that cell). Losses: CenterNet's focal loss on the
    heatmap normalised by the number of objects; L1 on the regression averaged over the
    regression cells; the facing loss, log(1 + exp(-(s - s_reversed))) at every ground-truth
    box (s: the facing MLP's score of the profile from rear to front), averaged over the boxes;
    weighted 1 / 1 / 1 (``loss_weights``; CenterPoint weighs its regression 0.25 for schedules
    a hundred times longer than a CPU's; at 0.2 the facing loss barely moved in 12 epochs).

    Decoding: peaks (3x3 max-pooling), the ``max_peaks`` best per frame, then
    :meth:`DetectionHead.postprocess` (score thresholds, centre range, size limits, rotated NMS).

    ``map_scale``: the maps ``map_scale`` times finer than the BEV backbone's own output (its
    upsampling strides times ``map_scale``, its upsampling widths divided by it). A box's centre
    is regressed as an offset within its cell, and a pedestrian (0.65 m) in 0.8 m cells came out
    0.17 m off (median), enough to halve its BEV IoU; 0.4 m cells (``map_scale: 2`` on the CPU
    preset) cut that.

    BEV cell (row i, column j) sits at ``(x0 + j * cell_x, y0 + i * cell_y)``, the anchor
    head's convention.
    """

    task = "od"
    requires = "bev"

    def __init__(self, in_channels: int, point_cloud_range: Sequence[float], class_names: Sequence[str] = ("VEHICLE", "PEDESTRIAN"),
                 anchors: Mapping[str, Mapping] | None = None, bev_backbone: Mapping | bool | None = None,
                 head_channels: int = 64, min_overlap: float = 0.1, min_radius: int = 2, max_peaks: int = 500,
                 score_threshold: float | Mapping[str, float] = 0.1, nms_iou: float = 0.1, max_boxes: int = 500,
                 center_margin: Sequence[float] = (10.0, 10.0, 5.0), size_factor: float = 3.0,
                 loss_weights: Sequence[float] = (1.0, 1.0, 1.0), reg_radius: int = 0, facing_samples: int = 4,
                 facing_channels: int = 64, map_scale: int = 1) -> None:
        super().__init__()
        self.class_names = tuple(class_names)
        anchors = anchors or {}
        prior = {c: {"size": list(anchors.get(c, {}).get("size", DEFAULT_SIZES.get(c, (4.6, 1.95, 1.75)))),
                     "z": float(anchors.get(c, {}).get("z", 0.9))} for c in self.class_names}
        self.register_buffer("prior_size", torch.tensor([prior[c]["size"] for c in self.class_names]), persistent=False)
        self.register_buffer("prior_z", torch.tensor([prior[c]["z"] for c in self.class_names]), persistent=False)
        self.point_cloud_range = tuple(float(v) for v in point_cloud_range)
        self.bev = nn.Identity() if bev_backbone is False else BEVBackbone2D(in_channels, **(bev_backbone or {}), map_scale=map_scale)
        c = in_channels if bev_backbone is False else self.bev.out_channels
        self.shared = FoldingSequential(nn.Conv2d(c, head_channels, 3, padding=1, bias=False),
                                        nn.BatchNorm2d(head_channels, eps=1e-3), nn.ReLU())
        self.heatmap = _branch(head_channels, len(self.class_names), head_channels, bias=FOCAL_PRIOR_BIAS)
        self.regression = _branch(head_channels, 8, head_channels)
        if facing_samples < 2:
            raise ValueError(f"od_center: facing_samples must be >= 2 (points along a box to tell its front), got {facing_samples}")
        self.facing_samples = int(facing_samples)
        self.facing = nn.Sequential(nn.Linear(head_channels * self.facing_samples, facing_channels), nn.ReLU(),
                                    nn.Linear(facing_channels, 1))
        self.min_overlap, self.min_radius, self.max_peaks = float(min_overlap), int(min_radius), int(max_peaks)
        self.loss_weights = tuple(float(v) for v in loss_weights)
        self.reg_radius = int(reg_radius)
        self.setup_postprocess(self.point_cloud_range, score_threshold, nms_iou, max_peaks, max_boxes, center_margin,
                               {c: prior[c]["size"] for c in self.class_names}, size_factor)

    def forward(self, features: Features) -> dict[str, Tensor]:
        x = self.shared(self.bev(features.bev))
        return {"heatmap": self.heatmap(x), "reg": self.regression(x), "shared": x}

    def _cells(self, h: int, w: int) -> tuple[float, float]:
        x0, y0, _, x1, y1, _ = self.point_cloud_range
        return (x1 - x0) / w, (y1 - y0) / h

    def facing_score(self, shared: Tensor, boxes: Tensor) -> Tensor:
        """How much more ``boxes`` (N, 7) of one frame look like facing their heading than the
        opposite way: the shared features (C, H, W) sampled at ``facing_samples`` points evenly
        along each box's length, rear to front, scored by the facing MLP in that order minus
        in the reverse order."""
        if boxes.shape[0] == 0:
            return boxes.new_zeros(0)
        c, h, w = shared.shape
        n, k = boxes.shape[0], self.facing_samples
        cx, cy = self._cells(h, w)
        x0, y0 = self.point_cloud_range[0], self.point_cloud_range[1]
        t = (torch.arange(k, device=boxes.device, dtype=torch.float32) + 0.5) / k - 0.5  # fractions of the length
        u = torch.stack([torch.cos(boxes[:, 6]), torch.sin(boxes[:, 6])], dim=1) * boxes[:, 3:4]
        at = (boxes[:, None, :2] + t[None, :, None] * u[:, None, :]).reshape(-1, 2)
        # align_corners: -1 and 1 are the centres of the first and last cells, cell j sits at x0 + j * cx
        grid = torch.stack([(at[:, 0] - x0) / cx / max(w - 1, 1), (at[:, 1] - y0) / cy / max(h - 1, 1)], dim=1) * 2 - 1
        f = F.grid_sample(shared[None].float(), grid[None, None].to(torch.float32), align_corners=True)[0, :, 0].T
        f = f.reshape(n, k, c)
        score = self.facing(torch.cat([f.reshape(n, k * c), f.flip(1).reshape(n, k * c)])).float()[:, 0]
        return score[:n] - score[n:]

    def targets(self, boxes: Tensor, labels: Tensor, h: int, w: int) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        """For one frame: the heatmap (K, H, W), per regression cell (the cells within
        ``reg_radius`` of each object's centre cell, object after object; its centre cell alone
        for 0) the flat cell index, regression target (8,) and class, and the objects' boxes
        (M, 7). Objects whose centre cell lies off the map are left out."""
        k = len(self.class_names)
        dev = boxes.device
        heat = torch.zeros(k, h, w, device=dev)
        cx, cy = self._cells(h, w)
        x0, y0 = self.point_cloud_range[0], self.point_cloud_range[1]
        u = (boxes[:, 0] - x0) / cx
        v = (boxes[:, 1] - y0) / cy
        ju, iv = torch.round(u).long(), torch.round(v).long()
        inside = (ju >= 0) & (ju < w) & (iv >= 0) & (iv < h) & (labels >= 0) & (labels < k)
        b, lab, u, v, ju, iv = boxes[inside], labels[inside], u[inside], v[inside], ju[inside], iv[inside]
        radius = gaussian_radius(b[:, 3] / cx, b[:, 4] / cy, self.min_overlap).floor().long().clamp(min=self.min_radius)
        for n in range(b.shape[0]):
            r = int(radius[n])
            sigma = (2 * r + 1) / 6
            ys = torch.arange(-r, r + 1, device=dev, dtype=torch.float32)
            g = torch.exp(-(ys[:, None] ** 2 + ys[None, :] ** 2) / (2 * sigma * sigma))
            i, j = int(iv[n]), int(ju[n])
            top, bottom, left, right = min(i, r), min(h - i, r + 1), min(j, r), min(w - j, r + 1)
            region = heat[int(lab[n]), i - top : i + bottom, j - left : j + right]
            torch.maximum(region, g[r - top : r + bottom, r - left : r + right], out=region)
        # the box is regressed at every cell within ``reg_radius`` of its centre cell, relative to
        # that cell: (2r+1)^2 samples per object instead of one
        r = self.reg_radius
        d = torch.arange(-r, r + 1, device=dev)
        di, dj = torch.meshgrid(d, d, indexing="ij")
        ci = (iv[:, None] + di.reshape(1, -1))
        cj = (ju[:, None] + dj.reshape(1, -1))
        on = (ci >= 0) & (ci < h) & (cj >= 0) & (cj < w)
        obj = torch.arange(b.shape[0], device=dev)[:, None].expand_as(ci)[on]
        ci, cj = ci[on], cj[on]
        bb, lb = b[obj], lab[obj]
        reg = torch.stack([u[obj] - cj, v[obj] - ci, bb[:, 2] - self.prior_z[lb], *torch.log(bb[:, 3:6] / self.prior_size[lb]).unbind(1),
                           torch.sin(2 * bb[:, 6]), torch.cos(2 * bb[:, 6])], dim=1)
        return heat, ci * w + cj, reg, lb, b

    def loss(self, outputs: dict[str, Tensor], batch: Batch) -> dict[str, Tensor]:
        hm, reg = outputs["heatmap"].float(), outputs["reg"].float()
        _bsz, _k, h, w = hm.shape
        heat_l, reg_l, facing_l = [], [], []
        frames = batch.box_frames()  # frames without box annotations: no target, not even background
        for i in frames:
            heat, cells, target, _lab, objects = self.targets(batch.boxes[i].float(), batch.box_labels[i], h, w)
            p = torch.sigmoid(hm[i]).clamp(1e-4, 1 - 1e-4)
            pos = heat.eq(1).float()
            pos_l = -(torch.log(p) * (1 - p) ** 2 * pos).sum()
            neg_l = -(torch.log(1 - p) * p**2 * (1 - heat) ** 4 * (1 - pos)).sum()
            n = max(int(pos.sum()), 1)
            heat_l.append((pos_l + neg_l) / n)
            if cells.numel():
                # neighbouring boxes may share cells: index_select keeps the backward reproducible
                pred = reg[i].reshape(8, h * w).index_select(1, cells).T
                reg_l.append(F.l1_loss(pred, target, reduction="sum") / cells.numel())
                facing_l.append(F.softplus(-self.facing_score(outputs["shared"][i], objects)).mean())
        zero = zero_loss(reg)
        n = max(len(frames), 1)
        return {"heatmap": (sum(heat_l) if heat_l else zero_loss(hm)) / n, "reg": (sum(reg_l) if reg_l else zero) / n,
                "facing": (sum(facing_l) if facing_l else zero) / n}

    def total_loss(self, parts) -> Tensor:
        wh, wr, wd = self.loss_weights
        return wh * parts["heatmap"] + wr * parts["reg"] + wd * parts["facing"]

    @torch.no_grad()
    def decode(self, outputs: dict[str, Tensor], batch: Batch) -> list[dict[str, Tensor]]:
        """Per frame: ``boxes`` (M, 7), ``scores`` (M,), ``labels`` (M,), ranked by score."""
        hm = torch.sigmoid(outputs["heatmap"].float())
        reg = outputs["reg"].float()
        bsz, _k, h, w = hm.shape
        peaks = hm * (F.max_pool2d(hm, 3, stride=1, padding=1) == hm)
        cx, cy = self._cells(h, w)
        x0, y0 = self.point_cloud_range[0], self.point_cloud_range[1]
        out = []
        for i in range(bsz):
            flat = peaks[i].reshape(-1)
            scores, idx = torch.topk(flat, min(self.max_peaks, flat.numel()))
            labels = torch.div(idx, h * w, rounding_mode="floor")
            cell = idx % (h * w)
            r = reg[i].reshape(8, h * w)[:, cell].T
            row, col = torch.div(cell, w, rounding_mode="floor"), cell % w
            size = torch.exp(r[:, 3:6].clamp(-self.max_log_size, self.max_log_size)) * self.prior_size[labels]
            boxes = torch.stack([x0 + (col + r[:, 0]) * cx, y0 + (row + r[:, 1]) * cy, r[:, 2] + self.prior_z[labels],
                                 *size.unbind(1), torch.atan2(r[:, 6], r[:, 7]) / 2], dim=1)
            # the axis, turned by pi where the box's rear end looks more like a front than its front
            # (postprocess brings every heading into [-pi, pi))
            boxes[:, 6] += math.pi * (self.facing_score(outputs["shared"][i], boxes) < 0)
            out.append(self.postprocess(boxes, scores, labels))
        return out
