"""Wrappers of gather_gemm.c: the fp32 sparse-convolution kernels (gather-GEMM and weight
gradient) and the plans they read a kernel map through. Each C call is a PyTorch custom
operator (``torch.ops.mtlfw.plan``, ``plan_from_transposed``, ``gather_gemm``, ``gather_wgrad``:
:mod:`mtlfw.ops.native.library`), so ``torch.compile`` and ``torch.export`` see it as one node
with a known output shape instead of an opaque call."""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from mtlfw.ops.native.build import _bias_arg, _ptr, require_lib
from mtlfw.ops.native.library import dynamic_size, op


class Plan(NamedTuple):
    """A gather table as the fp32 kernels read it (:func:`plan`): its pairs grouped by tile of
    output rows and kernel offset. ``offs`` (tiles * K + 1) int64 bounds each group, ``rows``
    uint8 the output row within its tile, ``idx`` int32 the input row: 5 bytes a valid pair,
    where the table holds 8 for every (row, offset), valid or not (on the paper config's
    first 3x3x3 map, 5.7 pairs a row: 28 bytes a row against 216)."""

    offs: torch.Tensor
    rows: torch.Tensor
    idx: torch.Tensor
    n_out: int
    k: int
    n_in: int


def _tiles(n_out: int) -> int:
    return -(-n_out // require_lib().mtlfw_tile_rows())


def _build(fn, src: Tensor, none: int, n_out: int, n_in: int) -> tuple[Tensor, Tensor, Tensor] | None:
    """The plan of an (n_out, K) table over n_in inputs from one of gather_gemm.c's builders,
    ``fn(src, rows of src, K, none, offs, rows, idx, threads)``, reading ``src`` (the table, or
    its transpose) whose entries >= ``none`` mean none, into buffers with a slot for every entry
    of ``src`` (the most pairs it can hold); the pairs are views of them, not copies. None where
    the builder refuses (-2), MemoryError where it could not allocate."""
    src = src.contiguous()
    rows_src, k = src.shape
    if n_in >= 2**31:
        raise ValueError(f"native kernels take fewer than 2^31 input rows, got a table over {n_in}")
    offs = torch.empty(_tiles(n_out) * k + 1, dtype=torch.long)
    rows = torch.empty(max(rows_src * k, 1), dtype=torch.uint8)
    idx = torch.empty(max(rows_src * k, 1), dtype=torch.int32)
    pairs = fn(_ptr(src), rows_src, k, none, _ptr(offs), _ptr(rows), _ptr(idx), torch.get_num_threads())
    if pairs == -2:
        return None
    if pairs < 0:
        raise MemoryError(f"mtlfw native plan: allocation failed for a table of shape ({n_out}, {k})")
    return offs, rows[: max(pairs, 1)], idx[: max(pairs, 1)]


def _plan_fake(src: Tensor, n_out: int, k: int) -> tuple[Tensor, Tensor, Tensor]:
    pairs = dynamic_size(min=1)  # the valid pairs: known once the table is read
    return (src.new_empty(_tiles(n_out) * k + 1, dtype=torch.long), src.new_empty(pairs, dtype=torch.uint8),
            src.new_empty(pairs, dtype=torch.int32))


@op("mtlfw::plan")
def _plan_op(table: Tensor, n_in: int) -> tuple[Tensor, Tensor, Tensor]:
    return _build(require_lib().mtlfw_plan_build, table, n_in, table.shape[0], n_in)


@_plan_op.register_fake
def _(table, n_in):
    return _plan_fake(table, table.shape[0], table.shape[1])


@op("mtlfw::plan_from_transposed")
def _plan_t_op(table_t: Tensor, n_out: int) -> tuple[Tensor, Tensor, Tensor]:
    p = _build(require_lib().mtlfw_plan_from_transposed, table_t, n_out, n_out, table_t.shape[0])
    if p is None:  # inputs out of key order: through the table
        from mtlfw.ops.native.kernel_map import conv_fill

        p = _build(require_lib().mtlfw_plan_build, conv_fill(table_t, n_out), table_t.shape[0], n_out,
                   table_t.shape[0])
    return p


@_plan_t_op.register_fake
def _(table_t, n_out):
    return _plan_fake(table_t, n_out, table_t.shape[1])


@op("mtlfw::plan_mirror")
def _plan_mirror_op(offs: Tensor, rows: Tensor, idx: Tensor, k: int) -> tuple[Tensor, Tensor, Tensor]:
    offs, rows, idx = offs.contiguous(), rows.contiguous(), idx.contiguous()
    out = (torch.empty_like(offs), torch.empty_like(rows), torch.empty_like(idx))
    require_lib().mtlfw_plan_mirror(_ptr(offs), _ptr(rows), _ptr(idx), (offs.shape[0] - 1) // max(k, 1), k,
                                    *(_ptr(a) for a in out))
    return out


@_plan_mirror_op.register_fake
def _(offs, rows, idx, k):
    return torch.empty_like(offs), torch.empty_like(rows), torch.empty_like(idx)


def plan_mirror(p: Plan) -> Plan:
    """The plan of a submanifold map's transposed table from the map's plan ``p`` (the same pairs,
    each tile's offsets in reverse order: the offsets are symmetric), without the table."""
    if p.n_out != p.n_in:
        raise ValueError(f"plan_mirror takes a submanifold map's plan (as many inputs as outputs), got a plan of "
                         f"{p.n_out} outputs over {p.n_in} inputs")
    return Plan(*torch.ops.mtlfw.plan_mirror(p.offs, p.rows, p.idx, p.k), p.n_out, p.k, p.n_in)


def plan(table: Tensor, n_in: int) -> Plan:
    """The plan of a (N_out, K) int64 gather table whose entries >= ``n_in`` mean none. Built in
    one threaded pass over the table; a kernel map keeps its plans, so every convolution
    through the map reads the pairs without rescanning the table."""
    return Plan(*torch.ops.mtlfw.plan(table, n_in), table.shape[0], table.shape[1], n_in)


def plan_from_transposed(table_t: Tensor, n_out: int) -> Plan:
    """The plan of the (n_out, K) table whose transpose is ``table_t`` (N_in, K; entries >=
    ``n_out``: none), without building that table where the pairs come in row order when read
    down ``table_t`` (the inputs sorted, as every voxelizer's and strided map's are): a strided
    map's forward plan. Inputs out of order: built through the table (:func:`conv_fill`), the
    same plan."""
    return Plan(*torch.ops.mtlfw.plan_from_transposed(table_t, n_out), n_out, table_t.shape[1], table_t.shape[0])


def _plan_for(table: Tensor | None, n_in: int, p: Plan | None) -> Plan:
    """``p``, checked against the table it is used for (or, without the table, against the
    input rows), or the table's plan when none is given."""
    if p is None:
        if table is None:
            raise ValueError("native kernels need a gather table or its plan")
        return plan(table, n_in)
    shape = tuple(table.shape) if table is not None else (p.n_out, p.k)
    if (p.n_out, p.k, p.n_in) != (*shape, n_in):
        raise ValueError(f"plan of a ({p.n_out}, {p.k}) table over {p.n_in} inputs used for a table of shape "
                         f"{shape} over {n_in} inputs")
    return p


@op("mtlfw::gather_gemm")
def _gather_gemm_op(x: Tensor, offs: Tensor, rows: Tensor, idx: Tensor, n_out: int, w3: Tensor,
                    bias: Tensor | None, relu: bool) -> Tensor:
    lib = require_lib()
    x = x.contiguous()
    w3 = w3.contiguous()
    out = x.new_empty(n_out, w3.shape[2])
    _keep, bp = _bias_arg(bias, w3.shape[2])  # _keep holds the buffer bp points into
    lib.mtlfw_gather_gemm(_ptr(x), x.shape[1], _ptr(offs), _ptr(rows), _ptr(idx), n_out, w3.shape[0], _ptr(w3),
                          w3.shape[2], _ptr(out), bp, int(relu), torch.get_num_threads())
    return out


@_gather_gemm_op.register_fake
def _(x, offs, rows, idx, n_out, w3, bias, relu):
    return x.new_empty(n_out, w3.shape[2])


def gather_gemm(x: Tensor, table: Tensor | None, w3: Tensor, bias: Tensor | None = None,
                relu: bool = False, plan: Plan | None = None) -> Tensor:
    """out[j] = sum_k x[table[j, k]] @ w3[k] (+ bias, then ReLU when asked: the epilogue of a folded
    eval-mode BatchNorm + ReLU); x (N_in, C_in) f32, table (N_out, K) i64, w3 (K, C_in, C_out).
    ``plan``: the table's :func:`plan` (built here when not given; with a plan the table may be None)."""
    p = _plan_for(table, x.shape[0], plan)
    if w3.shape[0] != p.k:
        raise ValueError(f"weight of {w3.shape[0]} kernel offsets for a table of {p.k}")
    return torch.ops.mtlfw.gather_gemm(x, p.offs, p.rows, p.idx, p.n_out, w3, bias, relu)


@op("mtlfw::gather_wgrad")
def _gather_wgrad_op(x: Tensor, offs: Tensor, rows: Tensor, idx: Tensor, n_out: int, k: int, g: Tensor) -> Tensor:
    lib = require_lib()
    x = x.contiguous()
    g = g.contiguous()
    nt = lib.mtlfw_threads_used(torch.get_num_threads(), n_out)
    bufs = x.new_zeros(nt, k, x.shape[1], g.shape[1])
    lib.mtlfw_gather_wgrad(_ptr(x), x.shape[1], _ptr(offs), _ptr(rows), _ptr(idx), n_out, k, _ptr(g),
                           g.shape[1], _ptr(bufs), torch.get_num_threads())
    return bufs.sum(0) if nt > 1 else bufs[0]


@_gather_wgrad_op.register_fake
def _(x, offs, rows, idx, n_out, k, g):
    return x.new_empty(k, x.shape[1], g.shape[1])


def gather_wgrad(x: Tensor, table: Tensor | None, g: Tensor, plan: Plan | None = None) -> Tensor:
    """gw[k] = sum_j x[table[j, k]]^T g[j]; returns (K, C_in, C_out). ``plan``: as in :func:`gather_gemm`."""
    p = _plan_for(table, x.shape[0], plan)
    return torch.ops.mtlfw.gather_wgrad(x, p.offs, p.rows, p.idx, p.n_out, p.k, g)
