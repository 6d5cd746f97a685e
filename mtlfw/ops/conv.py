"""Submanifold, strided and inverse sparse 3D convolutions (spconv-compatible modules).

All three are one primitive, :func:`gather_gemm`: for every output row gather the K input
rows named by the kernel map (a zero row where there is none), lay them side by side as a
(N_out, K*C_in) block and multiply by the (K*C_in, C_out) weight in one GEMM, in row chunks
so the gathered block stays small. The input gradient is the same primitive over the
transposed table (a gather, never a scatter-add), so forward and backward are deterministic
and run in parallel on any device torch supports.

Precision follows the features: fp32 features give fp32 results (the native fp32 kernel on
the CPU); bf16 features, or fp32 features under ``torch.autocast`` with bf16, compute in
bf16 with fp32 accumulation and give bf16 features. On a CPU with AMX that is the native AMX
kernel; on one with AVX512-BF16 and no AMX, the plan kernels on VDPBF16PS (dpbf16.c); on a CPU
with neither, the native fp32 kernel on the bf16 values (a product of two bf16 numbers is exact
in fp32, so it is the same arithmetic, up to the order of the fp32 sums, and far faster than a
bf16 matmul the CPU has to emulate). :func:`kernels_used` says which ran. Weights stay fp32 parameters and their
gradients are fp32.
"""

from __future__ import annotations

import contextlib
import logging
import math
from collections import Counter
from collections.abc import Iterator
from typing import Any

import torch
from torch import Tensor, nn

from mtlfw.ops import native
from mtlfw.ops.kernel_map import KernelMap, _triple, build_conv_map, build_subm_map
from mtlfw.ops.sparse_tensor import SparseTensor

log = logging.getLogger(__name__)

#: rows of the gathered (rows, K*C_in) block per GEMM; bounds memory and keeps it in cache
CHUNK_ROWS = 4096


def _gemm_rows(x: Tensor, table: Tensor, w2: Tensor, chunk: int = CHUNK_ROWS) -> Tensor:
    """out[j] = concat_k(xpad[table[j, k]]) @ w2, with xpad = x plus a trailing zero row."""
    n_out, k = table.shape
    xp = torch.cat([x, x.new_zeros(1, x.shape[1])], dim=0)
    out = x.new_empty(n_out, w2.shape[1])
    kc = k * x.shape[1]
    for s in range(0, n_out, chunk):
        t = table[s : s + chunk].reshape(-1)
        cols = xp.index_select(0, t).view(-1, kc)
        torch.mm(cols, w2, out=out[s : s + chunk])
    return out


def _weight_grad(x: Tensor, table: Tensor, g: Tensor, chunk: int = CHUNK_ROWS) -> Tensor:
    """sum over rows of cols^T @ g, recomputing the gathered block chunk by chunk. bf16/fp16
    inputs: low-precision products per chunk, summed in fp32 (the result is fp32)."""
    n_out, k = table.shape
    xp = torch.cat([x, x.new_zeros(1, x.shape[1])], dim=0)
    kc = k * x.shape[1]
    low = x.dtype in (torch.bfloat16, torch.float16)
    gw = torch.zeros(kc, g.shape[1], dtype=torch.float32 if low else x.dtype, device=x.device)
    for s in range(0, n_out, chunk):
        cols = xp.index_select(0, table[s : s + chunk].reshape(-1)).view(-1, kc)
        if low:
            gw += torch.mm(cols.t(), g[s : s + chunk]).float()
        else:
            gw.addmm_(cols.t(), g[s : s + chunk])
    return gw


def _use_native(x: Tensor) -> bool:
    """The native fp32 kernels serve ``x``: fp32, or bf16 where the AMX kernels do not (checked first)."""
    return x.dtype in (torch.float32, torch.bfloat16) and native.usable(x)


#: the most kernel offsets the AMX kernels take (amx_bf16.c marks a row's neighbours in one 64-bit mask)
AMX_MAX_OFFSETS = 64


def _use_amx(x: Tensor, k: int) -> bool:
    """bf16 on the tile kernels (``k`` kernel offsets): AMX's units or their test model (on
    AVX512-BF16 without AMX an odd channel count, which the plan kernels cannot pair, runs on
    the fp32 kernels)."""
    return x.dtype == torch.bfloat16 and k <= AMX_MAX_OFFSETS and native.usable_bf16(x)


def _use_dp(x: Tensor) -> bool:
    """bf16 on AVX512-BF16 (no AMX): the plan kernels of dpbf16.c, where the channels pair up."""
    return x.dtype == torch.bfloat16 and native.dp_usable(x)


_said_slow_bf16 = False

#: while :func:`kernels_used` is open: how many times each kernel ran (None: not counting)
_kernel_counts: Counter | None = None


@contextlib.contextmanager
def kernels_used() -> Iterator[Counter]:
    """Count which kernels the sparse convolutions run on inside the block, by name:
    ``fwd:<kernel>`` for a forward or input-gradient product, ``wgrad:<kernel>`` for a weight
    gradient; kernels ``dpbf16`` (AVX512-BF16's VDPBF16PS), ``amx_bf16`` (AMX tiles, or their
    software model), ``native_fp32`` (the native fp32 kernels), ``native_fp32_on_bf16`` (bf16
    values on the fp32 kernels), ``torch`` (index_select + matmul). Benchmarks record it beside
    each timing; counting costs one check per convolution and nothing when no block is open."""
    global _kernel_counts
    outer, _kernel_counts = _kernel_counts, Counter()
    try:
        yield _kernel_counts
    finally:
        inner, _kernel_counts = _kernel_counts, outer
        if outer is not None:
            outer.update(inner)


def _ran(kind: str, kernel: str) -> None:
    if _kernel_counts is not None:
        _kernel_counts[f"{kind}:{kernel}"] += 1


def _why_not_amx(k: int, x: Tensor | None = None) -> str:
    if native.get_lib() is None:
        return f"no native kernels ({native.build_error() or 'disabled by MTLFW_NATIVE=0'})"
    if k > AMX_MAX_OFFSETS:
        return f"kernels of {k} offsets (the AMX kernels take up to {AMX_MAX_OFFSETS})"
    if native.bf16_units() == "avx512_bf16" and x is not None and x.shape[1] % 2:
        return "an odd channel count (the AVX512-BF16 kernels take channels in pairs)"
    return "this CPU has no bf16 units (AMX or AVX512-BF16), or the OS refused them"


def _say_slow_bf16(x: Tensor, k: int) -> None:
    """Say once, on the CPU, that bf16 sparse convolutions run without the AMX kernels, and on what."""
    global _said_slow_bf16
    if _said_slow_bf16 or x.device.type != "cpu" or x.dtype != torch.bfloat16:
        return
    _said_slow_bf16 = True
    if native.get_lib() is None:
        log.warning("bf16 sparse convolutions on the PyTorch path (index_select + bf16 matmul), slower than the "
                    "native kernels: %s", _why_not_amx(k, x))
    else:
        log.warning("bf16 sparse convolutions on the native fp32 kernels (bf16 values, exact fp32 products, fp32 "
                    "sums), at about fp32 speed rather than the bf16 kernels' speed: %s", _why_not_amx(k, x))


def _forward(x: Tensor, table, w2: Tensor, shift: Tensor | None = None, relu: bool = False,
             packed=None, plan=None) -> Tensor:
    """relu?(x @ w2 + shift) through the table; w2 in any float dtype, the result in x's dtype.
    ``table``: the gather table, or a callable giving it (a kernel map's, which a strided map
    builds on first use: the plan kernels read only the plan). ``shift`` and ``relu`` are the
    epilogue of a folded BatchNorm (+ ReLU); ``packed``: w2 already packed for the bf16 kernels
    (:func:`native.pack_weight_bf16`); ``plan``: the table's :func:`native.plan` (a kernel
    map's, kept across layers), or a callable giving it, called only when the plan kernels run."""
    get = table if callable(table) else (lambda: table)
    w3 = w2.view(-1, x.shape[1], w2.shape[1])
    if _use_dp(x):
        _ran("fwd", "dpbf16")
        p = plan() if callable(plan) else plan
        return native.dp_gather_gemm(x, None if p is not None else get(), w3, bias=shift, relu=relu, packed=packed,
                                     plan=p)
    if _use_amx(x, w3.shape[0]):
        _ran("fwd", "amx_bf16")
        return native.gather_gemm_bf16(x, get(), w3, bias=shift, relu=relu, packed=packed)
    _say_slow_bf16(x, w3.shape[0])
    if _use_native(x):
        p = plan() if callable(plan) else plan
        t = None if p is not None else get()
        if x.dtype == torch.bfloat16:  # the AMX kernel's arithmetic on the fp32 kernel: bf16 values, fp32 sums
            _ran("fwd", "native_fp32_on_bf16")
            return native.gather_gemm(x.float(), t, w3.bfloat16().float(), bias=shift, relu=relu, plan=p).bfloat16()
        _ran("fwd", "native_fp32")
        return native.gather_gemm(x, t, w3.float(), bias=shift, relu=relu, plan=p)
    _ran("fwd", "torch")
    f = _gemm_rows(x, get(), w2.to(x.dtype))
    if shift is not None:
        f = f + shift.to(f.dtype)
    return torch.relu_(f) if relu else f


def autocast_dtype(device: torch.device) -> torch.dtype | None:
    """The autocast dtype in force for ``device``'s type (None when autocast is off)."""
    kind = device.type
    try:
        if torch.is_autocast_enabled(kind):
            return torch.get_autocast_dtype(kind)
    except TypeError:  # torch < 2.4: no per-device queries
        if kind == "cpu" and torch.is_autocast_cpu_enabled():
            return torch.get_autocast_cpu_dtype()
        if kind == "cuda" and torch.is_autocast_enabled():
            return torch.get_autocast_gpu_dtype()
    return None


def _through(kmap: KernelMap, transposed: bool, x: Tensor, k: int) -> tuple[Tensor | None, Any]:
    """(gather table, plan) of ``kmap`` (``transposed``: its inverse direction) as the kernel
    that serves ``x`` reads it: the plan for the plan kernels (AVX512-BF16, native fp32), the
    table for the others; the other one None. Built here, before the autograd function, so that
    its forward and backward only read (``torch.compile`` traces them without side effects)."""
    if _use_dp(x) or (not _use_amx(x, k) and _use_native(x)):
        return None, kmap.plan(transposed)
    return kmap.gather_table(transposed), None


class _GatherGemm(torch.autograd.Function):
    @staticmethod
    def forward(ctx: Any, x: Tensor, w2: Tensor, fwd: tuple, bwd: tuple, wgrad: tuple, k: int) -> Tensor:  # type: ignore[override]
        # the products run in x's precision; w2 keeps its own (fp32 parameters, fp32 gradients).
        # fwd / bwd / wgrad: the (table, plan) of the forward, the input gradient (the map's other
        # direction) and the weight gradient (the forward's, or None without that gradient)
        ctx.save_for_backward(x, w2)
        ctx.bwd, ctx.wgrad, ctx.k = bwd, wgrad, k
        with torch.autocast(x.device.type, enabled=False):
            return _forward(x, fwd[0], w2, plan=fwd[1])

    @staticmethod
    def backward(ctx: Any, g: Tensor):  # type: ignore[override]
        x, w2 = ctx.saved_tensors
        k = ctx.k
        g = g.contiguous()
        gx = gw = None
        cin, cout = x.shape[1], g.shape[1]
        g = g.to(x.dtype)
        if ctx.needs_input_grad[0]:
            # dx[i] = sum_k g[table_t[i, k]] @ W_k^T
            w2t = w2.view(k, cin, cout).transpose(1, 2).reshape(k * cout, cin)
            gx = _forward(g, ctx.bwd[0], w2t, plan=ctx.bwd[1])
        if ctx.needs_input_grad[1]:
            table, plan = ctx.wgrad
            if _use_dp(x):
                _ran("wgrad", "dpbf16")
                gw = native.dp_gather_wgrad(x, table if plan is None else None, g, plan=plan).view(k * cin, cout)
            elif _use_amx(x, k):
                _ran("wgrad", "amx_bf16")
                gw = native.gather_wgrad_bf16(x, table, g).view(k * cin, cout)
            elif _use_native(x):  # bf16 x and g: exact products in fp32, as the AMX kernel
                _ran("wgrad", "native_fp32_on_bf16" if x.dtype == torch.bfloat16 else "native_fp32")
                # (a table where the forward ran on the PyTorch path: the plan is built from it)
                gw = native.gather_wgrad(x.float(), table if plan is None else None, g.float(), plan=plan
                                         ).view(k * cin, cout)
            else:
                _ran("wgrad", "torch")
                gw = _weight_grad(x, table, g)
            gw = gw.to(w2.dtype)
        return gx, gw, None, None, None, None


def gather_gemm(x: Tensor, weight2d: Tensor, kmap: KernelMap, transpose: bool = False) -> Tensor:
    """Apply a kernel map: x (N_in, C_in), weight2d (K*C_in, C_out) -> (N_out, C_out).

    With ``transpose=True`` the map is used backwards (outputs are the map's input sites),
    which is the inverse convolution. Without autograd recording (inference) the kernel runs
    directly; with it, through the autograd function, its tables and plans resolved first.
    """
    n_in = kmap.out_indices.shape[0] if transpose else kmap.in_indices.shape[0]
    if x.shape[0] != n_in:
        raise ValueError(f"kernel map expects {n_in} input rows, got features of shape {tuple(x.shape)}")
    k = kmap.num_offsets
    fwd = _through(kmap, transpose, x, k)
    if not (torch.is_grad_enabled() and (x.requires_grad or weight2d.requires_grad)):
        with torch.autocast(x.device.type, enabled=False):
            return _forward(x, fwd[0], weight2d, plan=fwd[1])
    none = (None, None)
    # the input gradient gathers the output gradient (C_out channels, x's dtype): its kernel is chosen on that
    bwd = _through(kmap, not transpose, x.new_empty(0, weight2d.shape[1]), k) if x.requires_grad else none
    wgrad = fwd if weight2d.requires_grad else none
    return _GatherGemm.apply(x, weight2d, fwd, bwd, wgrad, k)


def tracing_graph() -> bool:
    """True while ``torch.compile`` or ``torch.export`` traces the code: values derived from
    parameters are then computed in the graph, not kept in a module's cache."""
    return bool(torch.compiler.is_compiling() or torch.compiler.is_exporting())


def version_key(tensors) -> tuple:
    """Identity and version counter of each tensor (None skipped): changes when any of them is
    replaced or modified in place, so a value derived from them can be cached under it."""
    return tuple((id(t), t._version) for t in tensors if t is not None)


def foldable_bn(m: Any) -> nn.BatchNorm1d | None:
    """``m``'s BatchNorm1d when it can be folded into the convolution before it: eval mode with
    running statistics, and no autograd recording (inference); else None."""
    bn = m.bn if isinstance(m, SparseBatchNorm) else m
    if type(bn) is not nn.BatchNorm1d or bn.training or torch.is_grad_enabled() or bn.running_var is None:
        return None
    return bn


def _fold(w2: Tensor, bias: Tensor | None, bn: nn.BatchNorm1d | None, dt: torch.dtype) -> tuple[Tensor, Tensor | None]:
    """(w2 * scale, shift) of ``bn(x @ w2 + bias)`` with eval-mode ``bn``, in ``dt``."""
    w2 = w2.detach().to(dt)
    shift = bias.detach().to(dt) if bias is not None else None
    if bn is not None:
        scale = torch.rsqrt(bn.running_var.to(dt) + bn.eps)
        beta = -bn.running_mean.to(dt) * scale
        if bn.affine:
            g, b = bn.weight.detach().to(dt), bn.bias.detach().to(dt)
            scale, beta = scale * g, beta * g + b
        shift = beta if shift is None else shift * scale + beta
        w2 = w2 * scale
    return w2, shift


class SparseModule(nn.Module):
    """Marker base class: modules that take and return a :class:`SparseTensor`."""


class _SparseConvBase(SparseModule):
    """Shared parameters. Weight layout is spconv 2.x's: (C_out, kz, ky, kx, C_in)."""

    subm = False
    inverse = False

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int | tuple[int, int, int] = 3,
        stride: int | tuple[int, int, int] = 1,
        padding: int | tuple[int, int, int] = 0,
        dilation: int | tuple[int, int, int] = 1,
        groups: int = 1,
        bias: bool = True,
        indice_key: str | None = None,
        algo: Any = None,
        name: str | None = None,
    ) -> None:
        super().__init__()
        if in_channels <= 0 or out_channels <= 0:
            raise ValueError(f"{type(self).__name__}: channels must be positive, got {in_channels} -> {out_channels}")
        self.in_channels = int(in_channels)
        self.out_channels = int(out_channels)
        self.kernel_size = _triple(kernel_size, "kernel_size")
        self.stride = _triple(stride, "stride")
        self.padding = _triple(padding, "padding")
        self.dilation = _triple(dilation, "dilation")
        if self.dilation != (1, 1, 1):
            raise NotImplementedError(f"{type(self).__name__}: only dilation 1 is supported, got {self.dilation}")
        if groups != 1:
            raise NotImplementedError(f"{type(self).__name__}: only groups=1 is supported, got {groups}")
        if any(k <= 0 for k in self.kernel_size) or any(s <= 0 for s in self.stride) or any(p < 0 for p in self.padding):
            raise ValueError(
                f"{type(self).__name__}: bad geometry kernel_size={self.kernel_size}, stride={self.stride}, padding={self.padding}"
            )
        self.indice_key = indice_key
        self.weight = nn.Parameter(torch.empty(self.out_channels, *self.kernel_size, self.in_channels))
        self.bias = nn.Parameter(torch.empty(self.out_channels)) if bias else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        # the same fan-in rule as nn.Conv3d
        nn.init.kaiming_uniform_(self.weight, a=math.sqrt(5))
        if self.bias is not None:
            fan_in = self.in_channels * math.prod(self.kernel_size)
            bound = 1 / math.sqrt(fan_in)
            nn.init.uniform_(self.bias, -bound, bound)

    @property
    def num_offsets(self) -> int:
        return math.prod(self.kernel_size)

    def weight2d(self) -> Tensor:
        """(K*C_in, C_out) view of the weight, rows ordered (offset, input channel)."""
        return self.weight.permute(1, 2, 3, 4, 0).reshape(self.num_offsets * self.in_channels, self.out_channels)

    def _check_input(self, x: SparseTensor) -> None:
        if not isinstance(x, SparseTensor):
            raise TypeError(f"{type(self).__name__} expects a SparseTensor, got {type(x).__name__}")
        if x.features.shape[1] != self.in_channels:
            raise ValueError(
                f"{type(self).__name__}(indice_key={self.indice_key!r}) expects {self.in_channels} input channels, "
                f"got features of shape {tuple(x.features.shape)}"
            )

    def _conv(self, x: SparseTensor, kmap: KernelMap, transpose: bool, bn: nn.BatchNorm1d | None = None,
              relu: bool = False) -> SparseTensor:
        out_idx, out_shape = (kmap.in_indices, kmap.in_spatial_shape) if transpose else (kmap.out_indices, kmap.out_spatial_shape)
        feats = x.features
        low = autocast_dtype(feats.device)
        if low is not None and feats.dtype == torch.float32:
            feats = feats.to(low)
        if bn is not None or relu:
            w2, shift, packed = self._folded(bn, feats)
            f = _forward(feats, lambda: kmap.gather_table(transpose), w2, shift, relu, packed,
                         plan=lambda: kmap.plan(transpose))
            return SparseTensor(f, out_idx, out_shape, x.batch_size, x.indice_dict, validate=False)
        w2 = self.weight2d()
        if feats.dtype in (torch.float32, torch.float64):  # bf16/fp16 features keep fp32 weights (and gradients)
            w2 = w2.to(feats.dtype)
        f = gather_gemm(feats, w2, kmap, transpose=transpose)
        if self.bias is not None:
            f = f + self.bias.to(f.dtype)
        return SparseTensor(f, out_idx, out_shape, x.batch_size, x.indice_dict, validate=False)

    def _folded(self, bn: nn.BatchNorm1d | None, x: Tensor):
        """The weight with ``bn`` folded in, its shift, and (for bf16 features ``x`` the bf16
        kernels serve: AMX's or AVX512-BF16's) the packed weight;
        kept until a parameter or a running statistic changes (tensor version counters), one per
        precision (a model run in fp32 and bf16 by turns folds each once). Under
        ``torch.compile`` / ``torch.export`` computed in the graph, never cached."""
        dtype = x.dtype
        dt = torch.float64 if dtype == torch.float64 else torch.float32
        slot = key = None
        if not tracing_graph():
            tensors = [self.weight, self.bias] + ([bn.weight, bn.bias, bn.running_mean, bn.running_var]
                                                  if bn is not None else [])
            slot, key = (dt, dtype == torch.bfloat16, id(bn)), version_key(tensors)
            hit = self.__dict__.setdefault("_fold_cache", {}).get(slot)
            if hit is not None and hit[0] == key:
                return hit[1], hit[2], hit[3]
        w2, shift = _fold(self.weight2d(), self.bias, bn, dt)
        # weight2d() is a transposed view of the parameter and the product keeps its strides:
        # stored contiguous, the kernels do not copy it on every call
        w2 = w2.contiguous()
        packed = None
        if _use_dp(x) or _use_amx(x, self.num_offsets):  # packed once, not by the kernel at every call
            packed = native.pack_weight_bf16(w2.view(self.num_offsets, self.in_channels, self.out_channels))
        if slot is not None:
            self._fold_cache[slot] = (key, w2, shift, packed)
        return w2, shift, packed

    def _map(self, x: SparseTensor) -> tuple[KernelMap, bool]:
        """The kernel map this layer applies to ``x`` (built or taken from ``x.indice_dict``) and
        whether it is applied transposed."""
        raise NotImplementedError

    def forward(self, x: SparseTensor) -> SparseTensor:
        self._check_input(x)
        return self._conv(x, *self._map(x))

    def forward_fused(self, x: SparseTensor, bn: nn.BatchNorm1d | None, relu: bool) -> SparseTensor:
        """This convolution followed by ``bn`` (eval mode: folded into the weights and a bias) and
        a ReLU, in one pass over the output (the ReLU in the kernels' epilogue). Inference only."""
        self._check_input(x)
        return self._conv(x, *self._map(x), bn=bn, relu=relu)

    def extra_repr(self) -> str:
        s = f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}"
        if not self.subm and not self.inverse:
            s += f", stride={self.stride}, padding={self.padding}"
        if self.bias is None:
            s += ", bias=False"
        if self.indice_key is not None:
            s += f", indice_key={self.indice_key!r}"
        return s


class SubMConv3d(_SparseConvBase):
    """Submanifold convolution: output sites = input sites, so sparsity never dilates.

    Input (N, C_in) on sites S -> output (N, C_out) on the same sites, in the same order.
    The kernel map is cached in ``x.indice_dict`` under ``indice_key`` (or, without a key,
    under the kernel size and the identity of the site tensor), so all submanifold layers of
    one resolution share one neighbour search.
    """

    subm = True

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int | tuple[int, int, int] = 3, stride: Any = 1,
                 padding: Any = 0, dilation: Any = 1, groups: int = 1, bias: bool = True, indice_key: str | None = None,
                 algo: Any = None, name: str | None = None) -> None:
        super().__init__(in_channels, out_channels, kernel_size, 1, 0, dilation, groups, bias, indice_key, algo, name)
        if any(k % 2 == 0 for k in self.kernel_size):
            raise ValueError(f"SubMConv3d needs odd kernel sizes, got {self.kernel_size}")

    def _map(self, x: SparseTensor) -> tuple[KernelMap, bool]:
        key = self.indice_key if self.indice_key is not None else ("subm", self.kernel_size, x.spatial_shape)
        kmap = x.indice_dict.get(key)
        if kmap is not None and not kmap.subm:
            raise ValueError(
                f"SubMConv3d: indice_key {key!r} already holds the map of a strided SparseConv3d; "
                "use a separate key for submanifold layers"
            )
        # a cached map is valid only for the very site tensor it was built on
        if kmap is None or kmap.in_indices is not x.indices or kmap.kernel_size != self.kernel_size:
            kmap = build_subm_map(x.indices, x.spatial_shape, self.kernel_size)
            x.indice_dict[key] = kmap
        return kmap, False


class SparseConv3d(_SparseConvBase):
    """Regular sparse convolution (usually strided): an output site is active wherever any
    input site falls under the kernel. Input (N, C_in) on a (D, H, W) grid -> (M, C_out) on
    the ``floor((D + 2p - k) / s) + 1`` grid. With ``indice_key`` the map is stored so that a
    :class:`SparseInverseConv3d` with the same key can invert it."""

    def _map(self, x: SparseTensor) -> tuple[KernelMap, bool]:
        kmap = build_conv_map(x.indices, x.spatial_shape, self.kernel_size, self.stride, self.padding)
        if self.indice_key is not None:
            x.indice_dict[self.indice_key] = kmap
        return kmap, False


class SparseInverseConv3d(_SparseConvBase):
    """Inverse of the :class:`SparseConv3d` stored under ``indice_key``: maps its output
    sites back onto its input sites (restoring resolution and site order), with the same
    kernel size. Input (M, C_in) -> (N, C_out)."""

    inverse = True

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int | tuple[int, int, int] = 3,
                 indice_key: str | None = None, bias: bool = True, algo: Any = None, name: str | None = None) -> None:
        if indice_key is None:
            raise ValueError("SparseInverseConv3d needs the indice_key of the SparseConv3d it inverts")
        super().__init__(in_channels, out_channels, kernel_size, 1, 0, 1, 1, bias, indice_key, algo, name)

    def _map(self, x: SparseTensor) -> tuple[KernelMap, bool]:
        kmap = x.indice_dict.get(self.indice_key)
        if kmap is None or kmap.subm:
            have = sorted(str(k) for k in x.indice_dict if isinstance(k, str))
            what = "holds a submanifold map" if kmap is not None else "has no forward map"
            raise KeyError(
                f"SparseInverseConv3d(indice_key={self.indice_key!r}): the key {what}; it needs the map of a "
                f"SparseConv3d with the same indice_key run earlier on this tensor's history. Keys present: {have}"
            )
        if kmap.kernel_size != self.kernel_size:
            raise ValueError(
                f"SparseInverseConv3d(indice_key={self.indice_key!r}) has kernel_size {self.kernel_size} but the "
                f"convolution it inverts used {kmap.kernel_size}"
            )
        if kmap.out_indices.shape[0] != x.indices.shape[0]:
            raise ValueError(
                f"SparseInverseConv3d(indice_key={self.indice_key!r}): input has {x.indices.shape[0]} sites but the "
                f"forward convolution produced {kmap.out_indices.shape[0]}"
            )
        return kmap, True


class SparseSequential(nn.Sequential, SparseModule):
    """Like spconv's: sparse modules get the SparseTensor, any other module (BatchNorm1d, ReLU,
    Dropout, ...) is applied to its ``.features``. In inference (eval-mode BatchNorm, no
    autograd) a convolution followed by BatchNorm1d (and ReLU) runs as one fused convolution
    (:meth:`forward_fused`): the same result up to float rounding, without the two extra
    passes over the features."""

    def forward(self, x: Any) -> Any:  # type: ignore[override]
        mods = list(self)
        i = 0
        while i < len(mods):
            m = mods[i]
            nxt = mods[i + 1] if i + 1 < len(mods) else None
            bn = foldable_bn(nxt) if isinstance(m, _SparseConvBase) and isinstance(x, SparseTensor) else None
            if bn is not None:
                relu = i + 2 < len(mods) and type(mods[i + 2]) in (nn.ReLU, SparseReLU)
                x = m.forward_fused(x, bn, relu)
                i += 3 if relu else 2
                continue
            if isinstance(m, SparseModule) or not isinstance(x, SparseTensor):
                x = m(x)
            else:
                x = x.replace_feature(m(x.features))
            i += 1
        return x


class SparseBatchNorm(SparseModule):
    """BatchNorm1d over the active sites' features."""

    def __init__(self, num_features: int, eps: float = 1e-3, momentum: float = 0.01) -> None:
        super().__init__()
        self.bn = nn.BatchNorm1d(num_features, eps=eps, momentum=momentum)

    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.replace_feature(self.bn(x.features))


class SparseReLU(SparseModule):
    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.replace_feature(torch.relu(x.features))
