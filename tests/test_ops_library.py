"""The native kernels as PyTorch custom operators: every C entry point that takes tensors is a
registered ``torch.ops.mtlfw`` operator whose fake implementation agrees with the kernel
(torch.library.opcheck: schema, fake shapes and dtypes, autograd registration, AOT dispatch with
dynamic shapes), the wrappers go through the operators, and the results are the PyTorch paths'
(bit for bit where the PyTorch path does the same arithmetic)."""

import pytest
import torch
from ops_helpers import random_sites

from mtlfw.ops import native
from mtlfw.ops.kernel_map import build_conv_map, build_subm_map
from mtlfw.ops.native.library import registered

pytestmark = pytest.mark.skipif(not native.available(), reason="no native kernels")

OPERATORS = {"conv_fill", "conv_map", "conv_table", "dp_gather_gemm", "dp_gather_wgrad", "gather_gemm", "gather_gemm_bf16",
             "gather_wgrad", "gather_wgrad_bf16", "keys_to_coords", "plan", "plan_from_transposed", "plan_mirror",
             "points_in_boxes", "subm_map", "subm_table", "voxelize"}


def _check(op, args):
    """opcheck's tests of ``op`` on real ``args``; each must pass."""
    res = torch.library.opcheck(op, args)
    bad = {k: v for k, v in res.items() if v != "SUCCESS"}
    assert not bad, bad


def test_every_kernel_entry_point_is_a_registered_operator():
    assert set(registered()) == {f"mtlfw::{n}" for n in OPERATORS}
    from mtlfw.ops.native.build import SIGNATURES

    # every C function that reads or writes tensors has its operator (the rest report the build)
    queries = {"tile_rows", "threads_used", "openmp", "amx_available", "bf16_units", "dp_available", "amx_emulated",
               "conv_table_bitmap", "conv_map_bitmap", "conv_finish", "plan_build"}
    assert {n.removeprefix("mtlfw_") for n in SIGNATURES} - queries <= OPERATORS


def test_kernel_map_and_voxelizer_operators_pass_opcheck():
    g = torch.Generator().manual_seed(0)
    shape = (9, 20, 22)
    idx = random_sites(700, shape, 2, g)
    km = build_subm_map(idx, shape, (3, 3, 3))
    _check(torch.ops.mtlfw.subm_table.default, (idx, list(shape), [3, 3, 3]))
    _check(torch.ops.mtlfw.subm_map.default, (idx, list(shape), [3, 3, 3]))
    p = km.plan()
    _check(torch.ops.mtlfw.plan_mirror.default, (p.offs, p.rows, p.idx, p.k))
    for with_table in (True, False):
        _check(torch.ops.mtlfw.conv_table.default, (idx, list(shape), [5, 10, 11], [3, 3, 3], [2, 2, 2], [1, 1, 1],
                                                    with_table))
    _check(torch.ops.mtlfw.conv_map.default, (idx, list(shape), [5, 10, 11], [3, 3, 3], [2, 2, 2], [1, 1, 1]))
    cm = build_conv_map(idx, shape, (3, 3, 3), (2, 2, 2), (1, 1, 1))
    m = cm.out_indices.shape[0]
    _check(torch.ops.mtlfw.conv_fill.default, (cm.table_t, m))
    _check(torch.ops.mtlfw.plan.default, (km.table, idx.shape[0]))
    _check(torch.ops.mtlfw.plan_from_transposed.default, (cm.table_t, m))
    keys = torch.tensor([0, 5, 20 * 22 + 3, 9 * 20 * 22 + 1], dtype=torch.long)
    _check(torch.ops.mtlfw.keys_to_coords.default, (keys, list(shape)))
    pts = torch.rand(500, 4, generator=g) * torch.tensor([8.0, 8.0, 4.0, 1.0])
    bidx = torch.randint(0, 2, (500,), generator=g)
    _check(torch.ops.mtlfw.voxelize.default, (pts, bidx, 2, [0.0, 0.0, 0.0], [0.5, 0.5, 0.5], [16, 16, 8], 5, 0))
    boxes = torch.tensor([[2.0, 2.0, 1.0, 2.0, 1.0, 1.5, 0.3], [6.0, 5.0, 2.0, 1.0, 1.0, 1.0, -1.0]])
    _check(torch.ops.mtlfw.points_in_boxes.default, (pts, boxes))


def test_convolution_operators_pass_opcheck_and_equal_the_pytorch_path():
    g = torch.Generator().manual_seed(1)
    shape = (9, 20, 22)
    idx = random_sites(800, shape, 2, g)
    km = build_subm_map(idx, shape, (3, 3, 3))
    n = idx.shape[0]
    x = torch.randn(n, 8, generator=g)
    w3 = torch.randn(27, 8, 6, generator=g)
    bias = torch.randn(6, generator=g)
    p = km.plan()
    for b, relu in ((None, False), (bias, True)):
        _check(torch.ops.mtlfw.gather_gemm.default, (x, p.offs, p.rows, p.idx, n, w3, b, relu))
    go = torch.randn(n, 6, generator=g)
    _check(torch.ops.mtlfw.gather_wgrad.default, (x, p.offs, p.rows, p.idx, n, 27, go))
    # through the wrappers (the operators), against index_select + matmul in fp64
    from mtlfw.ops.conv import _gemm_rows, _weight_grad

    got = native.gather_gemm(x, km.table, w3)
    want = _gemm_rows(x.double(), km.table, w3.double().reshape(-1, 6))
    assert (got.double() - want).abs().max() < 1e-4
    gw = native.gather_wgrad(x, km.table, go)
    assert (gw.double().reshape(-1, 6) - _weight_grad(x.double(), km.table, go.double())).abs().max() < 1e-3
    if native.dp_usable(x):
        xb = x.bfloat16()
        packed = native.pack_weight_bf16(w3)
        _check(torch.ops.mtlfw.dp_gather_gemm.default, (xb, p.offs, p.rows, p.idx, n, 27, packed[0], 6, packed[2],
                                                        False, bias, True))
        _check(torch.ops.mtlfw.dp_gather_wgrad.default, (xb, p.offs, p.rows, p.idx, n, 27, go.bfloat16()))
    if native.usable_bf16(x):
        packed = native.pack_weight_bf16(w3)
        _check(torch.ops.mtlfw.gather_gemm_bf16.default, (x.bfloat16(), km.table, *packed[:1], 6, packed[1],
                                                          packed[2], True, None, False))
        _check(torch.ops.mtlfw.gather_wgrad_bf16.default, (x.bfloat16(), km.table, go.bfloat16()))


def test_a_training_step_through_the_operators_gives_the_gradients_of_the_pytorch_path():
    """A SubMConv3d + SparseConv3d + inverse stack: forward and both gradients on the native
    operators equal the PyTorch path's within fp32 rounding."""
    import mtlfw.ops as sp

    g = torch.Generator().manual_seed(2)
    shape = (9, 20, 22)
    idx = random_sites(900, shape, 2, g)
    feats = torch.randn(idx.shape[0], 4, generator=g)
    net = sp.SparseSequential(sp.SubMConv3d(4, 8, 3, indice_key="s1"), sp.SparseConv3d(8, 8, 3, 2, 1, indice_key="d1"),
                              sp.SparseInverseConv3d(8, 4, 3, indice_key="d1"))

    def step():
        net.zero_grad()
        x = feats.clone().requires_grad_(True)
        out = net(sp.SparseConvTensor(x, idx, shape, 2)).features
        (out * torch.linspace(-1, 1, out.numel()).view_as(out)).sum().backward()
        return out.detach(), x.grad, [p.grad.clone() for p in net.parameters()]

    with sp.kernels_used() as ran:
        a = step()
    assert ran["fwd:native_fp32"] > 0 and ran["wgrad:native_fp32"] > 0
    import os
    from unittest import mock

    with mock.patch.dict(os.environ, {"MTLFW_NATIVE": "0"}), sp.kernels_used() as ran:
        b = step()
    assert ran["fwd:torch"] > 0 and not ran["fwd:native_fp32"]
    for u, v in zip([a[0], a[1], *a[2]], [b[0], b[1], *b[2]]):
        assert (u - v).abs().max() <= 1e-5 * max(1.0, float(v.abs().max()))


def test_a_training_step_compiles_as_one_graph_with_the_eager_gradients():
    """The convolutions' autograd function reads tables and plans resolved before it, so a
    training step (forward and backward through all three kinds of convolution and BatchNorm)
    compiles as one graph, with the eager outputs and gradients exactly (aot_eager)."""
    import torch._dynamo as dynamo
    from torch._dynamo.utils import counters

    import mtlfw.ops as sp

    g = torch.Generator().manual_seed(3)
    shape = (9, 20, 22)
    idx = random_sites(900, shape, 1, g)
    feats = torch.randn(idx.shape[0], 4, generator=g)

    class Net(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.seq = sp.SparseSequential(
                sp.SubMConv3d(4, 8, 3, indice_key="s1"), torch.nn.BatchNorm1d(8), torch.nn.ReLU(),
                sp.SparseConv3d(8, 8, 3, 2, 1, indice_key="d1"), sp.SparseInverseConv3d(8, 4, 3, indice_key="d1"))

        def forward(self, f, i):
            return self.seq(sp.SparseConvTensor(f, i, shape, 1, validate=False)).features

    net = Net()
    compiled = sp.compile_module(net, backend="aot_eager")

    def step(m):
        net.zero_grad()
        x = feats.clone().requires_grad_(True)
        out = m(x, idx)
        (out * torch.linspace(-1, 1, out.numel()).view_as(out)).sum().backward()
        return [out.detach(), x.grad, *(p.grad.clone() for p in net.parameters())]

    want = step(net)
    dynamo.reset()
    counters.clear()
    got = step(compiled)
    assert counters["stats"]["unique_graphs"] == 1 and not counters["graph_break"], dict(counters["graph_break"])
    for a, b in zip(got, want, strict=True):
        assert torch.equal(a, b)
