"""PointPillars-style backbone: a PointNet over pillars, scattered to a BEV canvas, and a 2D
conv backbone (Lang et al. 2019, as OpenPCDet's PointPillar)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

from mtlfw import ops
from mtlfw.backbones.base import Backbone, BackboneSpec, Features, FeatureSpec
from mtlfw.backbones.bev2d import BEVBackbone2D
from mtlfw.data.batch import Batch
from mtlfw.ops.voxelize import grid_cells
from mtlfw.registry import BACKBONES


@BACKBONES.register("pointpillars")
class PointPillars(Backbone):
    """Points -> pillars of ``pillar_size`` (x, y) over ``point_cloud_range`` -> per point the
    augmented features (x, y, z, r, offsets to the pillar's point mean, offsets to the pillar
    centre) -> Linear + BN + ReLU -> max over each pillar's points -> scatter to a (64, H, W)
    canvas -> 2D backbone (layers 3/5/5 at strides 2/2/2 to 64/128/256 channels, upsampled
    by 1/2/4 to 128 each: 384 channels at half the pillar resolution).

    Reads the batch's raw points (not its voxel tensor) and outputs ``bev``; its BEV map is
    final, so a detection head on it adds no 2D backbone of its own.
    """

    def __init__(self, point_cloud_range: Sequence[float], pillar_size: Sequence[float] = (0.2, 0.2),
                 in_channels: int = 4, pfn_channels: int = 64, layer_nums: Sequence[int] = (3, 5, 5),
                 strides: Sequence[int] = (2, 2, 2), filters: Sequence[int] = (64, 128, 256),
                 upsample_strides: Sequence[int] = (1, 2, 4), upsample_filters: Sequence[int] = (128, 128, 128),
                 bn_momentum: float = 0.1) -> None:
        super().__init__()
        self.pcr = tuple(float(v) for v in point_cloud_range)
        self.pillar_size = (float(pillar_size[0]), float(pillar_size[1]))
        nx, ny = grid_cells(self.pcr, self.pillar_size)
        self.grid = (ny, nx)  # (H: y, W: x)
        self.in_channels = in_channels
        self.pfn = nn.Linear(in_channels + 5, pfn_channels, bias=False)
        self.pfn_bn = nn.BatchNorm1d(pfn_channels, eps=1e-3, momentum=bn_momentum)
        self.pfn_channels = pfn_channels
        self.bev2d = BEVBackbone2D(pfn_channels, layer_nums, strides, filters, upsample_strides, upsample_filters, bn_momentum)
        step = math.prod(strides)
        if self.grid[0] % step or self.grid[1] % step:
            raise ValueError(
                f"pointpillars: the pillar grid {self.grid} (H along y, W along x) of range {list(self.pcr)} at pillar "
                f"size {list(self.pillar_size)} must be divisible by the 2D backbone's stride {step}; pick a pillar size "
                f"or range whose cell counts are multiples of {step}"
            )
        self.bev_out_channels = self.bev2d.out_channels
        self.bev_stride = self.bev2d.out_stride

    def output_shape(self) -> BackboneSpec:
        return BackboneSpec(bev=FeatureSpec(self.bev_out_channels, self.bev_stride), bev_is_final=True)

    def forward(self, batch: Batch) -> Features:
        pts = batch.points
        if pts.shape[1] < self.in_channels:
            raise ValueError(f"pointpillars: points have {pts.shape[1]} channels, in_channels={self.in_channels}")
        pts = pts[:, : self.in_channels]
        x0, y0, z0, x1, y1, z1 = self.pcr
        h, w = self.grid
        inside = (pts[:, 0] >= x0) & (pts[:, 0] < x1) & (pts[:, 1] >= y0) & (pts[:, 1] < y1) & (pts[:, 2] >= z0) & (pts[:, 2] < z1)
        pts, bidx = pts[inside], batch.point_batch[inside]
        ix = ((pts[:, 0] - x0) / self.pillar_size[0]).long().clamp(0, w - 1)
        iy = ((pts[:, 1] - y0) / self.pillar_size[1]).long().clamp(0, h - 1)
        key = (bidx * h + iy) * w + ix
        uniq, inv = torch.unique(key, return_inverse=True)
        n_p = uniq.numel()
        cnt = torch.zeros(n_p, device=pts.device).index_add_(0, inv, torch.ones_like(inv, dtype=pts.dtype))
        mean = torch.zeros(n_p, 3, device=pts.device, dtype=pts.dtype).index_add_(0, inv, pts[:, :3]) / cnt.clamp(min=1)[:, None]
        cx = x0 + (ix.to(pts.dtype) + 0.5) * self.pillar_size[0]
        cy = y0 + (iy.to(pts.dtype) + 0.5) * self.pillar_size[1]
        feats = torch.cat([pts, pts[:, :3] - mean[inv], (pts[:, 0] - cx)[:, None], (pts[:, 1] - cy)[:, None]], dim=1)
        f = torch.relu(self.pfn_bn(self.pfn(feats)))
        pillar = torch.full((n_p, self.pfn_channels), float("-inf"), device=pts.device, dtype=f.dtype)
        pillar = pillar.scatter_reduce(0, inv[:, None].expand_as(f), f, reduce="amax", include_self=True)
        r = uniq
        px = r % w
        r = r // w
        py = r % h
        pb = r // h
        canvas = ops.pillar_scatter(pillar, torch.stack([pb, py, px], 1), batch.batch_size, (h, w))
        return Features(bev=self.bev2d(canvas))
