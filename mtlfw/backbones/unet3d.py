"""UNet3D: the sparse encoder-decoder of LidarMTL (as OpenPCDet's UNetV2)."""

from __future__ import annotations

import contextlib
import importlib
import io
from types import ModuleType

import torch
from torch import nn

from mtlfw import ops
from mtlfw.backbones.base import Backbone, BackboneSpec, Features, FeatureSpec
from mtlfw.ops.conv import foldable_bn
from mtlfw.registry import BACKBONES

BN_EPS = 1e-3


def resolve_sparse_ops(sparse_ops: ModuleType | str) -> ModuleType:
    """The sparse conv namespace named by ``sparse_ops`` ("mtlfw" or "spconv"), or the module given."""
    if not isinstance(sparse_ops, str):
        return sparse_ops
    if sparse_ops == "mtlfw":
        return ops
    if sparse_ops == "spconv":
        try:
            import spconv.pytorch as sp
        except ImportError as e:
            raise ImportError(f"model.backbone.sparse_ops=spconv needs spconv 2.x: pip install spconv (CPU) or "
                              f"spconv-cu<version> for CUDA ({e})") from e
        return sp
    raise ValueError(f"sparse_ops must be 'mtlfw' or 'spconv', got {sparse_ops!r}")


_spconv_backward_error: dict[str, str | None] = {}


def spconv_backward_error(device: torch.device | str) -> str | None:
    """Why spconv cannot run a backward pass on ``device``'s type, or None when it can: a one-layer
    probe (spconv 2.x's CPU build computes forward passes only; its backward calls CUDA kernels).
    Checked once per device type."""
    kind = torch.device(device).type
    if kind not in _spconv_backward_error:
        import spconv.pytorch as sp

        try:
            with contextlib.redirect_stdout(io.StringIO()):  # spconv prints a debug dump as it fails
                conv = sp.SubMConv3d(1, 1, 3, bias=False).to(device)
                idx = torch.tensor([[0, 0, 0, 0], [0, 0, 0, 1]], dtype=torch.int32, device=device)
                x = torch.ones(2, 1, device=device, requires_grad=True)
                conv(sp.SparseConvTensor(x, idx, [1, 1, 2], 1)).features.sum().backward()
            _spconv_backward_error[kind] = None
        except Exception as e:  # noqa: BLE001 - whatever spconv raises, the answer is "it cannot"
            _spconv_backward_error[kind] = f"{type(e).__name__}: {e}"
    return _spconv_backward_error[kind]


def conv_block(cin: int, cout: int, kind: str, key: str, kernel=3, stride=1, padding=0,
               bn_momentum: float = 0.1, m: ModuleType = ops) -> nn.Module:
    """conv (no bias) + BatchNorm1d + ReLU; ``kind`` is subm, spconv or inverse; ``m`` the sparse
    conv namespace (``mtlfw.ops``, or ``spconv.pytorch`` to build the same net on spconv)."""
    if kind == "subm":
        conv = m.SubMConv3d(cin, cout, kernel, bias=False, indice_key=key)
    elif kind == "spconv":
        conv = m.SparseConv3d(cin, cout, kernel, stride=stride, padding=padding, bias=False, indice_key=key)
    elif kind == "inverse":
        conv = m.SparseInverseConv3d(cin, cout, kernel, bias=False, indice_key=key)
    else:
        raise ValueError(f"unknown conv kind {kind!r}")
    return m.SparseSequential(conv, nn.BatchNorm1d(cout, eps=BN_EPS, momentum=bn_momentum), nn.ReLU())


class SparseBasicBlock(nn.Module):
    """Residual block of two submanifold 3x3x3 convs (OpenPCDet's SparseBasicBlock, no bias)."""

    def __init__(self, channels: int, key: str, bn_momentum: float = 0.1, m: ModuleType = ops) -> None:
        super().__init__()
        self.conv1 = m.SubMConv3d(channels, channels, 3, bias=False, indice_key=key)
        self.bn1 = nn.BatchNorm1d(channels, eps=BN_EPS, momentum=bn_momentum)
        self.conv2 = m.SubMConv3d(channels, channels, 3, bias=False, indice_key=key)
        self.bn2 = nn.BatchNorm1d(channels, eps=BN_EPS, momentum=bn_momentum)

    def forward(self, x):
        if foldable_bn(self.bn1) is not None and hasattr(self.conv1, "forward_fused"):  # inference: BN folded, ReLU fused
            out = self.conv2.forward_fused(self.conv1.forward_fused(x, self.bn1, True), self.bn2, False)
            return out.replace_feature(torch.relu_(out.features + x.features))
        out = self.conv1(x)
        out = out.replace_feature(torch.relu(self.bn1(out.features)))
        out = self.conv2(out)
        return out.replace_feature(torch.relu(self.bn2(out.features) + x.features))


class _UpBlock(nn.Module):
    """OpenPCDet's UR block: lateral residual block, concat with the bottom-up features,
    a submanifold conv, a channel-reduction shortcut, then the inverse conv (or a final subm)."""

    def __init__(self, cin: int, cout: int, subm_key: str, up: nn.Module, bn_momentum: float = 0.1,
                 m: ModuleType = ops) -> None:
        super().__init__()
        self.lateral = SparseBasicBlock(cin, subm_key, bn_momentum, m)
        self.merge = conv_block(2 * cin, cin, "subm", subm_key, bn_momentum=bn_momentum, m=m)
        self.up = up

    def forward(self, lateral, bottom):
        x_trans = self.lateral(lateral)
        cat = torch.cat([bottom.features, x_trans.features], dim=1)
        x_m = self.merge(x_trans.replace_feature(cat))
        reduced = cat[:, 0::2] + cat[:, 1::2]  # channel reduction: pairs of channels summed
        return self.up(x_m.replace_feature(x_m.features + reduced))


@BACKBONES.register("unet3d")
class UNet3D(Backbone):
    """Sparse 3D UNet.

    Encoder: a submanifold input layer to 16 channels, then stages 16, 32, 64, 64 (three
    stride-2 sparse convs, each followed by two submanifold convs). Decoder: blocks 64, 32,
    16, 16 with skip concatenation, submanifold convs and sparse inverse convs back to the
    input voxels. Every kernel 3x3x3, BatchNorm + ReLU, no conv bias.

    ``sparse_ops``: the sparse conv implementation, ``"mtlfw"`` (ours, the default) or
    ``"spconv"`` (spconv 2.x, e.g. its CUDA kernels on a GPU; ``model.backbone.sparse_ops=spconv``),
    or the namespace module itself (``mtlfw.ops``, ``spconv.pytorch``). The weights are the same
    either way, so a checkpoint trained with one runs with the other.

    ``input_norm``: standardise the input voxel features with a (non-affine) BatchNorm first.

    ``bn_momentum``: BatchNorm running-statistics momentum (OpenPCDet uses 0.01 for long
    schedules; the default 0.1 settles within the few hundred steps of a short run).

    ``bev=True`` adds the detection branch: a (3,1,1)-kernel, (2,1,1)-stride conv on the
    encoder output to 128 channels, and height compression to a BEV map (``Features.bev``).

    Input: a :class:`~mtlfw.data.batch.Batch` (or its voxel SparseTensor of features
    (N, in_channels)). Output :class:`Features` with ``voxel`` = (N, 16) on the input sites in
    their order. Built from config, the BEV branch exists when a head needs it (unless ``bev``
    is given).
    """

    ENCODER_STRIDE = 8  # three stride-2 convs in x and y

    def __init__(self, in_channels: int = 4, bev: bool = True, decoder: bool = True, bev_channels: int = 128,
                 bn_momentum: float = 0.1, grid_shape: tuple[int, int, int] | None = None,
                 sparse_ops: ModuleType | str = "mtlfw", input_norm: bool = True) -> None:
        super().__init__()
        self.in_channels = in_channels
        self.grid_shape = tuple(grid_shape) if grid_shape is not None else None
        m = resolve_sparse_ops(sparse_ops)
        # the namespace is kept by name: a module object would make the network impossible to
        # deep-copy (EMA / SWA copies) or pickle (torch.save of the whole module)
        self._ops_name = m.__name__

        def blk(cin, cout, kind, key, **kw):
            return conv_block(cin, cout, kind, key, bn_momentum=bn_momentum, m=m, **kw)

        # standardise the raw voxel features (x, y, z, intensity, ...) so that z, whose range is
        # a few metres against tens for x and y, is not drowned out in the first layer
        self.input_norm = nn.BatchNorm1d(in_channels, eps=BN_EPS, momentum=bn_momentum, affine=False) if input_norm else None
        self.conv_input = blk(in_channels, 16, "subm", "subm1")
        self.conv1 = blk(16, 16, "subm", "subm1")
        self.conv2 = m.SparseSequential(blk(16, 32, "spconv", "spconv2", stride=2, padding=1),
                                        blk(32, 32, "subm", "subm2"), blk(32, 32, "subm", "subm2"))
        self.conv3 = m.SparseSequential(blk(32, 64, "spconv", "spconv3", stride=2, padding=1),
                                        blk(64, 64, "subm", "subm3"), blk(64, 64, "subm", "subm3"))
        self.conv4 = m.SparseSequential(blk(64, 64, "spconv", "spconv4", stride=2, padding=(0, 1, 1)),
                                        blk(64, 64, "subm", "subm4"), blk(64, 64, "subm", "subm4"))
        self.has_bev = bev
        self.has_decoder = decoder
        if bev:
            self.conv_out = blk(64, bev_channels, "spconv", "spconv_down2", kernel=(3, 1, 1), stride=(2, 1, 1))
            self.bev_channels = bev_channels
        if decoder:
            self.up4 = _UpBlock(64, 64, "subm4", blk(64, 64, "inverse", "spconv4"), bn_momentum, m)
            self.up3 = _UpBlock(64, 32, "subm3", blk(64, 32, "inverse", "spconv3"), bn_momentum, m)
            self.up2 = _UpBlock(32, 16, "subm2", blk(32, 16, "inverse", "spconv2"), bn_momentum, m)
            self.up1 = _UpBlock(16, 16, "subm1", blk(16, 16, "subm", "subm1"), bn_momentum, m)

    @property
    def _ops(self) -> ModuleType:
        """The sparse conv namespace the network is built on (``mtlfw.ops`` or ``spconv.pytorch``)."""
        return importlib.import_module(self._ops_name)

    def training_error(self, device: torch.device) -> str | None:
        if not self._ops_name.startswith("spconv"):
            return None
        err = spconv_backward_error(device)
        if err is None:
            return None
        return (f"model.backbone.sparse_ops=spconv cannot train on {torch.device(device).type}: spconv runs no "
                f"backward pass there ({err}; spconv's CPU build computes forward passes only). Train on a GPU "
                "(trainer=gpu, with spconv-cu<version>) or with sparse_ops=mtlfw (the same weights: a checkpoint "
                "moves between the two)")

    @classmethod
    def from_config(cls, needs, **cfg) -> UNet3D:
        cfg.setdefault("bev", "bev" in needs)
        return cls(**cfg)

    def output_shape(self) -> BackboneSpec:
        bev = None
        if self.has_bev:
            bev = (FeatureSpec(self.bev_out_channels, self.ENCODER_STRIDE) if self.grid_shape is not None else
                   FeatureSpec(None, self.ENCODER_STRIDE, "UNet3D: a BEV head needs grid_shape=(D, H, W) to size its input "
                               "(set model.backbone.grid_shape)"))
        return BackboneSpec(voxel=FeatureSpec(16, 1) if self.has_decoder else None, bev=bev)

    @property
    def bev_out_channels(self) -> int:
        """Channels of the BEV map: bev_channels x the height left after the encoder and conv_out."""
        if self.grid_shape is None:
            raise ValueError("UNet3D: a BEV head needs grid_shape=(D, H, W) to size its input (set model.backbone.grid_shape)")
        d = self.grid_shape[0]
        d = (d + 2 - 3) // 2 + 1  # conv2, padding 1
        d = (d + 2 - 3) // 2 + 1  # conv3, padding 1
        d = (d - 3) // 2 + 1  # conv4, padding 0 in z
        d = (d - 3) // 2 + 1  # conv_out (3,1,1) / (2,1,1)
        if d <= 0:
            raise ValueError(f"UNet3D: grid depth {self.grid_shape[0]} is too small for the BEV branch")
        return self.bev_channels * d

    def forward(self, x) -> Features:
        x = getattr(x, "voxels", x)  # a Batch, or the voxel SparseTensor itself
        inputs = x
        if self._ops_name != ops.__name__ and isinstance(x, ops.SparseTensor):  # built on spconv: hand it spconv's tensor
            x = self._ops.SparseConvTensor(x.features, x.indices.int(), list(x.spatial_shape), x.batch_size)
        if self.input_norm is not None:
            x = x.replace_feature(self.input_norm(x.features))
        x = self.conv_input(x)
        x1 = self.conv1(x)
        x2 = self.conv2(x1)
        x3 = self.conv3(x2)
        x4 = self.conv4(x3)
        feats = Features(encoder=x4, inputs=inputs)
        if self.has_bev:
            feats.bev = ops.height_compression(self.conv_out(x4))
        if self.has_decoder:
            u4 = self.up4(x4, x4)
            u3 = self.up3(x3, u4)
            u2 = self.up2(x2, u3)
            feats.voxel = self.up1(x1, u2)
        return feats


def count_parameters(module: nn.Module, trainable_only: bool = True) -> int:
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)


@BACKBONES.register("lidarbev")
class LidarBEV(UNet3D):
    """LidarBEV: the UNet3D encoder and its BEV branch, no decoder (detection only)."""

    def __init__(self, in_channels: int = 4, bn_momentum: float = 0.1, grid_shape=None, bev_channels: int = 128,
                 input_norm: bool = True, sparse_ops: ModuleType | str = "mtlfw") -> None:
        super().__init__(in_channels, bev=True, decoder=False, bev_channels=bev_channels, bn_momentum=bn_momentum,
                         grid_shape=grid_shape, input_norm=input_norm, sparse_ops=sparse_ops)

    @classmethod
    def from_config(cls, needs, **cfg) -> LidarBEV:
        return cls(**cfg)
