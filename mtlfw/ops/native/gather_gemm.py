"""Wrappers of gather_gemm.c: the fp32 sparse-convolution kernels (gather-GEMM and weight
gradient) and the plans they read a kernel map through."""

from __future__ import annotations

from typing import NamedTuple

import torch

from mtlfw.ops.native.build import _bias_arg, _ptr, require_lib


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


def _build(fn, src: torch.Tensor, none: int, n_out: int, n_in: int) -> Plan | None:
    """The plan of an (n_out, K) table over n_in inputs from one of gather_gemm.c's builders,
    ``fn(src, rows of src, K, none, offs, rows, idx, threads)``, reading ``src`` (the table, or
    its transpose) whose entries >= ``none`` mean none, into buffers with a slot for every entry
    of ``src`` (the most pairs it can hold); the pairs are views of them, not copies. None where
    the builder refuses (-2), MemoryError where it could not allocate."""
    lib = require_lib()
    src = src.contiguous()
    rows_src, k = src.shape
    if n_in >= 2**31:
        raise ValueError(f"native kernels take fewer than 2^31 input rows, got a table over {n_in}")
    offs = torch.empty(-(-n_out // lib.mtlfw_tile_rows()) * k + 1, dtype=torch.long)
    rows = torch.empty(max(rows_src * k, 1), dtype=torch.uint8)
    idx = torch.empty(max(rows_src * k, 1), dtype=torch.int32)
    pairs = fn(_ptr(src), rows_src, k, none, _ptr(offs), _ptr(rows), _ptr(idx), torch.get_num_threads())
    if pairs == -2:
        return None
    if pairs < 0:
        raise MemoryError(f"mtlfw native plan: allocation failed for a table of shape ({n_out}, {k})")
    return Plan(offs, rows[: max(pairs, 1)], idx[: max(pairs, 1)], n_out, k, n_in)


def plan(table: torch.Tensor, n_in: int) -> Plan:
    """The plan of a (N_out, K) int64 gather table whose entries >= ``n_in`` mean none. Built in
    one threaded pass over the table; a kernel map keeps its plans, so every convolution
    through the map reads the pairs without rescanning the table."""
    return _build(require_lib().mtlfw_plan_build, table, n_in, table.shape[0], n_in)


def plan_from_transposed(table_t: torch.Tensor, n_out: int) -> Plan | None:
    """The plan of the (n_out, K) table whose transpose is ``table_t`` (N_in, K; entries >=
    ``n_out``: none), without building that table: a strided map's forward plan. None where the
    pairs are not in row order at some offset when read down ``table_t`` (inputs that were not
    sorted): the caller then builds the table and its :func:`plan`."""
    return _build(require_lib().mtlfw_plan_from_transposed, table_t, n_out, n_out, table_t.shape[0])


def _plan_for(table: torch.Tensor | None, n_in: int, p: Plan | None) -> Plan:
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


def gather_gemm(x: torch.Tensor, table: torch.Tensor | None, w3: torch.Tensor, bias: torch.Tensor | None = None,
                relu: bool = False, plan: Plan | None = None) -> torch.Tensor:
    """out[j] = sum_k x[table[j, k]] @ w3[k] (+ bias, then ReLU when asked: the epilogue of a folded
    eval-mode BatchNorm + ReLU); x (N_in, C_in) f32, table (N_out, K) i64, w3 (K, C_in, C_out).
    ``plan``: the table's :func:`plan` (built here when not given; with a plan the table may be None)."""
    lib = require_lib()
    x = x.contiguous()
    w3 = w3.contiguous()
    p = _plan_for(table, x.shape[0], plan)
    n_out, k = p.n_out, p.k
    out = x.new_empty(n_out, w3.shape[2])
    _keep, bp = _bias_arg(bias, w3.shape[2])  # _keep holds the buffer bp points into
    lib.mtlfw_gather_gemm(_ptr(x), x.shape[1], _ptr(p.offs), _ptr(p.rows), _ptr(p.idx), n_out, k, _ptr(w3),
                          w3.shape[2], _ptr(out), bp, int(relu), torch.get_num_threads())
    return out


def gather_wgrad(x: torch.Tensor, table: torch.Tensor | None, g: torch.Tensor, plan: Plan | None = None) -> torch.Tensor:
    """gw[k] = sum_j x[table[j, k]]^T g[j]; returns (K, C_in, C_out). ``plan``: as in :func:`gather_gemm`."""
    lib = require_lib()
    x = x.contiguous()
    g = g.contiguous()
    p = _plan_for(table, x.shape[0], plan)
    n_out, k = p.n_out, p.k
    nt = lib.mtlfw_threads_used(torch.get_num_threads(), n_out)
    bufs = x.new_zeros(nt, k, x.shape[1], g.shape[1])
    lib.mtlfw_gather_wgrad(_ptr(x), x.shape[1], _ptr(p.offs), _ptr(p.rows), _ptr(p.idx), n_out, k, _ptr(g),
                           g.shape[1], _ptr(bufs), torch.get_num_threads())
    return bufs.sum(0) if nt > 1 else bufs[0]
