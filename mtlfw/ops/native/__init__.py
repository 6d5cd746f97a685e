"""Optional compiled CPU kernels, built on first use with the system C compiler.

The shared library is compiled from ``gather_gemm.c`` (plain C + pthreads, no Python or
torch headers, so it builds in about a second) into a cache directory
(``$MTLFW_CACHE_DIR`` or ``~/.cache/mtlfw``), keyed by the source, flags and machine. It is
called through ctypes, which releases the GIL. Nothing here is required: when no compiler
is found, the build fails, or ``MTLFW_NATIVE=0`` is set, the pure-PyTorch path is used and
gives the same numbers (checked in the tests).
"""

from __future__ import annotations

import ctypes
import hashlib
import logging
import os
import platform
import shutil
import subprocess
import tempfile
import threading
from pathlib import Path
from typing import NamedTuple

import torch

log = logging.getLogger(__name__)

_SRCS = [Path(__file__).with_name(n) for n in ("gather_gemm.c", "kernel_map.c", "amx_bf16.c", "boxes.c")]
_HEADERS = [Path(__file__).with_name(n) for n in ("parallel.h", "amx_emulate.h")]
_FLAGS = ["-O3", "-march=native", "-ffp-contract=fast", "-fPIC", "-shared", "-pthread"]
# the kernels' threads are OpenMP's, the team torch's CPU ops use (see parallel.h); a compiler
# without OpenMP builds the pthreads version instead
_OPENMP = ["-fopenmp"]
if platform.machine().lower() in ("x86_64", "amd64"):
    # GCC defaults to 256-bit vectors on AVX-512 parts; the kernels are FMA-bound, so ask for 512
    _FLAGS.insert(2, "-mprefer-vector-width=512")
_lock = threading.Lock()
_lib: ctypes.CDLL | None = None
_tried = False
_error: str | None = None


def _cache_dir() -> Path:
    return Path(os.environ.get("MTLFW_CACHE_DIR", Path.home() / ".cache" / "mtlfw")) / "native"


def _cpu_id() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith(("model name", "flags")):
                    return line
    except OSError:
        pass
    return platform.processor()


def compiler() -> str | None:
    """The C compiler the kernels are built with: ``$CC``, else cc, gcc or clang on the PATH."""
    return os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")


def _flags() -> list[str]:
    """The compiler flags; ``MTLFW_AMX_EMULATE=1`` adds the software model of the AMX tile
    instructions (amx_emulate.h): the AMX kernels then run, very slowly, on a CPU without AMX,
    which is how the tests check them there. Not for real work."""
    return _FLAGS + (["-DMTLFW_AMX_EMULATE"] if os.environ.get("MTLFW_AMX_EMULATE", "0") == "1" else [])


def _build() -> ctypes.CDLL:
    cc = compiler()
    if cc is None:
        raise RuntimeError("no C compiler found (set CC)")
    flags = _flags()
    src = b"".join(p.read_bytes() for p in _SRCS + _HEADERS)
    tag = hashlib.sha256(src + " ".join(flags + _OPENMP).encode() + platform.machine().encode()
                         + _cpu_id().encode()).hexdigest()[:16]
    out = _cache_dir() / f"gather_gemm_{tag}.so"
    if not out.exists():
        out.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=out.parent) as tmp:
            tmp_so = Path(tmp) / out.name
            for extra in (_OPENMP, []):
                res = subprocess.run([cc, *flags, *extra, *map(str, _SRCS), "-o", str(tmp_so)], check=False,
                                     capture_output=True, text=True)
                if res.returncode == 0:
                    break
                if extra:
                    log.info("mtlfw native kernels: %s has no OpenMP (%s); building them on pthreads", cc,
                             res.stderr.strip()[:300])
            if res.returncode != 0:
                raise RuntimeError(f"{cc} failed: {res.stderr.strip()[:2000]}")
            os.replace(tmp_so, out)  # atomic: concurrent builders agree
    lib = ctypes.CDLL(str(out))
    i64, p = ctypes.c_int64, ctypes.c_void_p
    lib.mtlfw_gather_gemm.argtypes = [p, i64, p, p, p, i64, i64, p, i64, p, p, ctypes.c_int, ctypes.c_int]
    lib.mtlfw_gather_gemm.restype = None
    lib.mtlfw_gather_wgrad.argtypes = [p, i64, p, p, p, i64, i64, p, i64, p, ctypes.c_int]
    lib.mtlfw_gather_wgrad.restype = None
    lib.mtlfw_tile_rows.argtypes = []
    lib.mtlfw_tile_rows.restype = ctypes.c_int
    lib.mtlfw_plan_count.argtypes = [p, i64, i64, i64, p, ctypes.c_int]
    lib.mtlfw_plan_count.restype = i64
    lib.mtlfw_plan_fill.argtypes = [p, i64, i64, i64, p, p, p, ctypes.c_int]
    lib.mtlfw_plan_fill.restype = ctypes.c_int
    lib.mtlfw_threads_used.argtypes = [ctypes.c_int, i64]
    lib.mtlfw_threads_used.restype = ctypes.c_int
    lib.mtlfw_openmp.argtypes = []
    lib.mtlfw_openmp.restype = ctypes.c_int
    lib.mtlfw_amx_available.argtypes = []
    lib.mtlfw_amx_available.restype = ctypes.c_int
    lib.mtlfw_amx_emulated.argtypes = []
    lib.mtlfw_amx_emulated.restype = ctypes.c_int
    if lib.mtlfw_amx_emulated():
        log.warning("mtlfw native kernels built with MTLFW_AMX_EMULATE=1: the AMX bf16 kernels run on a software "
                    "model of the tile instructions (for testing them on a CPU without AMX; orders of magnitude slower)")
    lib.mtlfw_gather_gemm_bf16.argtypes = [p, i64, i64, p, i64, i64, p, i64, i64, i64, p, ctypes.c_int, p, ctypes.c_int, ctypes.c_int]
    lib.mtlfw_gather_gemm_bf16.restype = ctypes.c_int
    lib.mtlfw_gather_wgrad_bf16.argtypes = [p, i64, i64, p, i64, i64, p, i64, i64, i64, p, ctypes.c_int]
    lib.mtlfw_gather_wgrad_bf16.restype = ctypes.c_int
    lib.mtlfw_conv_table_bitmap.argtypes = [p, i64, i64, p, p, p, p, p, p, ctypes.c_int]
    lib.mtlfw_conv_table_bitmap.restype = i64
    lib.mtlfw_conv_fill.argtypes = [p, i64, i64, i64, p, ctypes.c_int]
    lib.mtlfw_conv_fill.restype = None
    lib.mtlfw_keys_to_coords.argtypes = [p, i64, i64, i64, i64, p]
    lib.mtlfw_keys_to_coords.restype = None
    lib.mtlfw_voxelize.argtypes = [p, i64, i64, p, p, p, p, i64, i64, i64, p, p, p, p]
    lib.mtlfw_voxelize.restype = i64
    lib.mtlfw_subm_table.argtypes = [p, i64, p, p, p, p, ctypes.c_int]
    lib.mtlfw_subm_table.restype = ctypes.c_int
    lib.mtlfw_conv_table.argtypes = [p, i64, p, p, p, p, p, p, p]
    lib.mtlfw_conv_table.restype = i64
    lib.mtlfw_conv_finish.argtypes = [p, i64, i64, p, i64, p]
    lib.mtlfw_conv_finish.restype = None
    lib.mtlfw_points_in_boxes.argtypes = [p, i64, i64, p, p, p, p, p, i64, p]
    lib.mtlfw_points_in_boxes.restype = ctypes.c_int
    return lib


def get_lib() -> ctypes.CDLL | None:
    """The compiled library, or None when native kernels are disabled or unavailable."""
    global _lib, _tried, _error
    if os.environ.get("MTLFW_NATIVE", "1") == "0":
        return None
    if _tried:
        return _lib
    with _lock:
        if not _tried:
            try:
                _lib = _build()
            except Exception as e:  # noqa: BLE001 - optional speed-up, fall back to torch
                _error = str(e)
                log.warning("mtlfw native CPU kernels unavailable, using the PyTorch path: %s", e)
            _tried = True
    return _lib


def available() -> bool:
    return get_lib() is not None


def build_error() -> str | None:
    get_lib()
    return _error


def usable(*tensors: torch.Tensor) -> bool:
    """True when the native kernel can serve these tensors (CPU float32 / int64)."""
    if not all(t.device.type == "cpu" for t in tensors):
        return False
    return get_lib() is not None


def _ptr(t: torch.Tensor) -> int:
    return t.data_ptr()


def _bias_arg(bias: torch.Tensor | None, cout: int):
    if bias is None:
        return None, None
    b = bias.detach().float().contiguous()
    if b.shape != (cout,):
        raise ValueError(f"bias of shape {tuple(b.shape)} for {cout} output channels")
    return b, _ptr(b)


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


def plan(table: torch.Tensor, n_in: int) -> Plan:
    """The plan of a (N_out, K) int64 gather table whose entries >= ``n_in`` mean none. Built in
    two threaded passes over the table (about 1 ms for a 30k-row 3x3x3 map on 2 threads); a kernel map
    keeps its plans, so every convolution through the map reads the pairs without rescanning
    the table."""
    lib = get_lib()
    assert lib is not None
    table = table.contiguous()
    n_out, k = table.shape
    if n_in >= 2**31:
        raise ValueError(f"native kernels take fewer than 2^31 input rows, got a table over {n_in}")
    tiles = -(-n_out // lib.mtlfw_tile_rows())
    offs = torch.zeros(tiles * k + 1, dtype=torch.long)
    nt = torch.get_num_threads()
    pairs = lib.mtlfw_plan_count(_ptr(table), n_out, k, n_in, _ptr(offs), nt)
    rows = torch.empty(max(pairs, 1), dtype=torch.uint8)
    idx = torch.empty(max(pairs, 1), dtype=torch.int32)
    if lib.mtlfw_plan_fill(_ptr(table), n_out, k, n_in, _ptr(offs), _ptr(rows), _ptr(idx), nt) != 0:
        raise MemoryError(f"mtlfw native plan: allocation failed for a table of shape {tuple(table.shape)}")
    return Plan(offs, rows, idx, n_out, k, n_in)


def _plan_for(table: torch.Tensor, n_in: int, p: Plan | None) -> Plan:
    if p is None:
        return plan(table, n_in)
    if (p.n_out, p.k, p.n_in) != (*table.shape, n_in):
        raise ValueError(f"plan of a ({p.n_out}, {p.k}) table over {p.n_in} inputs used for a table of shape "
                         f"{tuple(table.shape)} over {n_in} inputs")
    return p


def gather_gemm(x: torch.Tensor, table: torch.Tensor, w3: torch.Tensor, bias: torch.Tensor | None = None,
                relu: bool = False, plan: Plan | None = None) -> torch.Tensor:
    """out[j] = sum_k x[table[j, k]] @ w3[k] (+ bias, then ReLU when asked: the epilogue of a folded
    eval-mode BatchNorm + ReLU); x (N_in, C_in) f32, table (N_out, K) i64, w3 (K, C_in, C_out).
    ``plan``: the table's :func:`plan` (built here when not given)."""
    lib = get_lib()
    assert lib is not None
    x = x.contiguous()
    w3 = w3.contiguous()
    n_out, k = table.shape
    p = _plan_for(table, x.shape[0], plan)
    out = x.new_empty(n_out, w3.shape[2])
    _keep, bp = _bias_arg(bias, w3.shape[2])  # _keep holds the buffer bp points into
    lib.mtlfw_gather_gemm(_ptr(x), x.shape[1], _ptr(p.offs), _ptr(p.rows), _ptr(p.idx), n_out, k, _ptr(w3),
                          w3.shape[2], _ptr(out), bp, int(relu), torch.get_num_threads())
    return out


def gather_wgrad(x: torch.Tensor, table: torch.Tensor, g: torch.Tensor, plan: Plan | None = None) -> torch.Tensor:
    """gw[k] = sum_j x[table[j, k]]^T g[j]; returns (K, C_in, C_out). ``plan``: as in :func:`gather_gemm`."""
    lib = get_lib()
    assert lib is not None
    x = x.contiguous()
    g = g.contiguous()
    n_out, k = table.shape
    p = _plan_for(table, x.shape[0], plan)
    nt = lib.mtlfw_threads_used(torch.get_num_threads(), n_out)
    bufs = x.new_zeros(nt, k, x.shape[1], g.shape[1])
    lib.mtlfw_gather_wgrad(_ptr(x), x.shape[1], _ptr(p.offs), _ptr(p.rows), _ptr(p.idx), n_out, k, _ptr(g),
                           g.shape[1], _ptr(bufs), torch.get_num_threads())
    return bufs.sum(0) if nt > 1 else bufs[0]


def threading_backend() -> str | None:
    """How the kernels run on several threads: "openmp" (in the OpenMP team torch's CPU ops use),
    "pthreads" (threads of their own: the compiler had no OpenMP), or None without the library."""
    lib = get_lib()
    return None if lib is None else "openmp" if lib.mtlfw_openmp() else "pthreads"


def amx_available() -> bool:
    """True when the library was built with AMX and the kernel grants this process the tile state."""
    lib = get_lib()
    return lib is not None and bool(lib.mtlfw_amx_available())


def amx_emulated() -> bool:
    """True when the AMX kernels run on the software model of the tile instructions (``MTLFW_AMX_EMULATE=1``)."""
    lib = get_lib()
    return lib is not None and bool(lib.mtlfw_amx_emulated())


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


def gather_gemm_bf16(x: torch.Tensor, table: torch.Tensor, w3: torch.Tensor, out_dtype=torch.bfloat16,
                     bias: torch.Tensor | None = None, relu: bool = False, packed=None) -> torch.Tensor:
    """bf16 ``gather_gemm`` on AMX with fp32 accumulation: x (N_in, C_in) bf16, table (N_out, K)
    i64, w3 (K, C_in, C_out) any float dtype (rounded to bf16); out bf16 or fp32."""
    lib = get_lib()
    assert lib is not None
    x = x.to(torch.bfloat16).contiguous()
    table = table.contiguous()
    packed, kcp, cop = packed if packed is not None else pack_weight_bf16(w3)  # packed: pack_weight_bf16(w3), reused
    n_out, k = table.shape
    cout = w3.shape[2]
    out = torch.empty(n_out, cout, dtype=out_dtype)
    _keep, bp = _bias_arg(bias, cout)  # _keep holds the buffer bp points into
    rc = lib.mtlfw_gather_gemm_bf16(_ptr(x), x.shape[0], x.shape[1], _ptr(table), n_out, k, _ptr(packed), cout, kcp, cop,
                                    _ptr(out), int(out_dtype == torch.float32), bp, int(relu), torch.get_num_threads())
    if rc != 0:
        raise RuntimeError("mtlfw AMX bf16 gather-GEMM failed (tile state refused or out of memory)")
    return out


def gather_wgrad_bf16(x: torch.Tensor, table: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
    """gw[k] = sum_j x[table[j, k]]^T g[j] on AMX (bf16 products, fp32 sums); returns (K, C_in, C_out) fp32."""
    lib = get_lib()
    assert lib is not None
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
    return gw[:cout, : k * cin].t().reshape(k, cin, cout)


def _i64(vals) -> torch.Tensor:
    return torch.tensor(list(vals), dtype=torch.long)


def subm_table(indices: torch.Tensor, spatial_shape, kernel_size) -> torch.Tensor:
    """(N, K) int64 submanifold gather table (see mtlfw.ops.kernel_map), N = none."""
    lib = get_lib()
    assert lib is not None
    coords = indices.to(torch.int32).contiguous()
    n = coords.shape[0]
    k = kernel_size[0] * kernel_size[1] * kernel_size[2]
    table = torch.empty(n, k, dtype=torch.long)
    shape, ks = _i64(spatial_shape), _i64(kernel_size)
    rc = lib.mtlfw_subm_table(_ptr(coords), n, _ptr(shape), _ptr(ks), _ptr(table), None, torch.get_num_threads())
    if rc == -2:
        raise ValueError(f"submanifold kernel {tuple(kernel_size)} has more than 343 offsets")
    if rc != 0:
        raise MemoryError(f"mtlfw native subm_table: allocation failed for {n} sites")
    return table


#: largest output grid (cells, all frames) for the bitmap strided-map builder: 2^33 bits = 1 GiB
BITMAP_MAX_CELLS = 1 << 33


def keys_to_coords(keys: torch.Tensor, spatial_shape) -> torch.Tensor:
    """(M, 4) int32 (batch, z, y, x) of non-negative int64 row-major keys on ``spatial_shape``
    (D, H, W): :func:`mtlfw.ops.sparse_tensor.keys_to_indices` in one pass instead of seven."""
    lib = get_lib()
    assert lib is not None
    keys = keys.contiguous()
    out = torch.empty(keys.shape[0], 4, dtype=torch.int32)
    d, h, w = (int(v) for v in spatial_shape)
    lib.mtlfw_keys_to_coords(_ptr(keys), keys.shape[0], d, h, w, _ptr(out))
    return out


def voxelize(points: torch.Tensor, batch_idx: torch.Tensor, batch_size: int, point_cloud_range, voxel_size, grid_size,
             max_points_per_voxel: int | None, max_voxels: int | None):
    """The native form of :class:`mtlfw.ops.Voxelizer`'s rule for float32 CPU points (N, C) with
    int64 ``batch_idx``: (features (V, C), keys (V,) sorted, counts (V,) int32, point2voxel (N,)),
    equal to the torch path's bit for bit (one pass with a hash table, no sort of the points)."""
    lib = get_lib()
    assert lib is not None
    pts = points.contiguous()
    bidx = batch_idx.contiguous()
    n, c = pts.shape
    lo = torch.tensor(point_cloud_range[:3], dtype=torch.float32)
    vs = torch.tensor(voxel_size, dtype=torch.float32)
    grid = _i64(grid_size)  # held here: the call reads it through a raw pointer
    keys = torch.empty(max(n, 1), dtype=torch.long)
    feats = torch.empty(max(n, 1), c, dtype=torch.float32)
    counts = torch.empty(max(n, 1), dtype=torch.int32)
    p2v = torch.empty(n, dtype=torch.long)
    m = lib.mtlfw_voxelize(_ptr(pts), n, c, _ptr(bidx), _ptr(lo), _ptr(vs), _ptr(grid), batch_size,
                           max_points_per_voxel or 0, max_voxels or 0, _ptr(keys), _ptr(feats), _ptr(counts), _ptr(p2v))
    if m < 0:
        raise MemoryError(f"mtlfw native voxelize: allocation failed for {n} points")
    return feats[:m].clone(), keys[:m].clone(), counts[:m].clone(), p2v


def conv_table(indices: torch.Tensor, spatial_shape, out_shape, kernel_size, stride, padding):
    """Strided-conv tables: (table (M, K), table_t (N, K), sorted output keys (M,)), with
    outputs numbered in key order. Built with a bitmap over the output grid (outputs ranked
    by popcount, no sort) where the grid fits :data:`BITMAP_MAX_CELLS`, else with a hash table
    and a sort."""
    lib = get_lib()
    assert lib is not None
    coords = indices.to(torch.int32).contiguous()
    n = coords.shape[0]
    k = kernel_size[0] * kernel_size[1] * kernel_size[2]
    table_t = torch.empty(n, k, dtype=torch.long)
    keys = torch.empty(max(n * k, 1), dtype=torch.long)
    batch = int(coords[:, 0].max()) + 1 if n else 1
    cells = batch * out_shape[0] * out_shape[1] * out_shape[2]
    if cells <= BITMAP_MAX_CELLS:
        args = [_i64(out_shape), _i64(kernel_size), _i64(stride), _i64(padding)]
        m = lib.mtlfw_conv_table_bitmap(_ptr(coords), n, batch, *(_ptr(a) for a in args), _ptr(table_t), _ptr(keys),
                                         torch.get_num_threads())
        if m >= 0:
            table = torch.empty(m, k, dtype=torch.long)
            lib.mtlfw_conv_fill(_ptr(table_t), n, k, m, _ptr(table), torch.get_num_threads())
            return table, table_t, keys[:m].clone()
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
    return table, table_t, sorted_keys


def points_in_boxes(points: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
    """:func:`mtlfw.geometry.boxes.points_in_boxes` for float32 CPU tensors: (N, 3+) points,
    (M, 7) boxes -> (N,) int64, the same answer bit for bit (boxes.c does the PyTorch path's
    arithmetic; the cosines, sines and half sizes are torch's, computed here)."""
    lib = get_lib()
    assert lib is not None
    pts = points if points.stride(1) == 1 else points.contiguous()
    b = boxes.contiguous()
    cs, sn = torch.cos(b[:, 6]).contiguous(), torch.sin(b[:, 6]).contiguous()
    half = (b[:, 3:6] / 2).contiguous()
    finite = torch.isfinite(b).all(dim=1).to(torch.uint8)
    out = torch.empty(pts.shape[0], dtype=torch.long)
    if lib.mtlfw_points_in_boxes(_ptr(pts), pts.shape[0], pts.stride(0), _ptr(b), _ptr(cs), _ptr(sn), _ptr(half),
                                 _ptr(finite), b.shape[0], _ptr(out)) != 0:
        raise MemoryError(f"points_in_boxes: out of memory for {pts.shape[0]} points and {b.shape[0]} boxes")
    return out
