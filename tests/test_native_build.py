"""How the native kernels get built, as a user meets it: in a fresh cache a first use says that it
compiles and how long it took; `python -m mtlfw.native` builds ahead and reports; without a
compiler one warning line names why and the PyTorch path gives the same numbers."""

import json
import subprocess
import sys

from conftest import REPO, app_env

from mtlfw.ops import native

#: a small convolution, printed as a checksum
CONV = ("import torch, mtlfw.ops as sp\n"
        "torch.manual_seed(0)\n"
        "idx = torch.unique(torch.randint(0, 12, (400, 3)), dim=0)\n"
        "idx = torch.cat([torch.zeros(idx.shape[0], 1, dtype=idx.dtype), idx], 1).int()\n"
        "net = sp.SubMConv3d(3, 5, 3, indice_key='a')\n"
        "with sp.kernels_used() as ran:\n"
        "    out = net(sp.SparseConvTensor(torch.randn(idx.shape[0], 3), idx, (12, 12, 12), 1)).features\n"
        "print(repr(float(out.double().abs().sum())), sorted(ran))\n")


def _run(code_or_module, env, module=False, args=()):
    cmd = [sys.executable, "-m", code_or_module, *args] if module else [sys.executable, "-c", code_or_module]
    return subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300, check=False)


def test_without_a_compiler_one_warning_line_and_the_pytorch_path(tmp_path):
    env = {**app_env(), "CC": "no-such-compiler-here", "MTLFW_CACHE_DIR": str(tmp_path)}
    res = _run(CONV, env)
    assert res.returncode == 0, res.stderr[-2000:]
    warnings = [line for line in res.stderr.splitlines() if "mtlfw" in line]
    assert len(warnings) == 1 and "using the PyTorch path" in warnings[0], res.stderr
    assert "$CC='no-such-compiler-here' is not an executable" in warnings[0]
    assert "['fwd:torch']" in res.stdout
    report = _run("mtlfw.native", {**env, "PYTHONWARNINGS": "ignore"}, module=True)
    assert report.returncode == 1 and "native CPU kernels unavailable" in report.stdout
    if native.available():  # the same number on the native kernels, up to the order of the sums
        here = _run(CONV, app_env())
        a, b = float(res.stdout.split()[0]), float(here.stdout.split()[0])
        assert abs(a - b) <= 1e-5 * abs(b) and "['fwd:native_fp32']" in here.stdout


def test_a_first_build_says_so_and_the_native_command_builds_ahead(tmp_path):
    if native.compiler() is None:
        import pytest

        pytest.skip("no C compiler on this machine")
    env = {**app_env(), "MTLFW_CACHE_DIR": str(tmp_path)}
    res = _run("mtlfw.native", env, module=True)
    assert res.returncode == 0, res.stdout + res.stderr[-2000:]
    lines = [line for line in res.stderr.splitlines() if line.startswith("mtlfw:")]
    assert len(lines) == 2 and "compiling the native CPU kernels" in lines[0] and str(tmp_path) in lines[0]
    assert "native CPU kernels built in" in lines[1]
    from mtlfw.ops.native.library import registered

    assert f"{len(registered())} custom operators" in res.stdout and "mtlfw::conv_map" in res.stdout
    again = _run("mtlfw.native", env, module=True)  # from the cache: nothing to say, nothing to wait for
    assert again.returncode == 0 and "compiling" not in again.stderr
    info = json.loads(_run("mtlfw.native", env, module=True, args=["--json"]).stdout)
    assert info["available"] and info["library"].startswith(str(tmp_path)) and info["threading"] in ("openmp", "pthreads")
