"""Kernel maps ("rules"): which input row feeds which output row through which kernel offset.

Every sparse convolution here is expressed as one gather table:

    table[j, k] = row of the input feeding output row j through kernel offset k,
                  or N_in (a zero padding row) when there is none.

Kernel offsets k enumerate (dz, dy, dx) in row-major order, the order of spconv's weight
layout (C_out, kz, ky, kx, C_in). Each map also keeps the transposed table
``table_t[i, k]`` (output row fed by input row i through offset k, or N_out), which is the
gather table of the gradient with respect to the input and the forward table of the inverse
convolution. Maps are built with sorting and binary search over int64 coordinate keys, fully
vectorised, on whatever device the indices live.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import torch
from torch import Tensor

from mtlfw.ops import native
from mtlfw.ops.sparse_tensor import keys_to_indices, linear_keys


def _triple(v: int | tuple[int, ...] | list[int], name: str) -> tuple[int, int, int]:
    t = (int(v),) * 3 if isinstance(v, int) else tuple(int(a) for a in v)
    if len(t) != 3:
        raise ValueError(f"{name} must be an int or a 3-tuple (z, y, x), got {v!r}")
    return t  # type: ignore[return-value]


def kernel_offsets(kernel_size: tuple[int, int, int], device: torch.device | str = "cpu") -> Tensor:
    """(K, 3) int64 offsets (dz, dy, dx) in [0, k) in row-major order."""
    return torch.tensor(list(itertools.product(*(range(k) for k in kernel_size))), dtype=torch.long, device=device).view(-1, 3)


def conv_output_shape(
    spatial_shape: tuple[int, int, int], kernel_size: tuple[int, int, int], stride: tuple[int, int, int], padding: tuple[int, int, int]
) -> tuple[int, int, int]:
    out = tuple((s + 2 * p - k) // st + 1 for s, k, st, p in zip(spatial_shape, kernel_size, stride, padding))
    if any(o <= 0 for o in out):
        raise ValueError(
            f"sparse conv with kernel {kernel_size}, stride {stride}, padding {padding} on spatial shape "
            f"{spatial_shape} gives an empty output shape {out}"
        )
    return out  # type: ignore[return-value]


@dataclass
class KernelMap:
    """A gather table between an input and an output site set (see module docstring).

    ``table_t`` may be left None for submanifold maps: it is then derived on first use (the
    offsets are symmetric, so it is ``table`` with the offsets reversed, and its plan is the
    table's plan with each tile's offsets reversed), which keeps inference from paying for it.
    The native submanifold builder leaves ``table`` None too, handing over the plan alone: it is
    built on first use by a path that reads tables. ``table`` may be left None for a strided map whose
    ``table_t`` is given: it is filled from ``table_t`` on first use. The native strided
    builder (:func:`native.conv_map`) hands over both plans and neither table: the plan kernels
    read nothing else, and a path that reads tables (AMX, PyTorch) builds them on first use. A
    map given ``table_t`` without plans builds its forward plan from it where the inputs' order
    allows it (:func:`native.plan_from_transposed`).
    """

    _table: Tensor | None  # (N_out, K) int64, N_in = none
    _table_t: Tensor | None  # (N_in, K) int64, N_out = none
    in_indices: Tensor  # (N_in, 4) int32
    out_indices: Tensor  # (N_out, 4) int32
    in_spatial_shape: tuple[int, int, int]
    out_spatial_shape: tuple[int, int, int]
    kernel_size: tuple[int, int, int]
    stride: tuple[int, int, int]
    padding: tuple[int, int, int]
    subm: bool
    _plans: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def table(self) -> Tensor:
        if self._table is None:  # only the native builders leave it, for a path that reads tables
            if self.subm:
                self._table = native.subm_table(self.in_indices, self.in_spatial_shape, self.kernel_size)
            else:
                self._table = native.conv_fill(self.table_t, self.out_indices.shape[0])
        return self._table

    @property
    def table_t(self) -> Tensor:
        if self._table_t is None:
            if self.subm:
                self._table_t = self.table.flip(1).contiguous()
            else:  # the native strided builder hands over its plans alone
                self._table_t = native.conv_table(self.in_indices, self.in_spatial_shape, self.out_spatial_shape,
                                                  self.kernel_size, self.stride, self.padding, with_table=False)[1]
        return self._table_t

    def plan(self, transposed: bool = False) -> native.Plan:
        """``table`` (or ``table_t``) as the native kernels read it (:func:`native.plan`), built
        on first use and kept: every layer through this map, forward and weight gradient, reads
        its pairs from it."""
        if transposed not in self._plans:
            if transposed and self.subm:  # table_t is table with the offsets reversed: so is its plan
                p = native.plan_mirror(self.plan())
            elif transposed:
                p = native.plan(self.table_t, self.out_indices.shape[0])
            elif self._table is None:
                p = native.plan_from_transposed(self.table_t, self.out_indices.shape[0])
            else:
                p = native.plan(self._table, self.in_indices.shape[0])
            self._plans[transposed] = p
        return self._plans[transposed]

    def gather_table(self, transposed: bool = False) -> Tensor:
        """The gather table of a convolution through this map: ``table``, or ``table_t`` for the
        inverse direction."""
        return self.table_t if transposed else self.table

    @property
    def num_offsets(self) -> int:
        return math.prod(self.kernel_size)

    def num_pairs(self) -> int:
        """Number of (input, output, offset) triples, i.e. the multiply-adds per channel pair."""
        return int((self.table < self.in_indices.shape[0]).sum())


def build_subm_map(indices: Tensor, spatial_shape: tuple[int, int, int], kernel_size: tuple[int, int, int]) -> KernelMap:
    """Submanifold map: outputs are the input sites; output j sees input p_j + (offset - centre)."""
    if any(k % 2 == 0 for k in kernel_size):
        raise ValueError(f"submanifold convolution needs odd kernel sizes, got {kernel_size}")
    if native.usable(indices):
        if _tables_first():
            table = native.subm_table(indices, spatial_shape, kernel_size)
            return KernelMap(table, None, indices, indices, spatial_shape, spatial_shape, kernel_size,
                             (1, 1, 1), (0, 0, 0), True)
        # the plan only: the plan kernels read nothing else, and a path that reads the table
        # (PyTorch) builds it on first use
        km = KernelMap(None, None, indices, indices, spatial_shape, spatial_shape, kernel_size,
                       (1, 1, 1), (0, 0, 0), True)
        km._plans[False] = native.subm_map(indices, spatial_shape, kernel_size)
        return km
    device = indices.device
    n = indices.shape[0]
    d, h, w = spatial_shape
    offs = kernel_offsets(kernel_size, device) - torch.tensor([k // 2 for k in kernel_size], device=device)
    idx = indices.long()
    keys = linear_keys(idx, spatial_shape)
    sorted_keys, perm = keys.sort()
    # neighbour key = key + linear offset, valid where each axis stays inside the grid
    off_keys = (offs[:, 0] * h + offs[:, 1]) * w + offs[:, 2]
    valid = torch.ones(n, offs.shape[0], dtype=torch.bool, device=device)
    for axis, size in zip(range(3), (d, h, w)):
        c = idx[:, 1 + axis : 2 + axis] + offs[:, axis]
        valid &= (c >= 0) & (c < size)
    nb = keys[:, None] + off_keys[None, :]
    table = _lookup(sorted_keys, perm, nb, valid, n)
    # symmetric offsets: q = p + o_k  <=>  p = q + o_{K-1-k}, so table_t is derived lazily
    return KernelMap(table, None, indices, indices, spatial_shape, spatial_shape, kernel_size, (1, 1, 1), (0, 0, 0), True)


def _lookup(sorted_keys: Tensor, perm: Tensor, queries: Tensor, valid: Tensor, missing: int) -> Tensor:
    n = sorted_keys.shape[0]
    if n == 0:
        return torch.full(queries.shape, missing, dtype=torch.long, device=queries.device)
    pos = torch.searchsorted(sorted_keys, queries).clamp_(max=n - 1)
    found = valid & (sorted_keys[pos] == queries)
    return torch.where(found, perm[pos], torch.full_like(pos, missing))


def build_conv_map(
    indices: Tensor,
    spatial_shape: tuple[int, int, int],
    kernel_size: tuple[int, int, int],
    stride: tuple[int, int, int],
    padding: tuple[int, int, int],
) -> KernelMap:
    """Regular (strided) sparse conv map: an output site is active where any input reaches it.

    Output j at grid position o receives input at ``o * stride - padding + offset``. Output
    sites are sorted by their (batch, z, y, x) key.
    """
    device = indices.device
    n = indices.shape[0]
    out_shape = conv_output_shape(spatial_shape, kernel_size, stride, padding)
    if native.usable(indices):
        return _build_conv_map_native(indices, spatial_shape, out_shape, kernel_size, stride, padding)
    offs = kernel_offsets(kernel_size, device)
    k = offs.shape[0]
    idx = indices.long()
    pad = torch.tensor(padding, device=device)
    st = torch.tensor(stride, device=device)
    osz = torch.tensor(out_shape, device=device)
    num = idx[:, None, 1:] + pad - offs[None]  # (N, K, 3)
    o = torch.div(num, st, rounding_mode="floor")
    valid = ((o * st == num) & (num >= 0) & (o < osz)).all(dim=2)
    i_idx, k_idx = valid.nonzero(as_tuple=True)
    ov = o[i_idx, k_idx]
    b = idx[i_idx, 0]
    okeys = ((b * out_shape[0] + ov[:, 0]) * out_shape[1] + ov[:, 1]) * out_shape[2] + ov[:, 2]
    uniq, inv = torch.unique(okeys, sorted=True, return_inverse=True)
    m = uniq.shape[0]
    table = torch.full((m, k), n, dtype=torch.long, device=device)
    table[inv, k_idx] = i_idx
    table_t = torch.full((n, k), m, dtype=torch.long, device=device)
    table_t[i_idx, k_idx] = inv
    out_indices = keys_to_indices(uniq, out_shape)
    return KernelMap(table, table_t, indices, out_indices, spatial_shape, out_shape, kernel_size, stride, padding, False)


def _tables_first() -> bool:
    """Whether native maps are built with their tables (plans on first use) rather than with their
    plans alone: where the CPU has AMX, whose bf16 kernels read tables."""
    return native.amx_available()


def _build_conv_map_native(indices, spatial_shape, out_shape, kernel_size, stride, padding) -> KernelMap:
    if _tables_first():
        _, table_t, keys = native.conv_table(indices, spatial_shape, out_shape, kernel_size, stride, padding,
                                             with_table=False)
        return KernelMap(None, table_t, indices, keys_to_indices(keys, out_shape), spatial_shape, out_shape,
                         kernel_size, stride, padding, False)
    out_indices, plan_t, plan = native.conv_map(indices, spatial_shape, out_shape, kernel_size, stride, padding)
    km = KernelMap(None, None, indices, out_indices, spatial_shape, out_shape, kernel_size, stride, padding, False)
    km._plans[True], km._plans[False] = plan_t, plan  # the plans alone: a path that reads tables builds them
    return km
