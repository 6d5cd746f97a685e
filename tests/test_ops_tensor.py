import pytest
import torch
from ops_helpers import random_sites

from mtlfw import ops


def test_validation_errors_name_the_problem():
    idx = random_sites(50, (4, 5, 6), 1)
    f = torch.randn(idx.shape[0], 3)
    bad = idx.clone()
    bad[0, 3] = 6
    with pytest.raises(ValueError, match=r"column 3 \(x\) spans .* must lie in \[0, 6\)"):
        ops.SparseTensor(f, bad, (4, 5, 6), 1)
    dup = torch.cat([idx, idx[:1]])
    with pytest.raises(ValueError, match="1 duplicate coordinate"):
        ops.SparseTensor(torch.randn(dup.shape[0], 3), dup, (4, 5, 6), 1)
    with pytest.raises(TypeError, match="int32/int64 \\(N, 4\\)"):
        ops.SparseTensor(f, idx.float(), (4, 5, 6), 1)
    with pytest.raises(TypeError, match="floating-point"):
        ops.SparseTensor(f.long(), idx, (4, 5, 6), 1)
    with pytest.raises(ValueError, match="indices but"):
        ops.SparseTensor(f[:-1], idx, (4, 5, 6), 1)
    with pytest.raises(ValueError, match="spatial_shape"):
        ops.SparseTensor(f, idx, (4, 5), 1)
    with pytest.raises(ValueError, match="batch"):
        ops.SparseTensor(f, idx, (4, 5, 6), 0)


def test_layer_errors():
    idx = random_sites(50, (4, 5, 6), 1)
    x = ops.SparseTensor(torch.randn(idx.shape[0], 3), idx, (4, 5, 6), 1)
    with pytest.raises(ValueError, match="expects 4 input channels"):
        ops.SubMConv3d(4, 8, 3)(x)
    with pytest.raises(KeyError, match="indice_key='nope'.*no forward map"):
        ops.SparseInverseConv3d(3, 3, 3, indice_key="nope")(x)
    ops.SubMConv3d(3, 3, 3, indice_key="s")(x)
    with pytest.raises(KeyError, match="holds a submanifold map"):
        ops.SparseInverseConv3d(3, 3, 3, indice_key="s")(x)
    y = ops.SparseConv3d(3, 3, 3, 2, 1, indice_key="d")(x)
    with pytest.raises(ValueError, match="kernel_size"):
        ops.SparseInverseConv3d(3, 3, (3, 1, 1), indice_key="d")(y)
    with pytest.raises(ValueError, match="already holds the map of a strided"):
        ops.SubMConv3d(3, 3, 3, indice_key="d")(x)
    with pytest.raises(ValueError, match="odd kernel"):
        ops.SubMConv3d(3, 3, 2)
    with pytest.raises(NotImplementedError, match="dilation"):
        ops.SparseConv3d(3, 3, 3, dilation=2)
    with pytest.raises(ValueError, match="empty output shape"):
        ops.SparseConv3d(3, 3, 7, 1, 0)(x)


def test_submanifold_layers_share_one_map():
    idx = random_sites(300, (6, 8, 8), 2)
    x = ops.SparseTensor(torch.randn(idx.shape[0], 4), idx, (6, 8, 8), 2)
    net = ops.SparseSequential(ops.SubMConv3d(4, 8, 3, indice_key="a"), torch.nn.ReLU(), ops.SubMConv3d(8, 8, 3, indice_key="a"))
    y = net(x)
    assert list(x.indice_dict) == ["a"] and y.indice_dict is x.indice_dict
    km = x.indice_dict["a"]
    ops.SubMConv3d(8, 8, 3, indice_key="a")(y)
    assert x.indice_dict["a"] is km  # reused, not rebuilt
    # without a key, maps are cached per kernel size and resolution
    ops.SubMConv3d(4, 4, 3)(x)
    ops.SubMConv3d(4, 4, 3)(x)
    assert len(x.indice_dict) == 2


def test_dense_height_compression_and_pillar_scatter():
    idx = torch.tensor([[0, 1, 2, 3], [1, 0, 0, 0]], dtype=torch.int32)
    f = torch.tensor([[1.0, 2.0], [3.0, 4.0]], requires_grad=True)
    x = ops.SparseTensor(f, idx, (2, 3, 4), 2)
    d = x.dense()
    assert d.shape == (2, 2, 2, 3, 4)
    assert d[0, :, 1, 2, 3].tolist() == [1.0, 2.0] and d.sum().item() == 10.0
    bev = ops.height_compression(x)
    assert bev.shape == (2, 4, 3, 4)
    assert bev[0, 0 * 2 + 1, 2, 3].item() == 1.0 and bev[0, 1 * 2 + 1, 2, 3].item() == 2.0
    bev.sum().backward()
    assert torch.equal(f.grad, torch.ones(2, 2))
    # many sites: the dense grid with height folded into channels, laid out channels_last, and its gradient
    g = torch.Generator().manual_seed(0)
    idx = torch.unique(torch.stack([torch.randint(0, s, (3000,), generator=g) for s in (2, 5, 30, 40)], 1), dim=0).int()
    fm = torch.randn(idx.shape[0], 7, generator=g, requires_grad=True)
    xm = ops.SparseTensor(fm, idx, (5, 30, 40), 2)
    bevm = ops.height_compression(xm)
    assert torch.equal(bevm, xm.dense().reshape(2, 35, 30, 40))
    assert bevm.is_contiguous(memory_format=torch.channels_last)
    up = torch.randn(2, 35, 30, 40, generator=g)
    (bevm * up).sum().backward()
    grad, fm.grad = fm.grad.clone(), None
    (xm.dense().reshape(2, 35, 30, 40) * up).sum().backward()
    assert torch.equal(grad, fm.grad)
    canvas = ops.pillar_scatter(f, torch.tensor([[0, 1, 2], [1, 0, 3]]), 2, (2, 4))
    assert canvas.shape == (2, 2, 2, 4) and canvas[1, :, 0, 3].tolist() == [3.0, 4.0]
    with pytest.raises(ValueError, match="outside the canvas"):
        ops.pillar_scatter(f, torch.tensor([[0, 1, 2], [1, 2, 3]]), 2, (2, 4))
    with pytest.raises(ValueError, match="share one"):
        ops.pillar_scatter(f, torch.tensor([[0, 1, 2], [0, 1, 2]]), 2, (2, 4))
