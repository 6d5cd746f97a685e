"""Building the native library: the compiler, its flags, the cache of built libraries, and the
signatures of the C functions Python calls (``mtlfw_native.h`` declares the same ones).

The library is compiled from the kernel files (plain C with OpenMP, or pthreads where the
compiler has no OpenMP; no Python or torch headers, so it builds in seconds) with
``-march=native`` into a cache folder (``$MTLFW_CACHE_DIR/native`` or ``~/.cache/mtlfw/native``),
keyed by the sources, flags and CPU, and loaded through ctypes, which releases the GIL; each
function is then registered as a PyTorch custom operator (:mod:`.library`). The build runs on
first use and says so (a warning line with the compiler and the folder, another with the time
it took), or ahead of use with ``python -m mtlfw.native`` (an image's build step, a cluster's
shared cache). It is built where it runs, not at ``pip install``: a library tuned for the CPU
of the machine that built a wheel is wrong for the next CPU, and the cache key holds the CPU.
When no compiler is found, the build fails, or ``MTLFW_NATIVE=0`` is set, :func:`get_lib`
returns None, one warning line says why, and the PyTorch path runs (the same numbers).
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
import time
from pathlib import Path

import torch

log = logging.getLogger("mtlfw.ops.native")

_SRCS = [Path(__file__).with_name(n) for n in ("gather_gemm.c", "kernel_map.c", "amx_bf16.c", "dpbf16.c", "boxes.c")]
_HEADERS = [Path(__file__).with_name(n) for n in ("mtlfw_native.h", "parallel.h", "plan_acc.h", "amx_emulate.h")]
_FLAGS = ["-O3", "-march=native", "-ffp-contract=fast", "-fPIC", "-shared", "-pthread"]
# the kernels' threads are OpenMP's, the team torch's CPU ops use (see parallel.h); a compiler
# without OpenMP builds the pthreads version instead
_OPENMP = ["-fopenmp"]
if platform.machine().lower() in ("x86_64", "amd64"):
    # GCC defaults to 256-bit vectors on AVX-512 parts; the kernels are FMA-bound, so ask for 512
    _FLAGS.insert(2, "-mprefer-vector-width=512")

i64, c_int, p = ctypes.c_int64, ctypes.c_int, ctypes.c_void_p

#: each C function Python calls: (argument types, return type), as mtlfw_native.h declares it
SIGNATURES = {
    "mtlfw_gather_gemm": ([p, i64, p, p, p, i64, i64, p, i64, p, p, c_int, c_int], None),
    "mtlfw_gather_wgrad": ([p, i64, p, p, p, i64, i64, p, i64, p, c_int], None),
    "mtlfw_tile_rows": ([], c_int),
    "mtlfw_plan_build": ([p, i64, i64, i64, p, p, p, c_int], i64),
    "mtlfw_plan_from_transposed": ([p, i64, i64, i64, p, p, p, c_int], i64),
    "mtlfw_plan_mirror": ([p, p, p, i64, i64, p, p, p], None),
    "mtlfw_threads_used": ([c_int, i64], c_int),
    "mtlfw_openmp": ([], c_int),
    "mtlfw_amx_available": ([], c_int),
    "mtlfw_bf16_units": ([], c_int),
    "mtlfw_dp_available": ([], c_int),
    "mtlfw_dp_gather_gemm": ([p, i64, p, p, p, i64, i64, p, i64, i64, p, c_int, p, c_int, c_int], c_int),
    "mtlfw_dp_gather_wgrad": ([p, i64, p, p, p, i64, i64, p, i64, p, c_int], c_int),
    "mtlfw_amx_emulated": ([], c_int),
    "mtlfw_gather_gemm_bf16": ([p, i64, i64, p, i64, i64, p, i64, i64, i64, p, c_int, p, c_int, c_int], c_int),
    "mtlfw_gather_wgrad_bf16": ([p, i64, i64, p, i64, i64, p, i64, i64, i64, p, c_int], c_int),
    "mtlfw_conv_table_bitmap": ([p, i64, i64, p, p, p, p, p, p, c_int], i64),
    "mtlfw_conv_map_bitmap": ([p, i64, i64, p, p, p, p, p, p, p, p, p, p, p, p, p, p, c_int], i64),
    "mtlfw_conv_fill": ([p, i64, i64, i64, p, c_int], None),
    "mtlfw_keys_to_coords": ([p, i64, i64, i64, i64, p], None),
    "mtlfw_voxelize": ([p, i64, i64, p, p, p, p, i64, i64, i64, p, p, p, p], i64),
    "mtlfw_subm_table": ([p, i64, p, p, p, p, i64, c_int], c_int),
    "mtlfw_subm_map": ([p, i64, p, p, p, p, i64, p, p, p, c_int], i64),
    "mtlfw_conv_table": ([p, i64, p, p, p, p, p, p, p], i64),
    "mtlfw_conv_finish": ([p, i64, i64, p, i64, p], None),
    "mtlfw_points_in_boxes": ([p, i64, i64, p, p, p, p, p, i64, p], c_int),
}

_lock = threading.Lock()
_lib: ctypes.CDLL | None = None
_tried = False
_error: str | None = None
_amx = False  # the library's answer to mtlfw_amx_available(), asked once when it loads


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
    """The C compiler the kernels are built with: ``$CC`` (None where it is not an executable),
    else cc, gcc or clang on the PATH."""
    cc = os.environ.get("CC")
    if cc:
        return shutil.which(cc)
    return shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")


def _flags() -> list[str]:
    """The compiler flags; ``MTLFW_AMX_EMULATE=1`` adds the software model of the AMX tile
    instructions (amx_emulate.h): the AMX kernels then run, very slowly, on a CPU without AMX,
    which is how the tests check them there. Not for real work."""
    return _FLAGS + (["-DMTLFW_AMX_EMULATE"] if os.environ.get("MTLFW_AMX_EMULATE", "0") == "1" else [])


def _build() -> ctypes.CDLL:
    cc = compiler()
    if cc is None:
        want = f"$CC={os.environ['CC']!r} is not an executable" if os.environ.get("CC") else "none of cc, gcc, clang"
        raise RuntimeError(f"no C compiler found ({want}; install one or set CC)")
    flags = _flags()
    src = b"".join(p.read_bytes() for p in _SRCS + _HEADERS)
    tag = hashlib.sha256(src + " ".join(flags + _OPENMP).encode() + platform.machine().encode()
                         + _cpu_id().encode()).hexdigest()[:16]
    out = _cache_dir() / f"mtlfw_native_{tag}.so"
    if not out.exists():
        out.parent.mkdir(parents=True, exist_ok=True)
        start = time.perf_counter()
        log.warning("mtlfw: compiling the native CPU kernels with %s for this CPU (once per machine and version, "
                    "about 10-30 s; `python -m mtlfw.native` does it ahead) into %s", cc, out.parent)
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
        log.warning("mtlfw: native CPU kernels built in %.0f s: %s", time.perf_counter() - start, out)
    lib = ctypes.CDLL(str(out))
    for name, (args, res) in SIGNATURES.items():
        fn = getattr(lib, name)
        fn.argtypes, fn.restype = args, res
    if lib.mtlfw_amx_emulated():
        log.warning("mtlfw native kernels built with MTLFW_AMX_EMULATE=1: the AMX bf16 kernels run on a software "
                    "model of the tile instructions (for testing them on a CPU without AMX; orders of magnitude slower)")
    return lib


def library_path() -> Path | None:
    """The built library's file, or None without one."""
    lib = get_lib()
    return None if lib is None else Path(lib._name)


def get_lib() -> ctypes.CDLL | None:
    """The compiled library, or None when native kernels are disabled or unavailable."""
    global _lib, _tried, _error, _amx
    if os.environ.get("MTLFW_NATIVE", "1") == "0":
        return None
    if _tried:
        return _lib
    with _lock:
        if not _tried:
            try:
                _lib = _build()
                _amx = bool(_lib.mtlfw_amx_available())
            except Exception as e:  # noqa: BLE001 - optional speed-up, fall back to torch
                _error = str(e)
                log.warning("mtlfw native CPU kernels unavailable, using the PyTorch path: %s", e)
            _tried = True
    return _lib


def require_lib() -> ctypes.CDLL:
    """The compiled library, for a wrapper its caller chose because :func:`usable` said so; an
    error naming why not, where it is missing."""
    lib = get_lib()
    if lib is None:
        raise RuntimeError(f"mtlfw native kernels unavailable ({_error or 'disabled by MTLFW_NATIVE=0'}): the "
                           "caller should have taken the PyTorch path")
    return lib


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


def threading_backend() -> str | None:
    """How the kernels run on several threads: "openmp" (in the OpenMP team torch's CPU ops use),
    "pthreads" (threads of their own: the compiler had no OpenMP), or None without the library."""
    lib = get_lib()
    return None if lib is None else "openmp" if lib.mtlfw_openmp() else "pthreads"


def amx_available() -> bool:
    """True when the AMX tile kernels (amx_bf16.c) run here: the library built with AMX and the
    kernel granting this process the tile state, or the software model of the tile
    instructions (``MTLFW_AMX_EMULATE=1``). A CPU with AVX512-BF16 and no AMX runs bf16 on
    the plan kernels of dpbf16.c instead (:func:`bf16_units`)."""
    return get_lib() is not None and _amx  # asked once: no foreign call, so torch.compile traces through it


#: what runs the AMX kernels, by mtlfw_bf16_units()
BF16_UNITS = {1: "amx", 3: "emulated"}


def bf16_units() -> str | None:
    """Which units run the bf16 sparse-convolution kernels: "amx" (the tile units),
    "avx512_bf16" (dpbf16.c's plan kernels on VDPBF16PS: CPUs with avx512_bf16 and no AMX),
    "emulated" (the software model of both, ``MTLFW_AMX_EMULATE=1``), or None (no bf16
    kernels: bf16 runs on the fp32 kernels)."""
    lib = get_lib()
    if lib is None:
        return None
    if lib.mtlfw_amx_available():
        return BF16_UNITS.get(int(lib.mtlfw_bf16_units()))
    return "avx512_bf16" if lib.mtlfw_dp_available() else None


def amx_emulated() -> bool:
    """True when the AMX kernels run on the software model of the tile instructions (``MTLFW_AMX_EMULATE=1``)."""
    lib = get_lib()
    return lib is not None and bool(lib.mtlfw_amx_emulated())


def _ptr(t: torch.Tensor) -> int:
    return t.data_ptr()


def _bias_arg(bias: torch.Tensor | None, cout: int):
    if bias is None:
        return None, None
    b = bias.detach().float().contiguous()
    if b.shape != (cout,):
        raise ValueError(f"bias of shape {tuple(b.shape)} for {cout} output channels")
    return b, _ptr(b)
