"""The PyTorch path of the sparse ops, and the whole model, on every device at hand.

The native kernels serve CPU tensors only; on any other device (CUDA) the kernel maps, the
voxelizer and the convolutions run as plain PyTorch ops. Each test runs twice: on the CPU with
the native library switched off (``MTLFW_NATIVE=0``: the code a GPU runs, checked on every
machine) and on CUDA when a device is present. References are spconv's CPU kernels (layers,
UNet3D inference), torch's dense conv3d in fp64 (gradients) and the native CPU path (UNet3D
training, the whole model); TF32 is off on CUDA so that fp32 means fp32.
"""

import contextlib
import copy
import json
import os
import zlib

import pytest
import torch
from conftest import run_app
from ops_helpers import (
    assert_same_sparse,
    dense_weight,
    random_sites,
    randomise_bn,
    read_at,
    rel_err,
    single_thread,
)
from torch import nn

from mtlfw import ops
from mtlfw.backbones.unet3d import UNet3D

sp = pytest.importorskip("spconv.pytorch")

DEVICES = [
    pytest.param("cpu", id="cpu-torch-path"),
    pytest.param("cuda", id="cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")),
]
SHAPE = (11, 24, 19)


@contextlib.contextmanager
def native(on: bool):
    """The native CPU library on or off (``MTLFW_NATIVE``) for the code inside."""
    old = os.environ.get("MTLFW_NATIVE")
    os.environ["MTLFW_NATIVE"] = "1" if on else "0"
    try:
        yield
    finally:
        if old is None:
            del os.environ["MTLFW_NATIVE"]
        else:
            os.environ["MTLFW_NATIVE"] = old


@pytest.fixture(params=DEVICES)
def device(request, monkeypatch):
    if request.param == "cuda":
        monkeypatch.setattr(torch.backends.cuda.matmul, "allow_tf32", False)
        monkeypatch.setattr(torch.backends.cudnn, "allow_tf32", False)
    return torch.device(request.param)


def _close_grad(a, b, tol=0.02, floor=0.0):
    """A gradient through a deep ReLU network against its reference, in the Frobenius norm.
    ReLU's derivative jumps at 0: where rounding puts a pre-activation on the other side of 0
    (about one in a million; on the +task=all model the native fp32 kernels flip one against
    fp64 and change 191 of 198k entries of a gradient by O(1) while the rest agree to 1e-6),
    the largest entry-wise error is O(1) while the norm moves by 6e-3 (measured). A wrong map or
    kernel moves the norm by O(1).

    ``floor``: an absolute allowance, for a parameter whose gradient is a near-cancelling sum
    (a bias before a difference, as the facing head's last one: about 1e-9 where the model's
    gradient is O(1)), which the float order of the CPU at hand decides (-5.6e-9 on an AMD
    EPYC against -1.9e-9 on the native path); callers scale it to the whole gradient's norm."""
    a, b = a.detach().double().cpu(), b.detach().double().cpu()
    if b.norm() < 1e-12 and floor == 0.0:  # an exactly cancelling gradient (a bias before a difference)
        return bool(a.abs().max() < 1e-6)
    return (a - b).norm().item() <= tol * b.norm().item() + floor


LAYERS = {
    "subm3": lambda m: m.SubMConv3d(4, 8, 3, bias=False, indice_key="k"),
    "subm5_bias": lambda m: m.SubMConv3d(3, 5, 5, bias=True),
    "conv3_s2_p1": lambda m: m.SparseConv3d(4, 8, 3, 2, 1, bias=False),
    "conv2_s2_bias": lambda m: m.SparseConv3d(4, 6, 2, 2, 0, bias=True),
    "conv_asym_stride": lambda m: m.SparseConv3d(4, 6, (3, 3, 1), (1, 2, 2), (1, 0, 0), bias=False),
}


def _dense_reference(layer, f, idx, sites, upstream):
    """fp64 outputs at ``sites`` and gradients of sum(out * upstream) through torch's dense conv3d."""
    import torch.nn.functional as F

    f = f.double().requires_grad_(True)
    w = layer.weight.detach().cpu().double().requires_grad_(True)
    bias = None if layer.bias is None else layer.bias.detach().cpu().double().requires_grad_(True)
    dense = ops.SparseTensor(f, idx, SHAPE, 2).dense()
    pad = tuple(k // 2 for k in layer.kernel_size) if layer.subm else layer.padding
    out = read_at(F.conv3d(dense, dense_weight(w), bias, stride=layer.stride, padding=pad), sites)
    (out * upstream.double()).sum().backward()
    return out, f.grad, w.grad, None if bias is None else bias.grad


@pytest.mark.parametrize("name", sorted(LAYERS))
def test_layer_forward_and_gradients(device, name):
    """Each layer kind: the forward against spconv's CPU kernels, the input, weight and bias
    gradients against torch's dense conv3d in fp64."""
    g = torch.Generator().manual_seed(zlib.crc32(name.encode()))
    idx = random_sites(int(0.2 * 2 * SHAPE[0] * SHAPE[1] * SHAPE[2]), SHAPE, 2, g)
    ref = LAYERS[name](sp)
    ours = LAYERS[name](ops)
    ours.load_state_dict(ref.state_dict())
    ours.to(device)
    f = torch.randn(idx.shape[0], ours.in_channels, generator=g)
    with torch.no_grad(), single_thread():
        y_ref = ref(sp.SparseConvTensor(f, idx, list(SHAPE), 2))

    fo = f.to(device, copy=True).requires_grad_(True)
    with native(False):
        y = ours(ops.SparseTensor(fo, idx.to(device), SHAPE, 2))
        assert y.features.device.type == device.type
        upstream = torch.randn(y.features.shape, generator=g)
        (y.features * upstream.to(device)).sum().backward()
    assert_same_sparse(ops.SparseTensor(y.features.detach().cpu(), y.indices.cpu(), y.spatial_shape, 2), y_ref)
    out_d, gf, gw, gb = _dense_reference(ours, f, idx, y.indices.cpu(), upstream)
    assert rel_err(y.features, out_d) < 1e-5
    assert rel_err(fo.grad, gf) < 1e-5
    assert rel_err(ours.weight.grad, gw) < 1e-5
    if gb is not None:
        assert rel_err(ours.bias.grad, gb) < 1e-5


def test_unet3d_inference_matches_spconv_and_gradients_fp64(device):
    """The whole UNet3D (strided, submanifold and inverse convs, shared maps): inference (BN
    folded, ReLU fused) against spconv, and a forward + backward with autograd on (nothing
    folded) against the same network in fp64. BN in eval mode: at random initialisation
    batch statistics make the gradients ill-conditioned (fp32 on either path, native or
    PyTorch, then differs from fp64 by up to 1e-2 in places; with running statistics by 3e-6)."""
    shape = (21, 40, 36)
    idx = random_sites(5000, shape, 2)
    f = torch.randn(idx.shape[0], 4)
    ref = randomise_bn(UNet3D(4, bev=False, sparse_ops=sp)).eval()
    ours = UNet3D(4, bev=False, sparse_ops=ops).eval()
    ours.load_state_dict(ref.state_dict())
    ours.to(device)
    with torch.no_grad(), single_thread():
        y_ref = ref(sp.SparseConvTensor(f, idx, list(shape), 2)).voxel
    with torch.no_grad(), native(False):
        y = ours(ops.SparseTensor(f.to(device), idx.to(device), shape, 2)).voxel
    assert_same_sparse(ops.SparseTensor(y.features.cpu(), y.indices.cpu(), shape, 2), y_ref)

    f64 = copy.deepcopy(ours).cpu().double()
    fr, fo = f.double().requires_grad_(True), f.to(device, copy=True).requires_grad_(True)
    upstream = torch.randn(idx.shape[0], 16)
    out_r = f64(ops.SparseTensor(fr, idx, shape, 2)).voxel.features
    (out_r * upstream.double()).sum().backward()
    with native(False):
        out_o = ours(ops.SparseTensor(fo, idx.to(device), shape, 2)).voxel.features
        (out_o * upstream.to(device)).sum().backward()
    assert rel_err(out_o, out_r) < 1e-5
    assert _close_grad(fo.grad, fr.grad)
    grads_r = dict(f64.named_parameters())
    for name, p in ours.named_parameters():
        assert _close_grad(p.grad, grads_r[name].grad), name


def test_bf16_autocast_on_the_torch_path(device):
    """Under bf16 autocast the convolutions compute in bf16 (torch's bf16 matmul, fp32
    accumulation) and the weight gradients stay fp32; outputs and gradients are those of the
    native CPU bf16 path (the AMX kernels, or the fp32 kernels on bf16 values) within 1 %
    (measured 0.2-0.3 %; both are 3-16 % from fp32 in the first layers' gradients)."""
    net = randomise_bn(ops.SparseSequential(
        ops.SubMConv3d(4, 16, 3, indice_key="s1"), nn.BatchNorm1d(16), nn.ReLU(),
        ops.SparseConv3d(16, 32, 3, 2, 1, indice_key="d1"), nn.BatchNorm1d(32), nn.ReLU(),
        ops.SubMConv3d(32, 32, 3, indice_key="s2"), nn.BatchNorm1d(32), nn.ReLU(),
        ops.SparseInverseConv3d(32, 16, 3, indice_key="d1"),
    )).eval()
    idx = random_sites(3000, SHAPE, 2)
    f = torch.randn(idx.shape[0], 4)
    upstream = torch.randn(idx.shape[0], 16)

    def run(net, dev, use_native):
        with native(use_native), torch.autocast(dev.type, dtype=torch.bfloat16):
            out = net(ops.SparseTensor(f.to(dev), idx.to(dev), SHAPE, 2)).features
        assert out.dtype == torch.bfloat16
        (out.float() * upstream.to(dev)).sum().backward()
        assert all(p.grad.dtype == torch.float32 for p in net.parameters())
        return [out.float()] + [p.grad for p in net.parameters()]

    ref = run(copy.deepcopy(net), torch.device("cpu"), True)
    got = run(net.to(device), device, False)
    assert rel_err(got[0], ref[0]) < 0.01
    for a, b in zip(got[1:], ref[1:]):
        assert _close_grad(a, b, 0.01)


def _leaves(tree, prefix=""):
    """(path, tensor) of every tensor in nested dicts / lists / tuples."""
    if isinstance(tree, torch.Tensor):
        yield prefix, tree
    elif isinstance(tree, dict):
        for k, v in tree.items():
            yield from _leaves(v, f"{prefix}/{k}")
    elif isinstance(tree, (list, tuple)):
        for i, v in enumerate(tree):
            yield from _leaves(v, f"{prefix}/{i}")


#: the models of the model-level device test: the default six-head one and the detection models
MODELS = {
    "all-six-heads": ["+task=all"],
    "lidarbev-od": ["+task=od", "model=lidarbev"],
    "pointpillars-od": ["+task=od", "model=pointpillars"],
    "unet3d-od-voxel": ["+task=od_voxel"],
}


@pytest.fixture(scope="module", params=sorted(MODELS))
def model_and_batch(request, cache_dir):
    """A model composed as ``python -m mtlfw.train`` builds it, one small training batch, and
    its task names."""
    from hydra import compose, initialize_config_module
    from omegaconf import OmegaConf

    from mtlfw.apps.common import build_datamodule, register_builtin
    from mtlfw.model import MultiTaskModel

    register_builtin()
    with initialize_config_module("mtlfw.conf", version_base="1.3"):
        cfg = compose("train", overrides=[*MODELS[request.param], "data.beams=32", "data.train_frames=2",
                                          "data.val_frames=1", "data.batch_size=1", f"data.cache_dir={cache_dir}"])
    torch.manual_seed(0)
    model = MultiTaskModel(OmegaConf.to_container(cfg.model.backbone, resolve=True),
                           OmegaConf.to_container(cfg.heads, resolve=True))
    dm = build_datamodule(cfg, model.label_names())
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    # running statistics = this batch's, so that eval-mode activations have the training scale
    bns = [m for m in model.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    for m in bns:
        m.reset_running_stats()
        m.momentum = None  # a cumulative average: after one pass, the batch's statistics
    with torch.no_grad():
        model.train()(batch)
    for m in bns:
        m.momentum = 0.1
    return model, batch, set(cfg.heads)


@pytest.mark.slow
def test_models_train_and_predict_as_on_the_native_cpu_path(device, model_and_batch):
    """A model on the device (the six-head +task=all one and the detection models: LidarBEV,
    PointPillars, UNet3D-OD): every task's loss, every parameter's gradient and every head's
    output as the native CPU path gives them (BN on running statistics, see the UNet3D test),
    decoding on the device, and a training-mode step (batch statistics) with finite losses and
    gradients."""
    model, batch, tasks = model_and_batch
    ref = copy.deepcopy(model).eval()
    with native(True):
        losses_r = ref.losses(ref(batch), batch)
        sum(losses_r.values()).backward()
        with torch.no_grad():
            out_r = ref(batch)
    dev = copy.deepcopy(model).to(device).eval()
    b = batch.to(device)
    with native(False):
        losses = dev.losses(dev(b), b)
        sum(losses.values()).backward()
        with torch.no_grad():
            out = dev(b)
            pred = dev.predict(b)
    assert set(losses) == set(losses_r) == tasks
    for t in losses:
        assert rel_err(losses[t], losses_r[t]) < 1e-5, (t, losses[t], losses_r[t])
    grads_r = dict(ref.named_parameters())
    # the float order of the CPU decides a near-cancelling gradient's last digits: an allowance
    # of 1e-9 of the whole model's gradient norm (+task=all: 2.8e-7 against a 3.7e-9 difference
    # in heads.od.facing.2.bias, whose gradient is 1.9e-9; the smallest other gradient norm is
    # 2.5e-4, whose 2 % bound, 5e-6, the allowance widens by 6 %; the other models' by < 0.1 %)
    floor = 1e-9 * torch.cat([p.grad.double().flatten() for p in ref.parameters() if p.grad is not None]).norm().item()
    for name, p in dev.named_parameters():
        if grads_r[name].grad is None:
            assert p.grad is None, name
            continue
        assert p.grad.device.type == device.type
        assert _close_grad(p.grad, grads_r[name].grad, floor=floor), name
    leaves_r = dict(_leaves(out_r))
    leaves = dict(_leaves(out))
    assert leaves.keys() == leaves_r.keys()
    for k, v in leaves.items():
        assert v.shape == leaves_r[k].shape, k
        if v.is_floating_point():
            assert rel_err(v, leaves_r[k]) < 1e-5, k
    for k, v in _leaves(pred):  # decoding runs on the device too
        assert v.device.type in (device.type, "cpu"), k
        if v.is_floating_point():
            assert torch.isfinite(v).all(), k

    dev.train().zero_grad()
    with native(False):
        losses = dev.losses(dev(b), b)
        sum(losses.values()).backward()
    assert all(torch.isfinite(v) for v in losses.values()), losses
    assert all(torch.isfinite(p.grad).all() for p in dev.parameters() if p.grad is not None)


@pytest.mark.slow
def test_train_and_evaluate_commands_run_on_the_device(device, tmp_path, cache_dir, monkeypatch):
    """``python -m mtlfw.train`` and ``mtlfw.evaluate`` on the device (Lightning's accelerator),
    and on the CPU without the native library (a machine without a C compiler)."""
    if device.type == "cpu":
        monkeypatch.setenv("MTLFW_NATIVE", "0")
    trainer = "trainer=gpu" if device.type == "cuda" else "trainer=cpu"
    out = tmp_path / "run"
    run_app(["+task=[fg,gh]", trainer, "trainer.max_epochs=1", "+trainer.limit_train_batches=2", "data.train_frames=2",
             "data.val_frames=1", "data.beams=32", "data.voxel_size=[0.4,0.4,0.4]", "trainer.enable_progress_bar=false",
             "logger.name=none", f"data.cache_dir={cache_dir}", f"hydra.run.dir={out}"])
    metrics = json.loads((out / "metrics.json").read_text())["metrics"]
    assert 0 <= metrics["val/fg/ap"] <= 1 and metrics["val/gh/rmse_all"] > 0
    run_app([f"ckpt={out / 'checkpoints' / 'last.ckpt'}", f"hydra.run.dir={tmp_path / 'eval'}",
             "+accelerator=" + ("gpu" if device.type == "cuda" else "cpu")], module="mtlfw.evaluate")
    rec = json.loads((out / "checkpoints" / "last.eval.json").read_text())["results"]
    assert 0 <= rec["fg"]["ap"] <= 1
