"""Gradients of the sparse convs against dense conv3d references, gradcheck, native = torch
path, and a small sparse network that trains on the CPU."""

import pytest
import torch
import torch.nn.functional as F
from ops_helpers import dense_weight, random_sites, read_at
from torch import nn

import mtlfw.ops.conv as conv_mod
from mtlfw import ops
from mtlfw.ops import native


def _grads_vs_dense(layer, x_feat, idx, shape, batch, dense_fn):
    f1 = x_feat.clone().requires_grad_(True)
    y = layer(ops.SparseTensor(f1, idx, shape, batch))
    g_out = torch.randn_like(y.features)
    (y.features * g_out).sum().backward()
    gw_ours = layer.weight.grad.clone()
    layer.weight.grad = None

    f2 = x_feat.clone().requires_grad_(True)
    dense_in = ops.SparseTensor(f2, idx, shape, batch).dense()
    out_dense = dense_fn(dense_in, dense_weight(layer.weight))
    ref = read_at(out_dense, y.indices)
    (ref * g_out).sum().backward()
    gw_ref = layer.weight.grad.clone()
    layer.weight.grad = None

    def rel(a, b):
        return ((a - b).abs().max() / b.abs().max().clamp(min=1e-12)).item()

    assert rel(y.features, ref) < 1e-4
    assert rel(f1.grad, f2.grad) < 1e-4
    assert rel(gw_ours, gw_ref) < 1e-4
    return y


@pytest.mark.parametrize("ksize", [3, (3, 1, 1), 5])
def test_subm_conv_grads_equal_dense_conv3d(ksize):
    shape = (7, 9, 8)
    idx = random_sites(150, shape, 2)
    layer = ops.SubMConv3d(3, 4, ksize, bias=False)
    pad = tuple(k // 2 for k in layer.kernel_size)
    x = torch.randn(idx.shape[0], 3)
    y = _grads_vs_dense(layer, x, idx, shape, 2, lambda d, w: F.conv3d(d, w, padding=pad))
    assert torch.equal(y.indices, idx)


@pytest.mark.parametrize(
    "ksize,stride,padding", [(3, 2, 1), (3, 2, 0), ((3, 1, 1), (2, 1, 1), 0), (2, 2, 0), (3, 1, 1)]
)
def test_strided_conv_grads_equal_dense_conv3d_at_active_sites(ksize, stride, padding):
    shape = (9, 10, 11)
    idx = random_sites(200, shape, 2)
    layer = ops.SparseConv3d(3, 4, ksize, stride, padding, bias=False)
    x = torch.randn(idx.shape[0], 3)
    y = _grads_vs_dense(
        layer, x, idx, shape, 2, lambda d, w: F.conv3d(d, w, stride=layer.stride, padding=layer.padding)
    )
    # the active output sites are exactly where the dense receptive field touches an input
    occ = ops.SparseTensor(torch.ones(idx.shape[0], 1), idx, shape, 2).dense()
    reach = F.conv3d(occ, torch.ones(1, 1, *layer.kernel_size), stride=layer.stride, padding=layer.padding)
    assert int((reach > 0).sum()) == y.indices.shape[0]


def test_inverse_conv_grads_equal_dense_transposed_conv():
    shape = (9, 10, 11)
    idx = random_sites(200, shape, 1)
    down = ops.SparseConv3d(3, 4, 3, 2, 1, bias=False, indice_key="d")
    up = ops.SparseInverseConv3d(4, 2, 3, indice_key="d", bias=False)
    x = ops.SparseTensor(torch.randn(idx.shape[0], 3), idx, shape, 1)
    with torch.no_grad():
        mid = down(x)
    h = mid.features.clone().requires_grad_(True)
    y = up(mid.replace_feature(h))
    g = torch.randn_like(y.features)
    (y.features * g).sum().backward()
    # dense reference: transposed conv of the coarse grid, read at the fine input sites
    h2 = mid.features.clone().requires_grad_(True)
    coarse = ops.SparseTensor(h2, mid.indices, mid.spatial_shape, 1).dense()
    w = up.weight.detach().clone().requires_grad_(True)
    out_pad = tuple(s - ((c - 1) * 2 - 2 + 3) for s, c in zip(shape, mid.spatial_shape))
    # conv_transpose3d weight layout: (C_in, C_out, kz, ky, kx)
    fine = F.conv_transpose3d(coarse, w.permute(4, 0, 1, 2, 3), stride=2, padding=1, output_padding=out_pad)
    ref = read_at(fine, idx)
    (ref * g).sum().backward()
    assert torch.allclose(y.features, ref, rtol=1e-4, atol=1e-5)
    assert torch.allclose(h.grad, h2.grad, rtol=1e-4, atol=1e-5)
    assert torch.allclose(up.weight.grad, w.grad, rtol=1e-4, atol=1e-5)


def test_gradcheck_all_three_convs():
    from torch.func import functional_call

    shape = (5, 6, 5)
    idx = random_sites(40, shape, 1)
    sub = ops.SubMConv3d(2, 3, 3, bias=True).double()
    down = ops.SparseConv3d(3, 2, 3, 2, 1, bias=False, indice_key="g").double()
    up = ops.SparseInverseConv3d(2, 2, 3, indice_key="g", bias=True).double()

    def fn(feat, w1, w2, w3):
        x = ops.SparseTensor(feat, idx, shape, 1)
        y = functional_call(sub, {"weight": w1, "bias": sub.bias}, (x,))
        z = functional_call(down, {"weight": w2}, (y,))
        return functional_call(up, {"weight": w3, "bias": up.bias}, (z,)).features

    feat = torch.randn(idx.shape[0], 2, dtype=torch.float64, requires_grad=True)
    ws = [m.weight.detach().clone().requires_grad_(True) for m in (sub, down, up)]
    assert torch.autograd.gradcheck(fn, (feat, *ws), eps=1e-6, atol=1e-6)


@pytest.mark.skipif(not native.available(), reason="no C compiler for the native kernels")
@pytest.mark.parametrize("cin,cout", [(4, 16), (16, 16), (32, 16), (12, 48), (32, 64), (64, 64), (128, 64), (200, 64), (7, 13), (3, 100)])
def test_native_kernels_equal_torch_path(cin, cout, monkeypatch):
    shape = (12, 30, 30)
    idx = random_sites(3000, shape, 2)
    layers = [ops.SubMConv3d(cin, cout, 3, bias=False), ops.SparseConv3d(cin, cout, 3, 2, 1, bias=False)]
    x = torch.randn(idx.shape[0], cin)
    for layer in layers:
        results = []
        for use in (True, False):
            monkeypatch.setattr(conv_mod, "_use_native", lambda t, use=use: use and t.dtype == torch.float32)
            monkeypatch.setattr(native, "usable", lambda *t, use=use: use)
            f = x.clone().requires_grad_(True)
            y = layer(ops.SparseTensor(f, idx, shape, 2))
            (y.features ** 2).sum().backward()
            results.append((y.indices.clone(), y.features.detach(), f.grad, layer.weight.grad.clone()))
            layer.weight.grad = None
        (i1, y1, g1, w1), (i2, y2, g2, w2) = results
        assert torch.equal(i1, i2)
        for a, b in ((y1, y2), (g1, g2), (w1, w2)):
            assert ((a - b).abs().max() / b.abs().max()).item() < 1e-5


@pytest.mark.skipif(not native.available(), reason="native kernels unavailable")
@pytest.mark.parametrize("n_out,k,n_in,valid,threads", [
    (3 * 128 + 37, 27, 500, 0.2, 2), (128, 5, 40, 0.9, 2), (90, 1, 7, 1.0, 2), (0, 27, 10, 0.5, 2), (300, 27, 300, 0.0, 2),
    # tiles enough to split over threads: each thread's run of groups moved down to its place
    (50 * 128 + 5, 27, 3000, 0.3, 3), (41 * 128, 3, 100, 0.02, 2), (40 * 128 + 1, 8, 64, 1.0, 4)])
def test_plan_holds_every_pair_of_the_table_grouped_by_tile_and_offset(n_out, k, n_in, valid, threads):
    """The kernels' plan: group (tile, offset) lists the tile's rows with an input at that offset,
    ascending, with that input; nothing else. Tail tiles, one offset, no rows, no pairs, and
    the same plan built on one thread or several."""
    g = torch.Generator().manual_seed(n_out + k)
    table = torch.randint(0, n_in, (n_out, k), generator=g)
    table[torch.rand(n_out, k, generator=g) >= valid] = n_in + torch.randint(0, 3, (1,), generator=g).item()  # none: >= n_in
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = native.plan(table, n_in)
        torch.set_num_threads(threads)
        p = native.plan(table, n_in)
    finally:
        torch.set_num_threads(before)
    pairs = int(p.offs[-1])
    assert torch.equal(one.offs, p.offs)
    assert torch.equal(one.rows[:pairs], p.rows[:pairs]) and torch.equal(one.idx[:pairs], p.idx[:pairs])
    tile = native.get_lib().mtlfw_tile_rows()
    tiles = -(-n_out // tile)
    assert p.offs.shape == (tiles * k + 1,) and p.offs[0] == 0
    assert p.offs[-1] == int((table < n_in).sum())
    for t in range(tiles):
        for o in range(k):
            s, e = int(p.offs[t * k + o]), int(p.offs[t * k + o + 1])
            rows = torch.arange(t * tile, min((t + 1) * tile, n_out))
            want = rows[table[rows, o] < n_in]
            assert torch.equal(p.rows[s:e].long() + t * tile, want)
            assert torch.equal(p.idx[s:e].long(), table[want, o])


@pytest.mark.skipif(not native.available(), reason="native kernels unavailable")
def test_a_kernel_map_keeps_its_plans_and_a_plan_of_another_table_is_refused():
    shape = (8, 20, 20)
    idx = random_sites(600, shape, 2)
    km = ops.build_conv_map(idx, shape, (3, 3, 3), (2, 2, 2), (1, 1, 1))
    assert km.plan() is km.plan() and km.plan(True) is km.plan(True) and km.plan() is not km.plan(True)
    x, w3 = torch.randn(idx.shape[0], 8), torch.randn(27, 8, 16)
    assert torch.equal(native.gather_gemm(x, km.table, w3, plan=km.plan()), native.gather_gemm(x, km.table, w3))
    with pytest.raises(ValueError, match="plan of a"):
        native.gather_gemm(torch.randn(km.out_indices.shape[0], 8), km.table_t, w3, plan=km.plan())


def test_small_sparse_network_trains_on_cpu():
    """spconv's CPU build cannot run a backward pass; ours trains."""
    g = torch.Generator().manual_seed(1)
    shape = (8, 16, 16)
    idx = random_sites(700, shape, 2, g)
    # target: a smooth function of position, per site
    pos = idx[:, 1:].float() / torch.tensor(shape)
    target = (torch.sin(6 * pos[:, 0]) + pos[:, 1] - pos[:, 2]).unsqueeze(1)
    feats = torch.cat([pos, torch.ones(idx.shape[0], 1)], 1)
    net = ops.SparseSequential(
        ops.SubMConv3d(4, 16, 3, bias=False, indice_key="s1"), nn.BatchNorm1d(16), nn.ReLU(),
        ops.SparseConv3d(16, 32, 3, 2, 1, bias=False, indice_key="c2"), nn.BatchNorm1d(32), nn.ReLU(),
        ops.SubMConv3d(32, 32, 3, bias=False, indice_key="s2"), nn.BatchNorm1d(32), nn.ReLU(),
        ops.SparseInverseConv3d(32, 16, 3, indice_key="c2", bias=False), nn.BatchNorm1d(16), nn.ReLU(),
        ops.SubMConv3d(16, 1, 1, bias=True),
    )
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    losses = []
    for _ in range(30):
        y = net(ops.SparseTensor(feats, idx, shape, 2))
        loss = F.mse_loss(y.features, target)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.3 * losses[0], losses


def test_sparse_training_is_bitwise_reproducible():
    """Gradients are sums in a fixed order (static row ranges for the weight gradient), so the
    same steps give the same weights whatever the thread timing."""
    g = torch.Generator().manual_seed(3)
    shape = (8, 40, 40)
    idx = random_sites(6000, shape, 2, g)
    feats = torch.randn(idx.shape[0], 8, generator=g)

    def run():
        torch.manual_seed(0)
        net = ops.SparseSequential(ops.SubMConv3d(8, 32, 3, bias=False), nn.ReLU(), ops.SparseConv3d(32, 64, 3, 2, 1, bias=False))
        opt = torch.optim.SGD(net.parameters(), lr=0.1)
        for _ in range(3):
            loss = net(ops.SparseTensor(feats, idx, shape, 2)).features.square().mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        return [p.detach().clone() for p in net.parameters()]

    a, b = run(), run()
    assert all(torch.equal(x, y) for x, y in zip(a, b))
