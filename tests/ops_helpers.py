"""Shared helpers for the sparse-op tests."""

import contextlib

import torch

from mtlfw.ops.sparse_tensor import linear_keys


def random_sites(n, shape, batch_size=2, generator=None):
    """Unique random (batch, z, y, x) int32 sites."""
    g = generator
    c = torch.stack(
        [torch.randint(0, batch_size, (n,), generator=g)] + [torch.randint(0, s, (n,), generator=g) for s in shape], 1
    )
    return torch.unique(c, dim=0).int()


def rel_err(a, b):
    """Largest absolute difference over the reference's largest magnitude (on the CPU, in fp64)."""
    a, b = a.detach().double().cpu(), b.detach().double().cpu()
    return ((a - b).abs().max() / b.abs().max().clamp(min=1e-12)).item()


def randomise_bn(net):
    """Non-trivial BatchNorm1d running statistics and affine scales, so that checks cover them."""
    from torch import nn

    for mod in net.modules():
        if isinstance(mod, nn.BatchNorm1d):
            mod.running_mean.uniform_(-0.1, 0.1)
            mod.running_var.uniform_(0.5, 1.5)
            if mod.affine:
                mod.weight.data.uniform_(0.5, 1.5)
    return net


def read_at(dense, idx):
    """Rows of a dense (B, C, D, H, W) grid at the (batch, z, y, x) sites ``idx``: (N, C)."""
    i = idx.long()
    return dense[i[:, 0], :, i[:, 1], i[:, 2], i[:, 3]]


def dense_weight(w):
    """A sparse conv weight in conv3d's layout: ours (C_out, kz, ky, kx, C_in) -> (C_out, C_in, kz, ky, kx)."""
    return w.permute(0, 4, 1, 2, 3)


def sort_by_site(indices, features, spatial_shape):
    keys = linear_keys(indices, spatial_shape)
    order = keys.argsort()
    return keys[order], features[order]


def assert_same_sparse(ours, ref, rtol=1e-4):
    """Same site set (any order) and features within ``rtol`` of the reference's scale."""
    assert tuple(ours.spatial_shape) == tuple(int(s) for s in ref.spatial_shape)
    ka, fa = sort_by_site(ours.indices, ours.features, ours.spatial_shape)
    kb, fb = sort_by_site(ref.indices, ref.features, ours.spatial_shape)
    assert ka.shape == kb.shape, f"{ka.numel()} sites vs reference {kb.numel()}"
    assert torch.equal(ka, kb), "site sets differ"
    scale = fb.abs().max().clamp(min=1e-12)
    err = ((fa - fb).abs().max() / scale).item()
    assert err <= rtol, f"relative feature error {err:.3g} > {rtol}"
    return err


@contextlib.contextmanager
def single_thread():
    """spconv's CPU kernels race when torch runs more than one intra-op thread (its results
    then change from run to run), so the reference is always run single-threaded."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)


@contextlib.contextmanager
def pytorch_path():
    """The sparse convolutions on the pure-PyTorch path (index_select + matmul): the native fp32,
    AMX and AVX512-BF16 kernels off."""
    import mtlfw.ops.conv as conv_mod

    orig = conv_mod._use_native, conv_mod._use_amx, conv_mod._use_dp
    conv_mod._use_native = lambda x: False
    conv_mod._use_amx = lambda x, table: False
    conv_mod._use_dp = lambda x: False
    try:
        yield
    finally:
        conv_mod._use_native, conv_mod._use_amx, conv_mod._use_dp = orig
