"""Inference fusion and kernel-map builders: a convolution with its eval-mode BatchNorm folded
in and the ReLU in the kernel epilogue gives the unfused network's features; the bitmap
strided-map builder gives the hash-table builder's and the pure-PyTorch builder's maps."""

import contextlib

import pytest
import torch
from ops_helpers import pytorch_path, random_sites

import mtlfw.ops.conv as conv_mod
from mtlfw import ops
from mtlfw.backbones.unet3d import UNet3D
from mtlfw.ops import kernel_map, native

SHAPE = (41, 80, 80)


def _rel(a, b):
    return ((a.double() - b.double()).abs().max() / b.double().abs().max().clamp(min=1e-12)).item()


@pytest.fixture(scope="module")
def trained_unet():
    """A UNet3D whose BatchNorms have non-trivial running statistics and affine parameters."""
    torch.manual_seed(0)
    idx = random_sites(8000, SHAPE, 2, torch.Generator().manual_seed(0))
    feats = torch.randn(idx.shape[0], 4, generator=torch.Generator().manual_seed(1))
    net = UNet3D(4, bev=True, grid_shape=SHAPE)
    for m in net.modules():
        if isinstance(m, torch.nn.BatchNorm1d) and m.affine:
            torch.nn.init.uniform_(m.weight, 0.5, 1.5)
            torch.nn.init.uniform_(m.bias, -0.2, 0.2)
    net.train()
    with torch.no_grad():
        for _ in range(3):
            net(ops.SparseTensor(feats, idx, SHAPE, 2))
    return net.eval(), feats, idx


@pytest.mark.parametrize("path", ["native", "torch"])
@pytest.mark.parametrize("dtype", ["fp32", "bf16"])
def test_fused_inference_equals_the_unfused_network(trained_unet, path, dtype, monkeypatch):
    if path == "native" and not native.available():
        pytest.skip("no native kernels")
    net, feats, idx = trained_unet
    bf16 = dtype == "bf16"
    with pytorch_path() if path == "torch" else contextlib.nullcontext(), \
            torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        ref = net(ops.SparseTensor(feats, idx, SHAPE, 2))  # autograd on: nothing folded
        calls = []
        orig = conv_mod._SparseConvBase.forward_fused
        monkeypatch.setattr(conv_mod._SparseConvBase, "forward_fused", lambda *a, **k: calls.append(1) or orig(*a, **k))
        with torch.no_grad():
            out = net(ops.SparseTensor(feats, idx, SHAPE, 2))
    assert len(calls) == 28  # every conv of the encoder, decoder and BEV branch ran fused
    # fp32: the same sums in another order; bf16: the same, rounded to bf16 at each layer
    tol = 2e-2 if bf16 else 1e-5
    assert _rel(out.voxel.features, ref.voxel.features.detach()) < tol
    assert _rel(out.bev, ref.bev.detach()) < tol


def test_a_changed_weight_or_running_statistic_refolds(trained_unet):
    net, feats, idx = trained_unet
    layer = net.conv1[0]
    with torch.no_grad():
        a = net(ops.SparseTensor(feats, idx, SHAPE, 2)).voxel.features
        layer.weight.mul_(1.5)
        b = net(ops.SparseTensor(feats, idx, SHAPE, 2)).voxel.features
        net.conv1[1].running_mean.add_(0.3)
        c = net(ops.SparseTensor(feats, idx, SHAPE, 2)).voxel.features
        ref = net.eval()(ops.SparseTensor(feats, idx, SHAPE, 2)).voxel.features
        layer.weight.div_(1.5)
        net.conv1[1].running_mean.sub_(0.3)
    assert not torch.equal(a, b) and not torch.equal(b, c)
    assert torch.equal(c, ref)
    with torch.enable_grad():
        unfused = net(ops.SparseTensor(feats, idx, SHAPE, 2)).voxel.features.detach()
    assert _rel(a, unfused) < 1e-5


@pytest.mark.parametrize("ks,stride,pad", [((3, 3, 3), (2, 2, 2), (1, 1, 1)), ((3, 1, 1), (2, 1, 1), (0, 0, 0)),
                                           ((2, 2, 2), (2, 2, 2), (0, 0, 0)), ((3, 3, 3), (1, 2, 2), (0, 1, 1)),
                                           ((5, 3, 4), (3, 1, 2), (2, 0, 3))])
def test_bitmap_strided_map_equals_the_hash_and_the_torch_builders(ks, stride, pad, monkeypatch):
    if not native.available():
        pytest.skip("no native kernels")
    shape = (20, 64, 64)
    idx = random_sites(5000, shape, 3, torch.Generator().manual_seed(2))
    bitmap = kernel_map.build_conv_map(idx, shape, ks, stride, pad)
    monkeypatch.setattr(native.kernel_map, "BITMAP_MAX_CELLS", 0)
    hashed = kernel_map.build_conv_map(idx, shape, ks, stride, pad)
    monkeypatch.setattr(native, "usable", lambda *t: False)
    pure = kernel_map.build_conv_map(idx, shape, ks, stride, pad)
    for other in (hashed, pure):
        assert torch.equal(bitmap.table, other.table)
        assert torch.equal(bitmap.table_t, other.table_t)
        assert torch.equal(bitmap.out_indices.long(), other.out_indices.long())


def _same_pairs(got, want) -> int:
    pairs = int(want.offs[-1])
    assert (got.n_out, got.k, got.n_in) == (want.n_out, want.k, want.n_in)
    assert torch.equal(got.offs, want.offs)
    assert torch.equal(got.rows[:pairs], want.rows[:pairs]) and torch.equal(got.idx[:pairs], want.idx[:pairs])
    return pairs


@pytest.mark.parametrize("ks,stride,pad", [((3, 3, 3), (2, 2, 2), (1, 1, 1)), ((3, 1, 1), (2, 1, 1), (0, 0, 0)),
                                           ((5, 3, 4), (3, 1, 2), (2, 0, 3))])
@pytest.mark.parametrize("threads", [1, 2, 3])
@pytest.mark.parametrize("builder", ["bitmap", "hash", "tables first"])
def test_a_strided_maps_plans_made_with_it_equal_the_plans_of_its_tables(ks, stride, pad, threads, builder,
                                                                          monkeypatch):
    """Both plans a native strided map is built with (the forward one, and the transposed one of
    the inverse conv and the input gradient) are the plans of its two tables, pair for pair, on
    any thread count and either builder, and so are the plans of a map built with its tables
    (as on AMX CPUs); for inputs out of key order the forward plan cannot be read down the
    inputs and is built through the table instead: the same pairs."""
    if not native.available():
        pytest.skip("no native kernels")
    if builder == "hash":
        monkeypatch.setattr(native.kernel_map, "BITMAP_MAX_CELLS", 0)
    monkeypatch.setattr(kernel_map, "_tables_first", lambda: builder == "tables first")
    shape = (20, 64, 64)
    idx = random_sites(9000, shape, 3, torch.Generator().manual_seed(7))
    shuffled = idx[torch.randperm(idx.shape[0], generator=torch.Generator().manual_seed(8))]
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(threads)
        for sites in (idx, shuffled):
            km = kernel_map.build_conv_map(sites, shape, ks, stride, pad)
            assert km._table is None  # the native builder leaves it to first use
            got, got_t = km.plan(), km.plan(transposed=True)
            assert km._table is None  # ... which the plans did not need
            m = km.out_indices.shape[0]
            assert _same_pairs(got, native.plan(km.table, sites.shape[0])) > 0
            assert _same_pairs(got_t, native.plan(km.table_t, m)) > 0
    finally:
        torch.set_num_threads(before)


@pytest.mark.parametrize("ks,sites,shape", [((3, 3, 3), 1200, (6, 9, 11)), ((1, 3, 3), 1200, (6, 9, 11)),
                                             ((3, 1, 1), 1200, (6, 9, 11)), ((3, 3, 1), 1200, (6, 9, 11)),
                                             ((5, 5, 5), 1200, (6, 9, 11)), ((1, 1, 1), 1200, (6, 9, 11)),
                                             ((3, 5, 7), 1200, (6, 9, 11)),
                                             # enough sites for two threads, whose ranges split z slices
                                             ((3, 3, 3), 12000, (9, 40, 50))])
def test_native_submanifold_map_equals_the_torch_builder_on_sorted_and_unsorted_sites(ks, sites, shape, monkeypatch):
    """The native builder's dense planes and merge-join (sorted sites) and its hash table
    (unsorted sites) against the searchsorted builder, at every face of the grid; the plan each
    hands over without a table, and the transposed plan mirrored from it, are the plans of the
    tables, pair for pair."""
    if not native.available():
        pytest.skip("no native kernels")
    # dense enough (10-40 % of the cells) that every face and offset is hit
    idx = random_sites(sites, shape, 2, torch.Generator().manual_seed(4))
    shuffled = idx[torch.randperm(idx.shape[0], generator=torch.Generator().manual_seed(5))]
    native_maps = [kernel_map.build_subm_map(x, shape, ks) for x in (idx, shuffled)]  # planes, hash table
    monkeypatch.setattr(native.kernel_map, "SUBM_PLANE_MAX_BYTES", 0)
    native_maps.append(kernel_map.build_subm_map(idx, shape, ks))  # the merge-join over sorted keys
    monkeypatch.setattr(kernel_map, "_tables_first", lambda: True)  # as on AMX CPUs: the table first
    native_maps.append(kernel_map.build_subm_map(idx, shape, ks))
    monkeypatch.setattr(kernel_map, "_tables_first", lambda: False)
    assert all(m._table is None for m in native_maps[:3])  # plans alone: tables built when read
    for x, got in zip((idx, shuffled, idx, idx), native_maps):
        assert _same_pairs(got.plan(), native.plan(got.table, x.shape[0])) > 0
        assert _same_pairs(got.plan(transposed=True), native.plan(got.table_t, x.shape[0])) > 0
    monkeypatch.setattr(native, "usable", lambda *t: False)
    for x, got in zip((idx, shuffled, idx, idx), native_maps):
        ref = kernel_map.build_subm_map(x, shape, ks)
        assert torch.equal(got.table, ref.table)
        assert torch.equal(got.table_t, ref.table_t)
        assert (got.table < x.shape[0]).float().mean() > 0.1  # neighbours found, not only "none"


def _trained_bev2d():
    from mtlfw.backbones.bev2d import BEVBackbone2D

    torch.manual_seed(0)
    m = BEVBackbone2D(24, layer_nums=(2, 1), filters=(16, 32), upsample_filters=(16, 16))
    opt = torch.optim.SGD(m.parameters(), lr=0.1)
    for _ in range(3):  # BN running statistics and weights move away from their initial values
        loss = m(torch.randn(2, 24, 16, 24)).square().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return m.eval()


def test_dense_folding_inference_equals_the_unfolded_layers():
    """BEV 2D backbone (convs, a transposed conv, BN, ReLU): folded inference against the same
    eval-mode layers run one by one (autograd on, so nothing folds)."""
    m = _trained_bev2d()
    x = torch.randn(2, 24, 16, 24)
    with torch.enable_grad():
        ref = m(x).detach()
    with torch.no_grad():
        out = m(x)
    assert ref.abs().max() > 0.05
    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-5)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        out16 = m(x)
    assert out16.dtype == torch.bfloat16
    # bf16 (8 mantissa bits) through 5 layers: within 2 % of the largest activation
    err = (out16.float() - ref).abs().max() / ref.abs().max()
    assert 1e-4 < err < 0.02, err
    # the folded weights are a cache, not state: checkpoints keep nn.Sequential's keys
    plain = {k: v for k, v in m.state_dict().items()}
    assert not any("fold" in k for k in plain)
    assert "blocks.0.0.weight" in plain and "deblocks.1.1.running_var" in plain


def test_dense_folding_refolds_after_a_change():
    m = _trained_bev2d()
    x = torch.randn(1, 24, 16, 24)
    with torch.no_grad():
        before = m(x)
        m.blocks[0][1].running_mean.add_(0.5)  # a running statistic
        after = m(x)
        with torch.enable_grad():
            ref = m(x).detach()
        torch.testing.assert_close(after, ref, rtol=1e-5, atol=1e-5)
        assert (after - before).abs().max() > 1e-3
        m.deblocks[1][0].weight.mul_(2)  # a transposed conv's weight
        with torch.enable_grad():
            ref = m(x).detach()
        torch.testing.assert_close(m(x), ref, rtol=1e-5, atol=1e-5)
