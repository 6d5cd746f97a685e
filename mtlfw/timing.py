"""Wall-clock timers for benchmarks and studies: medians of repetitions, interleaved across the
things compared so that a noisy machine slows them alike."""

from __future__ import annotations

import platform
import statistics
import time
from collections.abc import Callable


def median_time(fn: Callable[[], object], reps: int) -> float:
    """Median seconds of ``reps`` calls of ``fn``."""
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def interleaved(fns: dict[str, Callable[[], object]], reps: int) -> dict[str, float]:
    """Median seconds of each function over ``reps`` rounds that call every one in turn, after
    one warm-up call of each."""
    for fn in fns.values():
        fn()  # warm-up (and the native build on first use)
    ts: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(reps):
        for k, fn in fns.items():
            t = time.perf_counter()
            fn()
            ts[k].append(time.perf_counter() - t)
    return {k: statistics.median(v) for k, v in ts.items()}


def _cpuinfo(field: str) -> str | None:
    """The value of the first ``field`` line of ``/proc/cpuinfo`` (None where there is none)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith(field):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return None


def cpu_name() -> str:
    """The CPU's model name (``/proc/cpuinfo``), which every benchmark result names."""
    return _cpuinfo("model name") or platform.processor()


def cpu_kind() -> str:
    """The CPU's class for bf16 work, from its flags (``/proc/cpuinfo``): "AMX" (amx_bf16),
    "AVX512-BF16" (avx512_bf16, no AMX), "AVX-512" (avx512f, no bf16 units), "AVX2", or the
    machine's architecture where none of these applies."""
    flags = set((_cpuinfo("flags") or "").split())
    for flag, kind in (("amx_bf16", "AMX"), ("avx512_bf16", "AVX512-BF16"), ("avx512f", "AVX-512"), ("avx2", "AVX2")):
        if flag in flags:
            return kind
    return platform.machine()


def host_info() -> dict:
    """What every benchmark row names: the CPU, its class (:func:`cpu_kind`), the units that run
    the bf16 sparse kernels (:func:`mtlfw.ops.native.bf16_units`: None where bf16 runs on the
    fp32 kernels) and the threads torch uses."""
    import torch

    from mtlfw.ops import native

    return {"cpu": cpu_name(), "cpu_kind": cpu_kind(), "bf16_units": native.bf16_units(),
            "native_kernels": native.available(), "threads": torch.get_num_threads()}
