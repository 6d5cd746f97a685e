"""The 2D convolutional BEV backbone shared by the detection head and PointPillars
(OpenPCDet's BaseBEVBackbone)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn

from mtlfw.ops.conv import autocast_dtype
from mtlfw.ops.dense import FoldingSequential


def _conv_bn(cin: int, cout: int, stride: int = 1, momentum: float = 0.1) -> list[nn.Module]:
    return [nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False), nn.BatchNorm2d(cout, eps=1e-3, momentum=momentum),
            nn.ReLU()]


class BEVBackbone2D(nn.Module):
    """Two blocks of 3x3 convs (block 1: ``layer_nums[0] + 1`` convs at ``filters[0]``; block 2:
    a stride-2 conv to ``filters[1]`` and ``layer_nums[1]`` more), each upsampled back to the
    input stride (``upsample_strides``) to ``upsample_filters`` channels and concatenated.
    ``bn_momentum`` 0.1 by default (OpenPCDet's 0.01 suits long schedules only).
    ``map_scale``: the output that many times finer, at about the same cost (each upsampling
    stride times it, each upsampling width divided by it)."""

    def __init__(self, in_channels: int, layer_nums: Sequence[int] = (5, 5), strides: Sequence[int] = (1, 2),
                 filters: Sequence[int] = (128, 256), upsample_strides: Sequence[int] = (1, 2),
                 upsample_filters: Sequence[int] = (256, 256), bn_momentum: float = 0.1, map_scale: int = 1) -> None:
        super().__init__()
        if int(map_scale) != map_scale or map_scale < 1:
            raise ValueError(f"BEV backbone: map_scale must be a positive integer, got {map_scale!r}")
        upsample_strides = [int(s) * int(map_scale) for s in upsample_strides]
        upsample_filters = [max(1, int(f) // int(map_scale)) for f in upsample_filters]
        self.blocks = nn.ModuleList()
        self.deblocks = nn.ModuleList()
        c = in_channels
        for n, s, f, us, uf in zip(layer_nums, strides, filters, upsample_strides, upsample_filters):
            layers = _conv_bn(c, f, s, bn_momentum)
            for _ in range(n):
                layers += _conv_bn(f, f, 1, bn_momentum)
            # FoldingSequential: in inference each BatchNorm is folded into the conv before it
            self.blocks.append(FoldingSequential(*layers))
            self.deblocks.append(FoldingSequential(nn.ConvTranspose2d(f, uf, us, stride=us, bias=False),
                                                   nn.BatchNorm2d(uf, eps=1e-3, momentum=bn_momentum), nn.ReLU()))
            c = f
        self.out_channels = sum(upsample_filters)
        self.total_stride = math.prod(strides)
        #: stride of the output map relative to the input (the first block's, after its upsampling)
        self.out_stride = strides[0] / upsample_strides[0]

    def forward(self, x: Tensor) -> Tensor:
        h, w = x.shape[-2:]
        if h % self.total_stride or w % self.total_stride:
            raise ValueError(
                f"BEV map of size {h}x{w} is not divisible by the 2D backbone's stride {self.total_stride}; choose a "
                "point-cloud range and voxel size whose BEV grid (after the 3D encoder's stride) is a multiple of it"
            )
        if x.device.type == "cpu" and autocast_dtype(x.device) == torch.bfloat16:
            # oneDNN's bf16 convolutions run fastest on NHWC (channels_last) maps
            x = x.contiguous(memory_format=torch.channels_last)
        ups = []
        for block, deblock in zip(self.blocks, self.deblocks):
            x = block(x)
            ups.append(deblock(x))
        return torch.cat(ups, dim=1)
