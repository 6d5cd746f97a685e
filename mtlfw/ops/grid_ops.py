"""Sparse convolutions in standard tensor operations only, for exporters (ONNX, torch.export).

The same layers as :mod:`mtlfw.ops` (``SubMConv3d``, ``SparseConv3d``, ``SparseInverseConv3d``,
``SparseSequential``, ``SparseConvTensor``; spconv's names and weight layout), computing the same
numbers, but every kernel map is built inside the graph from the voxel coordinates by dense-grid
lookups: the sites' rows are scattered into a grid of the layer's spatial shape (ScatterND), each
output's neighbour at each offset is read back from it (Gather), and a convolution is one gather
of the neighbours' features and one matrix product. No sort, hash or compiled kernel, so a
network built on this namespace (``UNet3D(sparse_ops=mtlfw.ops.grid_ops)``, the same weights)
traces into one ONNX graph with a dynamic number of voxels.

Memory: a grid of int64 per resolution (B * D * H * W); the gathered neighbours (M, K, C_in) per
layer. Meant for inference of one frame at a time.
"""

from __future__ import annotations

import itertools
import math
from typing import Any

import torch
from torch import Tensor, nn

from mtlfw.ops.kernel_map import _triple, conv_output_shape


def _offsets(kernel_size: tuple[int, int, int]) -> list[tuple[int, int, int]]:
    return list(itertools.product(*(range(k) for k in kernel_size)))


def _keys(idx: Tensor, shape: tuple[int, int, int]) -> Tensor:
    d, h, w = shape
    return ((idx[:, 0] * d + idx[:, 1]) * h + idx[:, 2]) * w + idx[:, 3]


def _grid(keys: Tensor, size: int, missing: Tensor) -> Tensor:
    """A flat grid of ``size`` cells holding each site's row at its key, ``missing`` elsewhere
    (the grid has one more cell, the last, for out-of-grid queries)."""
    n = keys.shape[0]
    grid = missing.expand(size + 1).clone()
    return grid.scatter(0, keys, torch.arange(n, device=keys.device, dtype=torch.long))


class SparseConvTensor:
    """Features (N, C) on sites ``indices`` (N, 4) int (batch, z, y, x) of a (D, H, W) grid; kernel
    maps cached by ``indice_key`` in ``indice_dict`` (shared along the network, as spconv's)."""

    def __init__(self, features: Tensor, indices: Tensor, spatial_shape, batch_size: int, indice_dict=None) -> None:
        self.features = features
        self.indices = indices
        self.spatial_shape = tuple(int(s) for s in spatial_shape)
        self.batch_size = int(batch_size)
        self.indice_dict: dict[Any, Any] = {} if indice_dict is None else indice_dict

    def replace_feature(self, features: Tensor) -> SparseConvTensor:
        return SparseConvTensor(features, self.indices, self.spatial_shape, self.batch_size, self.indice_dict)


class _Map:
    """A gather table (N_out, K) of input rows (N_in: none) and, for an inverse, its transpose."""

    def __init__(self, table: Tensor, table_t: Tensor | None, in_indices: Tensor, out_indices: Tensor,
                 in_shape, out_shape, kernel_size, subm: bool) -> None:
        self.table, self.table_t = table, table_t
        self.in_indices, self.out_indices = in_indices, out_indices
        self.in_shape, self.out_shape = in_shape, out_shape
        self.kernel_size, self.subm = kernel_size, subm


def _offset_tensor(kernel_size, device) -> Tensor:
    return torch.tensor(_offsets(kernel_size), dtype=torch.long, device=device)  # (K, 3) in [0, k)


def subm_map(indices: Tensor, shape: tuple[int, int, int], batch_size: int, kernel_size) -> _Map:
    """Output j's input at offset k: the site at p_j + (offset_k - centre), or none (N)."""
    idx = indices.long()
    n = idx.shape[0]
    size = batch_size * math.prod(shape)
    none = torch.full((1,), 0, dtype=torch.long, device=idx.device) + n
    grid = _grid(_keys(idx, shape), size, none)
    centre = torch.tensor([k // 2 for k in kernel_size], dtype=torch.long, device=idx.device)
    q = idx[:, None, 1:] + (_offset_tensor(kernel_size, idx.device) - centre)  # (N, K, 3)
    ok = ((q >= 0) & (q < torch.tensor(shape, device=idx.device))).all(dim=2)
    d, h, w = shape
    key = ((idx[:, None, 0] * d + q[..., 0]) * h + q[..., 1]) * w + q[..., 2]
    key = torch.where(ok, key, torch.full_like(key, size))
    return _Map(grid[key], None, indices, indices, shape, shape, kernel_size, True)


def conv_map(indices: Tensor, shape: tuple[int, int, int], batch_size: int, kernel_size, stride, padding) -> _Map:
    """A strided map: the output sites (every grid position an input reaches, in (batch, z, y, x)
    key order, as :func:`mtlfw.ops.kernel_map.build_conv_map` orders them) and both tables."""
    idx = indices.long()
    n = idx.shape[0]
    dev = idx.device
    out_shape = conv_output_shape(shape, kernel_size, stride, padding)
    osize = batch_size * math.prod(out_shape)
    offs = _offset_tensor(kernel_size, dev)
    k = offs.shape[0]
    # each input's output position at each offset: o = (i + p - k) / s where whole and in range
    num = idx[:, None, 1:] + torch.tensor(padding, device=dev) - offs  # (N, K, 3)
    st = torch.tensor(stride, device=dev)
    o = torch.div(num, st, rounding_mode="floor")
    ok = ((o * st == num) & (num >= 0) & (o < torch.tensor(out_shape, device=dev))).all(dim=2)
    d, h, w = out_shape
    key = ((idx[:, None, 0] * d + o[..., 0]) * h + o[..., 1]) * w + o[..., 2]
    all_keys = torch.where(ok, key, torch.full_like(key, osize))  # (N, K), osize where none
    flat = all_keys.reshape(-1)
    occupied = torch.zeros(osize + 1, dtype=torch.long, device=dev).scatter(0, flat, torch.ones_like(flat))[:osize]
    out_keys = torch.nonzero(occupied).reshape(-1)  # sorted keys of the output sites
    m = out_keys.shape[0]
    none_out = torch.full((1,), 0, dtype=torch.long, device=dev) + m
    table_t = _grid(out_keys, osize, none_out)[all_keys]  # (N, K): each input's output row, m where none
    # the forward table: output row o's input at offset k (n where none), one scatter of the pairs
    none_in = torch.full((1,), 0, dtype=torch.long, device=dev) + n
    slots = (table_t * k + torch.arange(k, device=dev)).reshape(-1)
    rows = torch.arange(n, device=dev)[:, None].expand(n, k).reshape(-1)
    table = none_in.expand((m + 1) * k).clone().scatter(0, slots, rows).view(m + 1, k)[:m]
    b = torch.div(out_keys, d * h * w, rounding_mode="floor")
    r = out_keys - b * (d * h * w)
    z = torch.div(r, h * w, rounding_mode="floor")
    r = r - z * (h * w)
    y = torch.div(r, w, rounding_mode="floor")
    out_indices = torch.stack([b, z, y, r - y * w], dim=1).to(indices.dtype)
    return _Map(table, table_t, indices, out_indices, shape, out_shape, kernel_size, False)


def _apply(x: Tensor, table: Tensor, w2: Tensor) -> Tensor:
    """sum over offsets of x[table[:, k]] @ W_k, with row N of x (none) zero: one gather, one GEMM."""
    padded = torch.cat([x, x.new_zeros(1, x.shape[1])], dim=0)
    g = padded[table.reshape(-1)].reshape(table.shape[0], table.shape[1] * x.shape[1])
    return g @ w2


class _Conv(nn.Module):
    """The parameters of :class:`mtlfw.ops.conv._SparseConvBase` (state dicts load either way)."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size=3, stride=1, padding=0, dilation=1,
                 groups: int = 1, bias: bool = True, indice_key: str | None = None, algo: Any = None,
                 name: str | None = None) -> None:
        super().__init__()
        self.in_channels, self.out_channels = int(in_channels), int(out_channels)
        self.kernel_size = _triple(kernel_size, "kernel_size")
        self.stride, self.padding = _triple(stride, "stride"), _triple(padding, "padding")
        self.indice_key = indice_key
        self.weight = nn.Parameter(torch.zeros(self.out_channels, *self.kernel_size, self.in_channels))
        self.bias = nn.Parameter(torch.zeros(self.out_channels)) if bias else None

    def weight2d(self) -> Tensor:
        k = math.prod(self.kernel_size)
        return self.weight.permute(1, 2, 3, 4, 0).reshape(k * self.in_channels, self.out_channels)

    def _out(self, x: SparseConvTensor, feats: Tensor, indices: Tensor, shape) -> SparseConvTensor:
        if self.bias is not None:
            feats = feats + self.bias
        return SparseConvTensor(feats, indices, shape, x.batch_size, x.indice_dict)


class SubMConv3d(_Conv):
    def __init__(self, in_channels, out_channels, kernel_size=3, stride=1, padding=0, dilation=1, groups=1, bias=True,
                 indice_key=None, algo=None, name=None) -> None:
        super().__init__(in_channels, out_channels, kernel_size, 1, 0, dilation, groups, bias, indice_key, algo, name)

    def forward(self, x: SparseConvTensor) -> SparseConvTensor:
        key = self.indice_key if self.indice_key is not None else ("subm", self.kernel_size, x.spatial_shape)
        kmap = x.indice_dict.get(key)
        if kmap is None or kmap.in_indices is not x.indices:
            kmap = subm_map(x.indices, x.spatial_shape, x.batch_size, self.kernel_size)
            x.indice_dict[key] = kmap
        return self._out(x, _apply(x.features, kmap.table, self.weight2d()), x.indices, x.spatial_shape)


class SparseConv3d(_Conv):
    def forward(self, x: SparseConvTensor) -> SparseConvTensor:
        kmap = conv_map(x.indices, x.spatial_shape, x.batch_size, self.kernel_size, self.stride, self.padding)
        if self.indice_key is not None:
            x.indice_dict[self.indice_key] = kmap
        return self._out(x, _apply(x.features, kmap.table, self.weight2d()), kmap.out_indices, kmap.out_shape)


class SparseInverseConv3d(_Conv):
    def __init__(self, in_channels, out_channels, kernel_size=3, indice_key=None, bias=True, algo=None, name=None) -> None:
        if indice_key is None:
            raise ValueError("SparseInverseConv3d needs the indice_key of the SparseConv3d it inverts")
        super().__init__(in_channels, out_channels, kernel_size, 1, 0, 1, 1, bias, indice_key, algo, name)

    def forward(self, x: SparseConvTensor) -> SparseConvTensor:
        kmap = x.indice_dict.get(self.indice_key)
        if kmap is None or kmap.subm:
            raise KeyError(f"SparseInverseConv3d(indice_key={self.indice_key!r}): no SparseConv3d map under that key")
        return self._out(x, _apply(x.features, kmap.table_t, self.weight2d()), kmap.in_indices, kmap.in_shape)


class SparseSequential(nn.Sequential):
    """Sparse layers get the tensor, any other module (BatchNorm1d, ReLU) its features."""

    def forward(self, x: Any) -> Any:  # type: ignore[override]
        for m in self:
            if isinstance(m, (_Conv, SparseSequential)) or not isinstance(x, SparseConvTensor):
                x = m(x)
            else:
                x = x.replace_feature(m(x.features))
        return x


