"""Sparse -> dense conversions: the full grid, BEV height compression, pillar scatter and
BEV neighbourhood minima; and :class:`FoldingSequential`, the dense 2D layers' inference path."""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mtlfw.ops.conv import autocast_dtype, version_key
from mtlfw.ops.sparse_tensor import SparseTensor


def to_dense(x: SparseTensor) -> Tensor:
    """(B, C, D, H, W) zero-filled grid with the active sites' features; differentiable."""
    b = x.batch_size
    d, h, w = x.spatial_shape
    c = x.features.shape[1]
    idx = x.indices.long()
    flat = x.features.new_zeros(b * d * h * w, c)
    keys = ((idx[:, 0] * d + idx[:, 1]) * h + idx[:, 2]) * w + idx[:, 3]
    flat = flat.index_copy(0, keys, x.features)
    return flat.view(b, d, h, w, c).permute(0, 4, 1, 2, 3).contiguous()


def height_compression(x: SparseTensor) -> Tensor:
    """BEV map (B, C*D, H, W): the dense grid with channels and height folded together.

    Channel ``c * D + z`` holds channel c at height slice z, as OpenPCDet's HeightCompression.
    """
    dense = to_dense(x)
    b, c, d, h, w = dense.shape
    return dense.view(b, c * d, h, w)


def pillar_scatter(features: Tensor, coords: Tensor, batch_size: int, bev_shape: Sequence[int]) -> Tensor:
    """Scatter pillar features onto a dense BEV canvas.

    Args:
        features: (P, C) one row per pillar.
        coords: (P, 3) int (batch, y, x) or (P, 4) int (batch, z, y, x) with z ignored.
        batch_size: B.
        bev_shape: (H, W) of the canvas.
    Returns:
        (B, C, H, W); cells without a pillar are zero. Differentiable in ``features``.
    """
    if features.ndim != 2 or coords.ndim != 2 or coords.shape[0] != features.shape[0] or coords.shape[1] not in (3, 4):
        raise ValueError(
            f"pillar_scatter: expected features (P, C) and coords (P, 3|4), got {tuple(features.shape)} and {tuple(coords.shape)}"
        )
    h, w = (int(s) for s in bev_shape)
    c = coords.long()
    b, y, x = c[:, 0], c[:, -2], c[:, -1]
    if c.shape[0] and (
        b.min() < 0 or b.max() >= batch_size or y.min() < 0 or y.max() >= h or x.min() < 0 or x.max() >= w
    ):
        raise ValueError(
            f"pillar_scatter: coords outside the canvas: batch in [{int(b.min())}, {int(b.max())}] (B={batch_size}), "
            f"y in [{int(y.min())}, {int(y.max())}] (H={h}), x in [{int(x.min())}, {int(x.max())}] (W={w})"
        )
    keys = (b * h + y) * w + x
    if keys.numel() and torch.unique(keys).numel() != keys.numel():
        raise ValueError("pillar_scatter: two pillars share one (batch, y, x) cell; pillars must be unique")
    canvas = features.new_zeros(batch_size * h * w, features.shape[1])
    canvas = canvas.index_copy(0, keys, features)
    return canvas.view(batch_size, h, w, -1).permute(0, 3, 1, 2).contiguous()


class FoldingSequential(nn.Sequential):
    """``nn.Sequential`` whose inference folds each eval-mode BatchNorm2d into the Conv2d or
    ConvTranspose2d before it (and applies the ReLU after it in place), so a conv + BN + ReLU is
    one convolution and one pass over its output instead of three. The dense counterpart of
    :class:`~mtlfw.ops.SparseSequential`'s fused path; the same parameters and state-dict keys as
    ``nn.Sequential``, and in training (or with autograd recording) exactly ``nn.Sequential``.

    The folded weights are kept, in the dtype the convolution computes in (the autocast dtype
    when autocast is on) and, on the CPU, channels_last (the layout oneDNN's convolutions run
    fastest on), until a parameter or running statistic changes (tensor version counters)."""

    def forward(self, x: Tensor) -> Tensor:  # type: ignore[override]
        if self.training or torch.is_grad_enabled():
            return super().forward(x)
        mods = list(self)
        i = 0
        while i < len(mods):
            m = mods[i]
            bn = mods[i + 1] if i + 1 < len(mods) else None
            if type(m) in (nn.Conv2d, nn.ConvTranspose2d) and type(bn) is nn.BatchNorm2d and not bn.training \
                    and bn.running_var is not None and m.padding_mode == "zeros" and (type(m) is nn.Conv2d or m.output_padding == (0, 0)):
                w, b = self._folded(i, m, bn, x)
                x = x.to(w.dtype)
                if type(m) is nn.Conv2d:
                    x = F.conv2d(x, w, b, m.stride, m.padding, m.dilation, m.groups)
                else:
                    x = F.conv_transpose2d(x, w, b, m.stride, m.padding, 0, m.groups, m.dilation)
                i += 2
                if i < len(mods) and type(mods[i]) is nn.ReLU:
                    x = torch.relu_(x)
                    i += 1
                continue
            x = m(x)
            i += 1
        return x

    def _folded(self, i: int, conv: nn.Module, bn: nn.BatchNorm2d, x: Tensor) -> tuple[Tensor, Tensor]:
        dt = autocast_dtype(x.device) or x.dtype
        tensors = [conv.weight, conv.bias, bn.weight, bn.bias, bn.running_mean, bn.running_var]
        key = (dt, x.device, *version_key(tensors))
        cache = self.__dict__.setdefault("_fold_cache", {})
        hit = cache.get(i)
        if hit is None or hit[0] != key:
            w, b = torch.nn.utils.fusion.fuse_conv_bn_weights(
                conv.weight.detach(), None if conv.bias is None else conv.bias.detach(), bn.running_mean, bn.running_var,
                bn.eps, None if bn.weight is None else bn.weight.detach(), None if bn.bias is None else bn.bias.detach(),
                transpose=type(conv) is nn.ConvTranspose2d)
            w, b = w.detach().to(device=x.device, dtype=dt), b.detach().to(device=x.device, dtype=dt)
            if x.device.type == "cpu":
                w = w.contiguous(memory_format=torch.channels_last)
            hit = cache[i] = (key, w, b)
        return hit[1], hit[2]


__all__ = ["FoldingSequential", "height_compression", "pillar_scatter", "to_dense"]


@torch.no_grad()
def lowest_in_neighbourhood(xyz: Tensor, batch_idx: Tensor, cell: float, windows: Sequence[int]) -> Tensor:
    """(N, len(windows)): for each row, the lowest z of the rows of its frame whose BEV cell
    (``cell`` metres square, on x, y) lies in the k x k cells centred on its own, k in ``windows``
    (odd). A row's own cell always holds it, so every value is finite and <= its own z.

    The lowest return around a point is the classic local ground estimate of LiDAR ground
    filtering; here it gives a ground-height head translation-invariant references."""
    if xyz.ndim != 2 or xyz.shape[1] < 3 or batch_idx.shape != (xyz.shape[0],):
        raise ValueError(f"lowest_in_neighbourhood: expected xyz (N, >=3) and batch_idx (N,), got {tuple(xyz.shape)} "
                         f"and {tuple(batch_idx.shape)}")
    if any(k < 1 or k % 2 == 0 for k in windows):
        raise ValueError(f"lowest_in_neighbourhood: windows must be odd and >= 1, got {list(windows)}")
    n = xyz.shape[0]
    if n == 0:
        return xyz.new_zeros(0, len(windows))
    ij = torch.floor(xyz[:, :2] / cell).long()
    ij = ij - ij.min(dim=0).values
    w, h = (int(v) + 1 for v in ij.max(dim=0).values)
    b = int(batch_idx.max()) + 1
    key = (batch_idx.long() * h + ij[:, 1]) * w + ij[:, 0]
    z = xyz[:, 2].float()
    grid = torch.full((b * h * w,), float("inf"), dtype=z.dtype, device=z.device)
    grid = grid.scatter_reduce(0, key, z, reduce="amin", include_self=True).view(b, 1, h, w)
    out = []
    for k in windows:
        m = grid if k == 1 else -F.max_pool2d(-grid, k, stride=1, padding=k // 2)
        out.append(m.view(-1)[key])
    return torch.stack(out, dim=1).to(xyz.dtype)
