"""Wrappers of amx_bf16.c and dpbf16.c: the bf16 sparse-convolution kernels on the AMX tile
units and on AVX512-BF16 (bf16 products, fp32 sums), and the weight layout they read. Each C
call is a custom operator (``torch.ops.mtlfw.gather_gemm_bf16``, ``gather_wgrad_bf16``,
``dp_gather_gemm``, ``dp_gather_wgrad``: :mod:`mtlfw.ops.native.library`)."""

from __future__ import annotations

import torch
from torch import Tensor

from mtlfw.ops.native.build import _bias_arg, _ptr, amx_available, require_lib
from mtlfw.ops.native.library import op


def usable_bf16(*tensors: torch.Tensor) -> bool:
    """True when the AMX bf16 kernels can serve these (CPU) tensors."""
    return all(t.device.type == "cpu" for t in tensors) and amx_available()


def _round_up(v: int, m: int) -> int:
    return (v + m - 1) // m * m


def pack_weight_bf16(w3: torch.Tensor) -> tuple[torch.Tensor, int, int]:
    """(K, C_in, C_out) -> the AMX B-tile layout of the (K*C_in, C_out) matrix, zero-padded to
    (KCp, COp) (multiples of 32 and 16): [KCp/32][COp/16][16][16][2] bf16; returns it, KCp, COp."""
    k, cin, cout = w3.shape
    kcp, cop = _round_up(k * cin, 32), _round_up(cout, 16)
    w2 = w3.detach().reshape(k * cin, cout).to(torch.bfloat16)
    if (kcp, cop) != (k * cin, cout):
        w2 = torch.nn.functional.pad(w2, (0, cop - cout, 0, kcp - k * cin))
    packed = w2.view(kcp // 32, 16, 2, cop // 16, 16).permute(0, 3, 1, 4, 2).contiguous()
    return packed, kcp, cop


@op("mtlfw::gather_gemm_bf16")
def _gather_gemm_bf16_op(x: Tensor, table: Tensor, packed: Tensor, cout: int, kcp: int, cop: int, out_fp32: bool,
                         bias: Tensor | None, relu: bool) -> Tensor:
    lib = require_lib()
    x = x.to(torch.bfloat16).contiguous()
    table = table.contiguous()
    n_out, k = table.shape
    out = torch.empty(n_out, cout, dtype=torch.float32 if out_fp32 else torch.bfloat16)
    _keep, bp = _bias_arg(bias, cout)  # _keep holds the buffer bp points into
    rc = lib.mtlfw_gather_gemm_bf16(_ptr(x), x.shape[0], x.shape[1], _ptr(table), n_out, k, _ptr(packed), cout, kcp, cop,
                                    _ptr(out), int(out_fp32), bp, int(relu), torch.get_num_threads())
    if rc != 0:
        raise RuntimeError("mtlfw AMX bf16 gather-GEMM failed (tile state refused or out of memory)")
    return out


@_gather_gemm_bf16_op.register_fake
def _(x, table, packed, cout, kcp, cop, out_fp32, bias, relu):
    return x.new_empty(table.shape[0], cout, dtype=torch.float32 if out_fp32 else torch.bfloat16)


def gather_gemm_bf16(x: torch.Tensor, table: torch.Tensor, w3: torch.Tensor, out_dtype=torch.bfloat16,
                     bias: torch.Tensor | None = None, relu: bool = False, packed=None) -> torch.Tensor:
    """bf16 ``gather_gemm`` on AMX with fp32 accumulation: x (N_in, C_in) bf16, table (N_out, K)
    i64, w3 (K, C_in, C_out) any float dtype (rounded to bf16); out bf16 or fp32."""
    packed, kcp, cop = packed if packed is not None else pack_weight_bf16(w3)  # packed: pack_weight_bf16(w3), reused
    return torch.ops.mtlfw.gather_gemm_bf16(x, table, packed, w3.shape[2], kcp, cop, out_dtype == torch.float32,
                                            bias, relu)


@op("mtlfw::gather_wgrad_bf16")
def _gather_wgrad_bf16_op(x: Tensor, table: Tensor, g: Tensor) -> Tensor:
    lib = require_lib()
    x = x.to(torch.bfloat16).contiguous()
    g = g.to(torch.bfloat16).contiguous()
    table = table.contiguous()
    n_out, k = table.shape
    cin, cout = x.shape[1], g.shape[1]
    kcp, cop = _round_up(k * cin, 32), _round_up(cout, 16)
    nt = lib.mtlfw_threads_used(torch.get_num_threads(), n_out)
    bufs = torch.zeros(nt, cop, kcp)  # transposed: (C_out, K*C_in) per thread
    rc = lib.mtlfw_gather_wgrad_bf16(_ptr(x), x.shape[0], cin, _ptr(table), n_out, k, _ptr(g), cout, kcp, cop, _ptr(bufs),
                                     torch.get_num_threads())
    if rc != 0:
        raise RuntimeError("mtlfw AMX bf16 weight gradient failed (tile state refused or out of memory)")
    gw = bufs.sum(0) if nt > 1 else bufs[0]
    return gw[:cout, : k * cin].t().reshape(k, cin, cout).contiguous()


@_gather_wgrad_bf16_op.register_fake
def _(x, table, g):
    return x.new_empty(table.shape[1], x.shape[1], g.shape[1], dtype=torch.float32)


def gather_wgrad_bf16(x: torch.Tensor, table: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
    """gw[k] = sum_j x[table[j, k]]^T g[j] on AMX (bf16 products, fp32 sums); returns (K, C_in, C_out) fp32."""
    return torch.ops.mtlfw.gather_wgrad_bf16(x, table, g)


def dp_usable(x: torch.Tensor) -> bool:
    """True when the AVX512-BF16 plan kernels (dpbf16.c) serve ``x``: a CPU tensor with an even
    channel count, on a CPU whose bf16 units are AVX512-BF16's (no AMX), or in the test build's
    software model (``MTLFW_AMX_EMULATE=1``)."""
    from mtlfw.ops.native.build import bf16_units, get_lib

    if x.device.type != "cpu" or x.shape[1] % 2 or bf16_units() not in ("avx512_bf16", "emulated"):
        return False
    return bool(get_lib().mtlfw_dp_available())  # the emulated build models VDPBF16PS too


@op("mtlfw::dp_gather_gemm")
def _dp_gather_gemm_op(x: Tensor, offs: Tensor, rows: Tensor, idx: Tensor, n_out: int, k: int, packed: Tensor,
                       cout: int, cop: int, out_fp32: bool, bias: Tensor | None, relu: bool) -> Tensor:
    lib = require_lib()
    x = x.to(torch.bfloat16).contiguous()
    out = torch.empty(n_out, cout, dtype=torch.float32 if out_fp32 else torch.bfloat16)
    _keep, bp = _bias_arg(bias, cout)
    rc = lib.mtlfw_dp_gather_gemm(_ptr(x), x.shape[1], _ptr(offs), _ptr(rows), _ptr(idx), n_out, k, _ptr(packed),
                                  cout, cop, _ptr(out), int(out_fp32), bp, int(relu), torch.get_num_threads())
    if rc != 0:
        raise RuntimeError(f"mtlfw AVX512-BF16 gather-GEMM failed ({'odd C_in' if rc == -2 else 'out of memory'})")
    return out


@_dp_gather_gemm_op.register_fake
def _(x, offs, rows, idx, n_out, k, packed, cout, cop, out_fp32, bias, relu):
    return x.new_empty(n_out, cout, dtype=torch.float32 if out_fp32 else torch.bfloat16)


def dp_gather_gemm(x: torch.Tensor, table: torch.Tensor | None, w3: torch.Tensor, out_dtype=torch.bfloat16,
                   bias: torch.Tensor | None = None, relu: bool = False, packed=None, plan=None) -> torch.Tensor:
    """bf16 ``gather_gemm`` on AVX512-BF16 through the table's plan (only valid pairs cost
    products), fp32 sums: x (N_in, C_in) bf16 with C_in even, w3 (K, C_in, C_out) rounded to
    bf16 (``packed``: :func:`pack_weight_bf16`'s, reused); out bf16 or fp32."""
    from mtlfw.ops.native.gather_gemm import _plan_for

    packed, _kcp, cop = packed if packed is not None else pack_weight_bf16(w3)
    p = _plan_for(table, x.shape[0], plan)
    return torch.ops.mtlfw.dp_gather_gemm(x, p.offs, p.rows, p.idx, p.n_out, p.k, packed, w3.shape[2], cop,
                                          out_dtype == torch.float32, bias, relu)


@op("mtlfw::dp_gather_wgrad")
def _dp_gather_wgrad_op(x: Tensor, offs: Tensor, rows: Tensor, idx: Tensor, n_out: int, k: int, g: Tensor) -> Tensor:
    lib = require_lib()
    x = x.to(torch.bfloat16).contiguous()
    g = g.to(torch.bfloat16).contiguous()
    nt = lib.mtlfw_threads_used(torch.get_num_threads(), n_out)
    bufs = torch.zeros(nt, k, x.shape[1], g.shape[1])
    rc = lib.mtlfw_dp_gather_wgrad(_ptr(x), x.shape[1], _ptr(offs), _ptr(rows), _ptr(idx), n_out, k, _ptr(g),
                                   g.shape[1], _ptr(bufs), torch.get_num_threads())
    if rc != 0:
        raise RuntimeError("mtlfw AVX512-BF16 weight gradient failed (out of memory)")
    return bufs.sum(0) if nt > 1 else bufs[0]


@_dp_gather_wgrad_op.register_fake
def _(x, offs, rows, idx, n_out, k, g):
    return x.new_empty(k, x.shape[1], g.shape[1], dtype=torch.float32)


def dp_gather_wgrad(x: torch.Tensor, table: torch.Tensor | None, g: torch.Tensor, plan=None) -> torch.Tensor:
    """gw[k] = sum_j x[table[j, k]]^T g[j] on AVX512-BF16 (bf16 products, fp32 sums) through the
    table's plan; returns (K, C_in, C_out) fp32."""
    from mtlfw.ops.native.gather_gemm import _plan_for

    p = _plan_for(table, x.shape[0], plan)
    return torch.ops.mtlfw.dp_gather_wgrad(x, p.offs, p.rows, p.idx, p.n_out, p.k, g)
