"""Wrappers of kernel_map.c: submanifold and strided kernel maps, key -> coordinate decoding and
the voxelizer, each equal to its PyTorch path bit for bit. Each C call is a custom operator
(``torch.ops.mtlfw.subm_table``, ``conv_table``, ``conv_fill``, ``keys_to_coords``,
``voxelize``: :mod:`mtlfw.ops.native.library`); the strided map's output sites and the
voxelizer's voxels are data-dependent sizes."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from mtlfw.ops.native.build import _ptr, require_lib
from mtlfw.ops.native.gather_gemm import Plan, _plan_op, _plan_t_op, _tiles
from mtlfw.ops.native.library import dynamic_size, op


def _i64(vals) -> torch.Tensor:
    return torch.tensor(list(vals), dtype=torch.long)


#: the most memory the submanifold builder's dense (y, x) planes may take per thread (kz planes
#: of the grid padded by the kernel: 6.8 MB for the paper's 0.1 m front view); beyond it, or for
#: unsorted sites, it searches the sorted keys (or a hash table) instead. The planes are kept
#: by the process for the next map, all zero.
SUBM_PLANE_MAX_BYTES = 64 << 20


@op("mtlfw::subm_table")
def _subm_table_op(indices: Tensor, spatial_shape: list[int], kernel_size: list[int]) -> Tensor:
    lib = require_lib()
    coords = indices.to(torch.int32).contiguous()
    n = coords.shape[0]
    table = torch.empty(n, math.prod(kernel_size), dtype=torch.long)
    shape, ks = _i64(spatial_shape), _i64(kernel_size)
    rc = lib.mtlfw_subm_table(_ptr(coords), n, _ptr(shape), _ptr(ks), _ptr(table), None, SUBM_PLANE_MAX_BYTES,
                              torch.get_num_threads())
    if rc == -2:
        raise ValueError(f"submanifold kernel {tuple(kernel_size)} has more than 343 offsets")
    if rc != 0:
        raise MemoryError(f"mtlfw native subm_table: allocation failed for {n} sites")
    return table


@_subm_table_op.register_fake
def _(indices, spatial_shape, kernel_size):
    return indices.new_empty(indices.shape[0], math.prod(kernel_size), dtype=torch.long)


def subm_table(indices: torch.Tensor, spatial_shape, kernel_size) -> torch.Tensor:
    """(N, K) int64 submanifold gather table (see mtlfw.ops.kernel_map), N = none. Sorted sites
    (the voxelizer's and every strided map's outputs) are looked up in dense planes of the
    grid's (y, x) slices where they fit :data:`SUBM_PLANE_MAX_BYTES`, else merge-joined
    against the sorted keys; unsorted ones through a hash table."""
    return torch.ops.mtlfw.subm_table(indices, [int(v) for v in spatial_shape], [int(v) for v in kernel_size])


@op("mtlfw::subm_map")
def _subm_map_op(indices: Tensor, spatial_shape: list[int], kernel_size: list[int]) -> tuple[Tensor, Tensor, Tensor]:
    lib = require_lib()
    coords = indices.to(torch.int32).contiguous()
    n = coords.shape[0]
    if n >= 2**31:
        raise ValueError(f"native kernels take fewer than 2^31 sites, got {n}")
    k = math.prod(kernel_size)
    offs = torch.empty(_tiles(n) * k + 1, dtype=torch.long)
    rows, idx = torch.empty(max(n * k, 1), dtype=torch.uint8), torch.empty(max(n * k, 1), dtype=torch.int32)
    shape, ks = _i64(spatial_shape), _i64(kernel_size)
    pairs = lib.mtlfw_subm_map(_ptr(coords), n, _ptr(shape), _ptr(ks), None, None, SUBM_PLANE_MAX_BYTES,
                               _ptr(offs), _ptr(rows), _ptr(idx), torch.get_num_threads())
    if pairs == -2:
        raise ValueError(f"submanifold kernel {tuple(kernel_size)} has more than 343 offsets")
    if pairs < 0:
        raise MemoryError(f"mtlfw native subm_map: allocation failed for {n} sites")
    pairs = max(pairs, 1)
    return offs, rows[:pairs], idx[:pairs]


@_subm_map_op.register_fake
def _(indices, spatial_shape, kernel_size):
    pairs = dynamic_size(min=1)
    return (indices.new_empty(_tiles(indices.shape[0]) * math.prod(kernel_size) + 1, dtype=torch.long),
            indices.new_empty(pairs, dtype=torch.uint8), indices.new_empty(pairs, dtype=torch.int32))


def subm_map(indices: torch.Tensor, spatial_shape, kernel_size) -> Plan:
    """The plan of the submanifold map :func:`subm_table` gives (pair for pair the one
    :func:`plan` makes of that table) without the table: each row's pairs are taken as its
    neighbours are found."""
    n, k = indices.shape[0], math.prod([int(v) for v in kernel_size])
    p = torch.ops.mtlfw.subm_map(indices, [int(v) for v in spatial_shape], [int(v) for v in kernel_size])
    return Plan(*p, n, k, n)


#: largest output grid (cells, all frames) for the bitmap strided-map builder: 2^33 bits = 1 GiB
BITMAP_MAX_CELLS = 1 << 33


@op("mtlfw::keys_to_coords")
def _keys_to_coords_op(keys: Tensor, spatial_shape: list[int]) -> Tensor:
    lib = require_lib()
    keys = keys.contiguous()
    out = torch.empty(keys.shape[0], 4, dtype=torch.int32)
    d, h, w = spatial_shape
    lib.mtlfw_keys_to_coords(_ptr(keys), keys.shape[0], d, h, w, _ptr(out))
    return out


@_keys_to_coords_op.register_fake
def _(keys, spatial_shape):
    return keys.new_empty(keys.shape[0], 4, dtype=torch.int32)


def keys_to_coords(keys: torch.Tensor, spatial_shape) -> torch.Tensor:
    """(M, 4) int32 (batch, z, y, x) of non-negative int64 row-major keys on ``spatial_shape``
    (D, H, W): :func:`mtlfw.ops.sparse_tensor.keys_to_indices` in one pass instead of seven."""
    return torch.ops.mtlfw.keys_to_coords(keys, [int(v) for v in spatial_shape])


@op("mtlfw::voxelize")
def _voxelize_op(points: Tensor, batch_idx: Tensor, batch_size: int, lower: list[float], voxel_size: list[float],
                 grid_size: list[int], max_points_per_voxel: int, max_voxels: int
                 ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    lib = require_lib()
    pts = points.contiguous()
    bidx = batch_idx.contiguous()
    n, c = pts.shape
    lo = torch.tensor(lower, dtype=torch.float32)
    vs = torch.tensor(voxel_size, dtype=torch.float32)
    grid = _i64(grid_size)  # held here: the call reads it through a raw pointer
    keys = torch.empty(max(n, 1), dtype=torch.long)
    feats = torch.empty(max(n, 1), c, dtype=torch.float32)
    counts = torch.empty(max(n, 1), dtype=torch.int32)
    p2v = torch.empty(n, dtype=torch.long)
    m = lib.mtlfw_voxelize(_ptr(pts), n, c, _ptr(bidx), _ptr(lo), _ptr(vs), _ptr(grid), batch_size,
                           max_points_per_voxel, max_voxels, _ptr(keys), _ptr(feats), _ptr(counts), _ptr(p2v))
    if m < 0:
        raise MemoryError(f"mtlfw native voxelize: allocation failed for {n} points")
    return feats[:m].clone(), keys[:m].clone(), counts[:m].clone(), p2v


@_voxelize_op.register_fake
def _(points, batch_idx, batch_size, lower, voxel_size, grid_size, max_points_per_voxel, max_voxels):
    m = dynamic_size()
    return (points.new_empty(m, points.shape[1], dtype=torch.float32), points.new_empty(m, dtype=torch.long),
            points.new_empty(m, dtype=torch.int32), points.new_empty(points.shape[0], dtype=torch.long))


def voxelize(points: torch.Tensor, batch_idx: torch.Tensor, batch_size: int, point_cloud_range, voxel_size, grid_size,
             max_points_per_voxel: int | None, max_voxels: int | None):
    """The native form of :class:`mtlfw.ops.Voxelizer`'s rule for float32 CPU points (N, C) with
    int64 ``batch_idx``: (features (V, C), keys (V,) sorted, counts (V,) int32, point2voxel (N,)),
    equal to the torch path's bit for bit (one pass with a hash table, no sort of the points)."""
    return torch.ops.mtlfw.voxelize(points, batch_idx, int(batch_size), [float(v) for v in point_cloud_range[:3]],
                                    [float(v) for v in voxel_size], [int(v) for v in grid_size],
                                    int(max_points_per_voxel or 0), int(max_voxels or 0))


@op("mtlfw::conv_fill")
def _conv_fill_op(table_t: Tensor, n_out: int) -> Tensor:
    lib = require_lib()
    table_t = table_t.contiguous()
    n, k = table_t.shape
    table = torch.empty(n_out, k, dtype=torch.long)
    lib.mtlfw_conv_fill(_ptr(table_t), n, k, n_out, _ptr(table), torch.get_num_threads())
    return table


@_conv_fill_op.register_fake
def _(table_t, n_out):
    return table_t.new_empty(n_out, table_t.shape[1], dtype=torch.long)


def conv_fill(table_t: torch.Tensor, n_out: int) -> torch.Tensor:
    """The (n_out, K) gather table whose transpose is ``table_t`` (N, K; entries >= n_out: none):
    the input row per (output, offset), N = none."""
    return torch.ops.mtlfw.conv_fill(table_t, n_out)


@op("mtlfw::conv_table")
def _conv_table_op(indices: Tensor, spatial_shape: list[int], out_shape: list[int], kernel_size: list[int],
                   stride: list[int], padding: list[int], with_table: bool) -> tuple[Tensor, Tensor, Tensor]:
    lib = require_lib()
    coords = indices.to(torch.int32).contiguous()
    n = coords.shape[0]
    k = math.prod(kernel_size)
    table_t = torch.empty(n, k, dtype=torch.long)
    keys = torch.empty(max(n * k, 1), dtype=torch.long)
    batch = int(coords[:, 0].max()) + 1 if n else 1
    cells = batch * math.prod(out_shape)
    none = torch.empty(0, k, dtype=torch.long)
    if cells <= BITMAP_MAX_CELLS:
        args = [_i64(out_shape), _i64(kernel_size), _i64(stride), _i64(padding)]
        m = lib.mtlfw_conv_table_bitmap(_ptr(coords), n, batch, *(_ptr(a) for a in args), _ptr(table_t), _ptr(keys),
                                         torch.get_num_threads())
        if m >= 0:
            return _conv_fill_op(table_t, m) if with_table else none, table_t, keys[:m].clone()
    args = [_i64(spatial_shape), _i64(out_shape), _i64(kernel_size), _i64(stride), _i64(padding)]
    m = lib.mtlfw_conv_table(_ptr(coords), n, *(_ptr(a) for a in args), _ptr(table_t), _ptr(keys))
    if m < 0:
        raise MemoryError(f"mtlfw native conv_table: allocation failed for {n} sites")
    keys = keys[:m]
    sorted_keys, order = torch.sort(keys)
    rank = torch.empty_like(order)
    rank[order] = torch.arange(m)
    table = torch.empty(m, k, dtype=torch.long)
    lib.mtlfw_conv_finish(_ptr(table_t), n, k, _ptr(rank), m, _ptr(table))
    return table if with_table else none, table_t, sorted_keys


@_conv_table_op.register_fake
def _(indices, spatial_shape, out_shape, kernel_size, stride, padding, with_table):
    m = dynamic_size()
    k = math.prod(kernel_size)
    return (indices.new_empty(m if with_table else 0, k, dtype=torch.long),
            indices.new_empty(indices.shape[0], k, dtype=torch.long), indices.new_empty(m, dtype=torch.long))


def conv_table(indices: torch.Tensor, spatial_shape, out_shape, kernel_size, stride, padding, with_table: bool = True):
    """Strided-conv tables: (table (M, K), table_t (N, K), sorted output keys (M,)), with
    outputs numbered in key order. Built with a bitmap over the output grid (outputs ranked
    by popcount, no sort) where the grid fits :data:`BITMAP_MAX_CELLS`, else with a hash table
    and a sort. ``with_table=False``: the table is left (None) to :func:`conv_fill`, for a
    caller that may need only its plan."""
    table, table_t, keys = torch.ops.mtlfw.conv_table(indices, *([int(v) for v in a] for a in (
        spatial_shape, out_shape, kernel_size, stride, padding)), with_table)
    return table if with_table else None, table_t, keys


@op("mtlfw::conv_map")
def _conv_map_op(indices: Tensor, spatial_shape: list[int], out_shape: list[int], kernel_size: list[int],
                 stride: list[int], padding: list[int]) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
    lib = require_lib()
    coords = indices.to(torch.int32).contiguous()
    n = coords.shape[0]
    k = math.prod(kernel_size)
    batch = int(coords[:, 0].max()) + 1 if n else 1
    cells = batch * math.prod(out_shape)
    if cells <= BITMAP_MAX_CELLS and n < 2**31:
        cap = max(n * k, 1)
        keys = torch.empty(cap, dtype=torch.long)
        out = torch.empty(min(cap, cells), 4, dtype=torch.int32)
        t_offs = torch.empty(_tiles(n) * k + 1, dtype=torch.long)
        t_rows, t_idx = torch.empty(cap, dtype=torch.uint8), torch.empty(cap, dtype=torch.int32)
        f_offs = torch.empty(_tiles(min(cap, cells)) * k + 1, dtype=torch.long)
        f_rows, f_idx = torch.empty(cap, dtype=torch.uint8), torch.empty(cap, dtype=torch.int32)
        info = torch.zeros(2, dtype=torch.long)
        args = [_i64(out_shape), _i64(kernel_size), _i64(stride), _i64(padding)]
        m = lib.mtlfw_conv_map_bitmap(_ptr(coords), n, batch, *(_ptr(a) for a in args), None, _ptr(keys),
                                      *(_ptr(a) for a in (t_offs, t_rows, t_idx, f_offs, f_rows, f_idx, info, out)),
                                      torch.get_num_threads())
        if m >= 0:
            pairs = max(int(info[0]), 1)
            t_plan = (t_offs, t_rows[:pairs], t_idx[:pairs])
            if info[1]:
                return out[:m], *t_plan, f_offs[: _tiles(m) * k + 1], f_rows[:pairs], f_idx[:pairs]
            # inputs out of key order: the forward plan through the table
            _, table_t, _ = _conv_table_op(indices, spatial_shape, out_shape, kernel_size, stride, padding, False)
            return out[:m], *t_plan, *_plan_t_op(table_t, m)
    _, table_t, keys = _conv_table_op(indices, spatial_shape, out_shape, kernel_size, stride, padding, False)
    m = keys.shape[0]
    return _keys_to_coords_op(keys, out_shape), *_plan_op(table_t, m), *_plan_t_op(table_t, m)


@_conv_map_op.register_fake
def _(indices, spatial_shape, out_shape, kernel_size, stride, padding):
    m = dynamic_size()
    pairs = dynamic_size(min=1)
    n, k = indices.shape[0], math.prod(kernel_size)
    return (indices.new_empty(m, 4, dtype=torch.int32),
            indices.new_empty(_tiles(n) * k + 1, dtype=torch.long), indices.new_empty(pairs, dtype=torch.uint8),
            indices.new_empty(pairs, dtype=torch.int32), indices.new_empty(_tiles(m) * k + 1, dtype=torch.long),
            indices.new_empty(pairs, dtype=torch.uint8), indices.new_empty(pairs, dtype=torch.int32))


def conv_map(indices: torch.Tensor, spatial_shape, out_shape, kernel_size, stride, padding
             ) -> tuple[Tensor, Plan, Plan]:
    """A strided map as the plan kernels read it, without its tables: (the output sites (M, 4)
    int32 (batch, z, y, x) in key order, the plan of ``table_t`` (the inverse direction), the plan
    of the table (the forward direction)), equal to what :func:`conv_table`,
    :func:`keys_to_coords`, :func:`plan` and :func:`plan_from_transposed` give, but made in the
    bitmap builder's own passes (no table written or read again, no keys) where the output grid
    fits :data:`BITMAP_MAX_CELLS`."""
    out, *p = torch.ops.mtlfw.conv_map(indices, *([int(v) for v in a] for a in (
        spatial_shape, out_shape, kernel_size, stride, padding)))
    n, k, m = indices.shape[0], math.prod([int(v) for v in kernel_size]), out.shape[0]
    return out, Plan(*p[:3], n, k, m), Plan(*p[3:], m, k, n)
