"""Sparse -> dense conversions: the full grid, BEV height compression, pillar scatter and
BEV neighbourhood minima; and :class:`FoldingSequential`, the dense 2D layers' inference path."""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mtlfw.ops.conv import autocast_dtype, tracing_graph, version_key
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
    The map is laid out channels_last (NHWC memory, the layout oneDNN's convolutions run
    fastest on): the features are scattered straight into it, where the dense grid's
    (B, C, D, H, W) permutation and a conversion to channels_last after it cost two copies of
    the map (7 ms of a 74 ms bf16 paper-config backbone). Values, shape and gradient are those
    of ``to_dense(x).view(B, C * D, H, W)``.
    """
    b = x.batch_size
    d, h, w = x.spatial_shape
    c = x.features.shape[1]
    idx = x.indices.long()
    pixel = (idx[:, 0] * h + idx[:, 2]) * w + idx[:, 3]
    if tracing():  # exporters: one out-of-place scatter of rows (an in-place write through a permuted view
        # does not survive every exporter), then the same (B, C*D, H, W) layout
        rows = x.features.new_zeros(b * h * w * d, c).index_put((pixel * d + idx[:, 1],), x.features)
        return rows.view(b, h, w, d, c).transpose(3, 4).reshape(b, h, w, c * d).permute(0, 3, 1, 2)
    grid = x.features.new_zeros(b * h * w, c, d)
    # (D, B*H*W, C) view of the grid: each site writes its C features at (its z, its pixel)
    grid.permute(2, 0, 1).index_put_((idx[:, 1], pixel), x.features)
    return grid.view(b, h, w, c * d).permute(0, 3, 1, 2)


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


def fuse_conv_bn(w: Tensor, b: Tensor | None, bn: nn.BatchNorm2d, transpose: bool = False) -> tuple[Tensor, Tensor]:
    """The weight and bias of ``bn(conv(x))`` for an eval-mode ``bn``: the arithmetic of
    :func:`torch.nn.utils.fusion.fuse_conv_bn_weights` (the same numbers), as plain tensors
    rather than new ``nn.Parameter`` objects, which ``torch.compile`` cannot build in a graph."""
    mean, var = bn.running_mean, bn.running_var
    if b is None:
        b = torch.zeros_like(mean)
    gamma = torch.ones_like(mean) if bn.weight is None else bn.weight.detach()
    beta = torch.zeros_like(mean) if bn.bias is None else bn.bias.detach()
    rsqrt = torch.rsqrt(var + bn.eps)
    shape = [1, -1] + [1] * (w.dim() - 2) if transpose else [-1, 1] + [1] * (w.dim() - 2)
    return (w * (gamma * rsqrt).reshape(shape)).to(w.dtype), ((b - mean) * rsqrt * gamma + beta).to(b.dtype)


class FoldingSequential(nn.Sequential):
    """``nn.Sequential`` whose inference folds each eval-mode BatchNorm2d into the Conv2d or
    ConvTranspose2d before it (and applies the ReLU after it in place), so a conv + BN + ReLU is
    one convolution and one pass over its output instead of three. The dense counterpart of
    :class:`~mtlfw.ops.SparseSequential`'s fused path; the same parameters and state-dict keys as
    ``nn.Sequential``, and in training (or with autograd recording) exactly ``nn.Sequential``.

    The folded weights are kept, in the dtype the convolution computes in (the autocast dtype
    when autocast is on) and, on the CPU, channels_last (the layout oneDNN's convolutions run
    fastest on), until a parameter or running statistic changes (tensor version counters), one
    set per dtype and device (a model run in fp32 and bf16 by turns folds each once)."""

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
        trace = tracing_graph()  # under torch.compile / torch.export: computed in the graph, not cached
        if not trace:
            tensors = [conv.weight, conv.bias, bn.weight, bn.bias, bn.running_mean, bn.running_var]
            slot, key = (i, dt, x.device), version_key(tensors)
            hit = self.__dict__.setdefault("_fold_cache", {}).get(slot)
            if hit is not None and hit[0] == key:
                return hit[1], hit[2]
        w, b = fuse_conv_bn(conv.weight.detach(), None if conv.bias is None else conv.bias.detach(), bn,
                            transpose=type(conv) is nn.ConvTranspose2d)
        w, b = w.to(device=x.device, dtype=dt), b.to(device=x.device, dtype=dt)
        if x.device.type == "cpu":
            w = w.contiguous(memory_format=torch.channels_last)
        if not trace:
            self._fold_cache[slot] = (key, w, b)
        return w, b


__all__ = ["FoldingSequential", "height_compression", "pillar_scatter", "sample_bev", "to_dense"]


def sample_bev(bev: Tensor, indices: Tensor, stride: float) -> Tensor:
    """(N, C): the BEV map ``bev`` (B, C, H, W) read at the bird's-eye-view position of each
    sparse site ``indices`` (N, 4) int (batch, z, y, x), bilinearly between cell centres.

    ``stride``: the map's cell in input voxels. Site (y, x) lies at (y / stride, x / stride)
    in map cells, the centre of cell j being site j * stride (as a stack of stride-2,
    padding-1 convolutions places it); sites beyond the outer cell centres take the edge
    cells. Differentiable in ``bev``; any device and float dtype (computed in fp32 at least,
    returned in ``bev``'s dtype).

    The interpolation is one sparse (N x B*H*W, four weights a row) times dense product: on
    the CPU 4-5x faster than ``grid_sample`` forward and backward (60k sites, 64 channels).
    """
    if bev.ndim != 4 or indices.ndim != 2 or indices.shape[1] != 4:
        raise ValueError(f"sample_bev: expected bev (B, C, H, W) and indices (N, 4) (batch, z, y, x), got "
                         f"{tuple(bev.shape)} and {tuple(indices.shape)}")
    if not stride > 0:
        raise ValueError(f"sample_bev: stride must be > 0, got {stride}")
    b, c, h, w = bev.shape
    n = indices.shape[0]
    if n == 0:
        return bev.new_zeros(0, c)
    traced = tracing() or tracing_graph()  # exporters and torch.compile: standard ops, no host sync
    if not traced:
        lo, hi = torch.stack(torch.aminmax(indices[:, 0])).tolist()  # one device sync
        if lo < 0 or hi >= b:
            raise ValueError(f"sample_bev: site batch indices span [{lo}, {hi}], the map holds {b} frames")
    if h < 2 or w < 2:  # two cells a side, so that every site has four neighbours
        bev = F.pad(bev, (0, max(0, 2 - w), 0, max(0, 2 - h)), mode="replicate")
        h, w = bev.shape[2:]
    dtype = torch.float64 if bev.dtype == torch.float64 else torch.float32
    v = (indices[:, 2].to(dtype) / stride).clamp(0, h - 1)
    u = (indices[:, 3].to(dtype) / stride).clamp(0, w - 1)
    v0, u0 = v.floor().clamp(max=h - 2), u.floor().clamp(max=w - 2)
    fv, fu = v - v0, u - u0
    base = (indices[:, 0].long() * h + v0.long()) * w + u0.long()
    cols = torch.stack([base, base + 1, base + w, base + w + 1], dim=1).reshape(-1)
    vals = torch.stack([(1 - fv) * (1 - fu), (1 - fv) * fu, fv * (1 - fu), fv * fu], dim=1).reshape(-1)
    flat = bev.permute(0, 2, 3, 1).reshape(b * h * w, c).to(dtype)
    if traced:  # the four corners gathered and weighted (standard ops, no sparse tensor)
        corners = flat[cols].view(n, 4, c) * vals.view(n, 4, 1)
        return corners.sum(dim=1).to(bev.dtype)
    rows = torch.arange(0, 4 * n + 1, 4, device=indices.device)
    with warnings.catch_warnings():  # torch calls its sparse CSR support beta; the product is exact
        warnings.filterwarnings("ignore", "Sparse CSR tensor support is in beta", UserWarning)
        interp = torch.sparse_csr_tensor(rows, cols, vals, (n, b * h * w), check_invariants=False)
    with torch.autocast(device_type=bev.device.type, enabled=False):  # the sparse product has no bf16 kernel
        return (interp @ flat).to(bev.dtype)


def tracing() -> bool:
    """Whether the code runs under an exporter's trace (ONNX, TorchScript, torch.export): the
    ops then take their paths of standard operations with shapes known ahead."""
    return bool(torch.jit.is_tracing() or torch.onnx.is_in_onnx_export() or torch.compiler.is_exporting())


@torch.no_grad()
def lowest_in_neighbourhood(xyz: Tensor, batch_idx: Tensor, cell: float, windows: Sequence[int],
                            extent: Sequence[float] | None = None) -> Tensor:
    """(N, len(windows)): for each row, the lowest z of the rows of its frame whose BEV cell
    (``cell`` metres square, on x, y) lies in the k x k cells centred on its own, k in ``windows``
    (odd). A row's own cell always holds it, so every value is finite and <= its own z.

    ``extent``: (x_min, y_min, x_max, y_max) metres that hold every row, for one frame: the grid
    is then that extent's, of a size known ahead (what an exporter needs), with the same results.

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
    if extent is None:  # the grid the rows span
        ij = torch.floor(xyz[:, :2] / cell).long()
        ij = ij - ij.min(dim=0).values
        w, h = (int(v) + 1 for v in ij.max(dim=0).values)
        b = int(batch_idx.max()) + 1
        key = (batch_idx.long() * h + ij[:, 1]) * w + ij[:, 0]
    else:  # one frame on the extent's grid: the same absolute floor(x / cell) cells, a size known ahead
        x0, y0 = math.floor(extent[0] / cell), math.floor(extent[1] / cell)
        w, h, b = math.floor(extent[2] / cell) - x0 + 1, math.floor(extent[3] / cell) - y0 + 1, 1
        ij = torch.floor(xyz[:, :2] / cell).long() - torch.tensor([x0, y0], device=xyz.device)
        key = ij[:, 1].clamp(0, h - 1) * w + ij[:, 0].clamp(0, w - 1)
    z = xyz[:, 2].float()
    grid = torch.full((b * h * w,), float("inf"), dtype=z.dtype, device=z.device)
    grid = grid.scatter_reduce(0, key, z, reduce="amin", include_self=True).view(b, 1, h, w)
    out = []
    for k in windows:
        m = grid if k == 1 else -F.max_pool2d(-grid, k, stride=1, padding=k // 2)
        out.append(m.reshape(-1)[key])
    return torch.stack(out, dim=1).to(xyz.dtype)
