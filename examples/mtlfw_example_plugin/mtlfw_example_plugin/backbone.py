"""A backbone from outside mtlfw: three submanifold sparse conv layers, voxel features only.

No BatchNorm, so that its eval-mode outputs match training after a few steps already; the
inputs are scaled by fixed constants instead (x, y by 40 m, z by 2 m).
"""

from __future__ import annotations

import torch
from torch import nn

from mtlfw import ops
from mtlfw.backbones.base import Backbone, BackboneSpec, Features, FeatureSpec
from mtlfw.registry import BACKBONES


@BACKBONES.register("tiny_sparse")
class TinySparse(Backbone):
    def __init__(self, in_channels: int = 4, channels: int = 16) -> None:
        super().__init__()
        scale = torch.ones(in_channels)
        scale[:3] = torch.tensor([1 / 40, 1 / 40, 1 / 2])
        self.register_buffer("scale", scale)
        self.net = ops.SparseSequential(
            ops.SubMConv3d(in_channels, channels, 3, indice_key="s1"), nn.ReLU(),
            ops.SubMConv3d(channels, channels, 3, indice_key="s1"), nn.ReLU(),
            ops.SubMConv3d(channels, channels, 3, indice_key="s1"), nn.ReLU())
        self.channels = channels

    def output_shape(self) -> BackboneSpec:
        return BackboneSpec(voxel=FeatureSpec(self.channels, 1))

    def forward(self, batch) -> Features:
        x = batch.voxels
        return Features(voxel=self.net(x.replace_feature(x.features * self.scale)), inputs=x)
