"""Forward parity with spconv 2.x (the reference), identical weights copied across."""

import zlib

import pytest
import torch
from ops_helpers import assert_same_sparse, random_sites, randomise_bn, single_thread

from mtlfw import ops
from mtlfw.backbones.unet3d import UNet3D

sp = pytest.importorskip("spconv.pytorch")

SHAPE = (11, 24, 19)

LAYERS = {
    "subm3": lambda m: m.SubMConv3d(4, 8, 3, bias=False, indice_key="k"),
    "subm311_bias": lambda m: m.SubMConv3d(4, 8, (3, 1, 1), bias=True),
    "subm5": lambda m: m.SubMConv3d(3, 5, 5, bias=False),
    "conv3_s2_p1": lambda m: m.SparseConv3d(4, 8, 3, 2, 1, bias=False),
    "conv3_s2_p0": lambda m: m.SparseConv3d(4, 8, 3, 2, 0, bias=True),
    "conv311_s211": lambda m: m.SparseConv3d(4, 8, (3, 1, 1), (2, 1, 1), 0, bias=False),
    "conv2_s2": lambda m: m.SparseConv3d(4, 6, 2, 2, 0, bias=False),
    "conv3_s1_p1": lambda m: m.SparseConv3d(4, 6, 3, 1, 1, bias=False),
    "conv_asym_stride": lambda m: m.SparseConv3d(4, 6, (3, 3, 1), (1, 2, 2), (1, 0, 0), bias=False),
}


def _pair(make):
    ref = make(sp)
    ours = make(ops)
    ours.load_state_dict(ref.state_dict())
    return ours, ref


@pytest.mark.parametrize("name", sorted(LAYERS))
@pytest.mark.parametrize("density", [0.02, 0.3])
def test_layer_matches_spconv_on_random_sites(name, density):
    g = torch.Generator().manual_seed(zlib.crc32(f"{name}{density}".encode()))
    n = int(density * 2 * SHAPE[0] * SHAPE[1] * SHAPE[2])
    idx = random_sites(n, SHAPE, 2, g)
    ours, ref = _pair(LAYERS[name])
    f = torch.randn(idx.shape[0], ours.in_channels, generator=g)
    with torch.no_grad(), single_thread():
        y_ref = ref(sp.SparseConvTensor(f, idx, list(SHAPE), 2))
    with torch.no_grad():
        y = ours(ops.SparseTensor(f, idx, SHAPE, 2))
    assert_same_sparse(y, y_ref)


def test_inverse_conv_matches_spconv():
    idx = random_sites(900, SHAPE, 2)
    f = torch.randn(idx.shape[0], 4)
    down_o, down_r = _pair(lambda m: m.SparseConv3d(4, 8, 3, 2, 1, bias=False, indice_key="d"))
    up_o, up_r = _pair(lambda m: m.SparseInverseConv3d(8, 5, 3, indice_key="d", bias=True))
    with torch.no_grad(), single_thread():
        y_ref = up_r(down_r(sp.SparseConvTensor(f, idx, list(SHAPE), 2)))
    with torch.no_grad():
        x = ops.SparseTensor(f, idx, SHAPE, 2)
        y = up_o(down_o(x))
    assert_same_sparse(y, y_ref)
    # the inverse restores the original sites in their original order
    assert y.indices is x.indices


def _unet_pair(in_ch=4):
    ref = randomise_bn(UNet3D(in_ch, bev=False, sparse_ops=sp)).eval()
    ours = UNet3D(in_ch, bev=False, sparse_ops=ops).eval()
    ours.load_state_dict(ref.state_dict())
    return ours, ref


def test_unet3d_backbone_matches_spconv_on_random_sites():
    shape = (21, 40, 36)
    idx = random_sites(6000, shape, 2)
    f = torch.randn(idx.shape[0], 4)
    ours, ref = _unet_pair()
    with torch.no_grad(), single_thread():
        y_ref = ref(sp.SparseConvTensor(f, idx, list(shape), 2)).voxel
    with torch.no_grad():
        y = ours(ops.SparseTensor(f, idx, shape, 2)).voxel
    assert_same_sparse(y, y_ref)


@pytest.mark.av2
def test_layers_and_unet_match_spconv_on_av2_sweeps(av2_sweeps):
    from conftest import FRONT_RANGE

    vox = ops.Voxelizer([0.1, 0.1, 0.1], FRONT_RANGE)
    v = vox(av2_sweeps)  # both sweeps as a batch of 2
    assert 50_000 < v.coords.shape[0] < 70_000
    f = v.features
    for name in ("subm3", "conv3_s2_p1", "conv311_s211"):
        ours, ref = _pair(LAYERS[name])
        with torch.no_grad(), single_thread():
            y_ref = ref(sp.SparseConvTensor(f, v.coords, list(v.spatial_shape), 2))
        with torch.no_grad():
            y = ours(v.to_sparse())
        assert_same_sparse(y, y_ref)
    ours, ref = _unet_pair()
    with torch.no_grad(), single_thread():
        y_ref = ref(sp.SparseConvTensor(f, v.coords, list(v.spatial_shape), 2)).voxel
    with torch.no_grad():
        y = ours(v.to_sparse()).voxel
    assert_same_sparse(y, y_ref)


def test_spconv_1x_checkpoint_layout_loads():
    ref = sp.SubMConv3d(3, 5, 3, bias=False)
    ours = ops.SubMConv3d(3, 5, 3, bias=False)
    sd = {"weight": ref.weight.detach().permute(1, 2, 3, 4, 0).contiguous()}  # RSCK: (kz, ky, kx, in, out)
    ops.load_spconv_state_dict(ours, sd, layout="RSCK")
    assert torch.equal(ours.weight, ref.weight)
    with pytest.raises(ValueError, match="expects"):
        ops.load_spconv_state_dict(ours, {"weight": torch.zeros(5, 3, 3, 3, 4)})


def test_sparse_ops_selected_from_the_config_give_the_same_outputs():
    """model.backbone.sparse_ops=spconv builds the same UNet3D on spconv's kernels: with our
    weights it gives our features (a Batch goes in either way)."""
    from hydra import compose, initialize_config_module
    from omegaconf import OmegaConf

    from mtlfw.apps.common import register_builtin
    from mtlfw.model import MultiTaskModel

    register_builtin()
    heads = {"fg": {"name": "fg"}}
    with initialize_config_module("mtlfw.conf", version_base="1.3"):
        a = compose("train", overrides=["+task=fg"])
        b = compose("train", overrides=["+task=fg", "model.backbone.sparse_ops=spconv"])
    ours = MultiTaskModel(OmegaConf.to_container(a.model.backbone, resolve=True), heads).eval()
    theirs = MultiTaskModel(OmegaConf.to_container(b.model.backbone, resolve=True), heads).eval()
    theirs.load_state_dict(ours.state_dict())
    assert isinstance(theirs.backbone.conv_input[0], sp.SubMConv3d)
    shape = (28, 400, 352)
    idx = random_sites(5000, shape, 1)

    class _B:  # the part of a Batch a backbone reads
        voxels = ops.SparseTensor(torch.randn(idx.shape[0], 4), idx, shape, 1)

    with torch.no_grad(), single_thread():
        y_ref = theirs.backbone(_B()).voxel
    with torch.no_grad():
        y = ours.backbone(_B()).voxel
    assert_same_sparse(y, y_ref)
    with pytest.raises(ValueError, match="sparse_ops must be 'mtlfw' or 'spconv', got 'cuda'"):
        MultiTaskModel({"name": "unet3d", "sparse_ops": "cuda"}, heads)


@pytest.mark.parametrize("sparse_ops", ["mtlfw", "spconv"])
def test_a_network_on_either_sparse_ops_deep_copies_and_pickles(sparse_ops):
    """EMA and SWA copy a model with copy.deepcopy, torch.save(model) pickles it: the sparse
    conv namespace a UNet3D was built on goes along (by name), and the copies compute the same."""
    import copy
    import io

    net = UNet3D(4, bev=False, sparse_ops=sparse_ops).eval()
    buf = io.BytesIO()
    torch.save(net, buf)
    buf.seek(0)
    copies = [copy.deepcopy(net), torch.load(buf, weights_only=False)]
    idx = random_sites(800, SHAPE, 1)
    f = torch.randn(idx.shape[0], 4)

    def run(m):
        x = ops.SparseTensor(f, idx, SHAPE, 1)
        with torch.no_grad(), single_thread():
            return m(x).voxel.features

    y = run(net)
    for c in copies:
        assert type(c.conv_input[0]) is type(net.conv_input[0])
        assert c._ops is net._ops
        assert torch.equal(run(c), y)


@pytest.mark.slow
def test_training_on_spconv_where_it_has_no_backward_says_so(tmp_path, cache_dir):
    """spconv's CPU build computes forward passes only: training on it fails before the first
    step with a message that says so and what to use, not deep in spconv's backward."""
    from conftest import run_app

    from mtlfw.backbones.unet3d import spconv_backward_error

    if spconv_backward_error("cpu") is None:
        pytest.skip("this spconv build runs backward passes on the CPU")
    res = run_app(["+task=[fg]", "model.backbone.sparse_ops=spconv", "trainer.max_epochs=1", "data.train_frames=2",
                   "data.val_frames=1", "data.beams=32", "logger.name=none", "trainer.enable_progress_bar=false",
                   f"data.cache_dir={cache_dir}", f"hydra.run.dir={tmp_path}"], ok=False)
    assert res.returncode != 0
    assert "model.backbone.sparse_ops=spconv cannot train on cpu: spconv runs no backward pass there" in res.stderr
    assert "sparse_ops=mtlfw" in res.stderr
