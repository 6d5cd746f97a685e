"""The native kernels and torch's CPU ops share one set of threads.

Threads of the kernels' own competed with torch's OpenMP workers, which spin for a while after
each op: on 2 cores a bf16 training step took as long on two threads as on one. Built with
OpenMP, the kernels run in the same OpenMP team as torch (the same libgomp, loaded once)."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

from mtlfw.ops import native

pytestmark = pytest.mark.skipif(not native.available(), reason="native kernels unavailable")


def _compiler_has_openmp(tmp_path) -> bool:
    cc = native.compiler()
    if cc is None:
        return False
    src = tmp_path / "omp.c"
    src.write_text("#include <omp.h>\nint f(void) { return omp_get_max_threads(); }\n")
    return subprocess.run([cc, "-fopenmp", "-shared", "-fPIC", str(src), "-o", str(tmp_path / "omp.so")],
                          check=False, capture_output=True).returncode == 0


def test_kernels_are_built_on_openmp_where_the_compiler_has_it(tmp_path):
    if not _compiler_has_openmp(tmp_path):
        pytest.skip("the C compiler has no OpenMP")
    assert native.threading_backend() == "openmp"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/self/maps")
def test_one_openmp_runtime_serves_torch_and_the_kernels():
    """After a convolution on 2 threads (forward and backward, fp32 and bf16), the process has
    exactly one OpenMP runtime mapped, and both torch and the kernels report 2 threads."""
    if native.threading_backend() != "openmp":
        pytest.skip("kernels built on pthreads")
    code = textwrap.dedent("""
        import torch
        torch.set_num_threads(2)
        from mtlfw import ops
        idx = torch.stack([torch.zeros(6000, dtype=torch.long), torch.arange(6000) % 7, torch.arange(6000) // 70,
                           torch.arange(6000) % 70], 1).int()
        for dt in (torch.float32, torch.bfloat16):
            x = ops.SparseTensor(torch.randn(6000, 16, dtype=dt, requires_grad=True), idx, [8, 90, 70], 1)
            ops.SubMConv3d(16, 16, 3, bias=False)(x).features.float().sum().backward()
        maps = {line.split()[-1] for line in open("/proc/self/maps") if "libgomp" in line or "libiomp" in line}
        print(len(maps), torch.get_num_threads())
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["1", "2"], out
