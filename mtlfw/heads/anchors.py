"""Anchors, target assignment and residual box coding for BEV anchor heads (as OpenPCDet's
AnchorGenerator, AxisAlignedTargetAssigner with rotated BEV IoU, and ResidualCoder)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from mtlfw.geometry.iou import box_iou_bev_paired

DIR_OFFSET = math.pi / 4  # direction bins split at yaw = pi/4 (mod pi), as OpenPCDet


def limit_period(val: Tensor, offset: float = 0.5, period: float = math.pi) -> Tensor:
    return val - torch.floor(val / period + offset) * period


@dataclass(frozen=True)
class AnchorSpec:
    """One class's anchors: size (l, w, h), centre height z and yaw angles."""

    size: tuple[float, float, float]
    z: float
    rotations: tuple[float, ...] = (0.0, math.pi / 2)


def make_anchors(specs: Sequence[AnchorSpec], bev_shape: tuple[int, int], point_cloud_range: Sequence[float],
                 device: torch.device | str = "cpu") -> Tensor:
    """Anchors for every BEV cell: (H, W, A, 7) with A = sum of rotations over classes,
    ordered class-major then rotation. H runs along y, W along x, as the BEV map's axes.

    Cell i's anchors sit at ``min + i * stride``: a strided sparse conv's output i is centred
    on input 2i, so after the encoder a BEV cell is centred on voxel ``stride_cells * i`` (the
    OpenPCDet convention, not the cell's geometric middle)."""
    h, w = bev_shape
    x0, y0, _, x1, y1, _ = (float(v) for v in point_cloud_range)
    xs = x0 + torch.arange(w, device=device, dtype=torch.float32) * (x1 - x0) / w
    ys = y0 + torch.arange(h, device=device, dtype=torch.float32) * (y1 - y0) / h
    yy, xx = torch.meshgrid(ys, xs, indexing="ij")
    out = []
    for spec in specs:
        for rot in spec.rotations:
            a = torch.empty(h, w, 7, device=device)
            a[..., 0], a[..., 1], a[..., 2] = xx, yy, spec.z
            a[..., 3], a[..., 4], a[..., 5] = spec.size
            a[..., 6] = rot
            out.append(a)
    return torch.stack(out, dim=2)


def class_of_anchor(specs: Sequence[AnchorSpec]) -> Tensor:
    """(A,) class index of each anchor slot."""
    return torch.tensor([c for c, s in enumerate(specs) for _ in s.rotations], dtype=torch.long)


def encode_boxes(boxes: Tensor, anchors: Tensor) -> Tensor:
    """Residuals (dx/d, dy/d, dz/h_a, log l, log w, log h, dyaw) with d the anchor's BEV diagonal."""
    diag = torch.sqrt(anchors[:, 3] ** 2 + anchors[:, 4] ** 2)
    return torch.stack([
        (boxes[:, 0] - anchors[:, 0]) / diag, (boxes[:, 1] - anchors[:, 1]) / diag, (boxes[:, 2] - anchors[:, 2]) / anchors[:, 5],
        torch.log(boxes[:, 3] / anchors[:, 3]), torch.log(boxes[:, 4] / anchors[:, 4]), torch.log(boxes[:, 5] / anchors[:, 5]),
        boxes[:, 6] - anchors[:, 6],
    ], dim=1)


def decode_boxes(codes: Tensor, anchors: Tensor, max_log_size: float | None = None) -> Tensor:
    """Inverse of :func:`encode_boxes`. ``max_log_size``: the size residuals are clamped to
    ``[-max_log_size, max_log_size]`` first, so a decoded box is at most ``exp(max_log_size)``
    times larger or smaller than its anchor on each axis (an untrained head's residuals
    would otherwise give boxes of 10^9 m)."""
    diag = torch.sqrt(anchors[:, 3] ** 2 + anchors[:, 4] ** 2)
    size = codes[:, 3:6] if max_log_size is None else codes[:, 3:6].clamp(-max_log_size, max_log_size)
    return torch.stack([
        codes[:, 0] * diag + anchors[:, 0], codes[:, 1] * diag + anchors[:, 1], codes[:, 2] * anchors[:, 5] + anchors[:, 2],
        torch.exp(size[:, 0]) * anchors[:, 3], torch.exp(size[:, 1]) * anchors[:, 4], torch.exp(size[:, 2]) * anchors[:, 5],
        codes[:, 6] + anchors[:, 6],
    ], dim=1)


def direction_target(yaw: Tensor) -> Tensor:
    """Direction bin (0/1) of a heading: which half-turn it lies in, split at DIR_OFFSET."""
    return torch.floor(limit_period(yaw - DIR_OFFSET, 0.0, 2 * math.pi) / math.pi).long().clamp(0, 1)


def apply_direction(yaw: Tensor, dir_bin: Tensor) -> Tensor:
    """Heading from a yaw known up to pi and its direction bin."""
    return limit_period(yaw - DIR_OFFSET, 0.0, math.pi) + DIR_OFFSET + math.pi * dir_bin.to(yaw.dtype)


@dataclass
class Targets:
    labels: Tensor  # (N,) class + 1 for positives, 0 negatives, -1 ignored
    box_codes: Tensor  # (N, 7) residuals (rows of non-positives are zero)
    dir_bins: Tensor  # (N,) direction bin of the matched box
    matched: Tensor  # (N,) index of the matched ground-truth box, -1 where none


def assign_targets(anchors: Tensor, anchor_cls: Tensor, gt_boxes: Tensor, gt_labels: Tensor,
                   thresholds: Mapping[int, tuple[float, float]]) -> Targets:
    """Per class: anchors with BEV IoU >= matched are positive, < unmatched negative, others
    ignored; each box's best anchor(s) are positive too (forced match, when the IoU > 0).

    anchors (N, 7), anchor_cls (N,), gt (G, 7) and (G,); thresholds: class -> (matched, unmatched).
    IoU is computed only for anchor/box pairs whose centres are close enough to overlap.
    """
    n = anchors.shape[0]
    labels = torch.zeros(n, dtype=torch.long, device=anchors.device)
    matched = torch.full((n,), -1, dtype=torch.long, device=anchors.device)
    best_iou = torch.zeros(n, dtype=anchors.dtype, device=anchors.device)
    for c, (t_pos, t_neg) in thresholds.items():
        a_idx = torch.nonzero(anchor_cls == c).squeeze(1)
        g_idx = torch.nonzero(gt_labels == c).squeeze(1)
        if g_idx.numel() == 0 or a_idx.numel() == 0:
            continue
        a, g = anchors[a_idx], gt_boxes[g_idx]
        reach = (torch.linalg.norm(a[:, 3:5], dim=1)[:, None] + torch.linalg.norm(g[:, 3:5], dim=1)[None]) / 2
        dist = torch.cdist(a[:, :2], g[:, :2])
        ai, gi = torch.nonzero(dist < reach, as_tuple=True)
        iou = torch.zeros(a.shape[0], g.shape[0], dtype=anchors.dtype, device=anchors.device)
        if ai.numel():
            iou[ai, gi] = box_iou_bev_paired(a[ai], g[gi])
        a_max, a_arg = iou.max(dim=1)
        g_max = iou.max(dim=0).values
        forced = (iou == g_max[None]) & (g_max[None] > 0)
        f_anchor, f_gt = torch.nonzero(forced, as_tuple=True)
        pos = a_max >= t_pos
        arg = a_arg.clone()
        pos[f_anchor] = True
        arg[f_anchor] = f_gt
        neg = (a_max < t_neg) & ~pos
        ign = ~pos & ~neg
        labels[a_idx[pos]] = c + 1
        labels[a_idx[ign]] = -1
        matched[a_idx[pos]] = g_idx[arg[pos]]
        best_iou[a_idx] = a_max
    codes = torch.zeros(n, 7, dtype=anchors.dtype, device=anchors.device)
    dirs = torch.zeros(n, dtype=torch.long, device=anchors.device)
    p = labels > 0
    if bool(p.any()):
        gb = gt_boxes[matched[p]]
        codes[p] = encode_boxes(gb, anchors[p])
        dirs[p] = direction_target(gb[:, 6])
    return Targets(labels, codes, dirs, matched)
