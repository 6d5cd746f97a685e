"""A UNet3D-shaped sparse stack written against the spconv API.

:func:`unet_stack` takes the module namespace to build with (``mtlfw.ops`` or
``spconv.pytorch``), which is what makes the same network comparable across the two, in
parity tests and in ``benchmarks/bench_ops.py``. It is the shape of LidarMTL's UNet3D:
encoder 16-32-64-64 with three stride-2 convs and two submanifold convs per stage, decoder
back to 16 channels through inverse convolutions with skip concatenation.
"""

from __future__ import annotations

from types import ModuleType

import torch
from torch import nn


def _block(m: ModuleType, cin: int, cout: int, kind: str, key: str, stride: int = 2, padding: int = 1):
    if kind == "subm":
        conv = m.SubMConv3d(cin, cout, 3, bias=False, indice_key=key)
    elif kind == "spconv":
        conv = m.SparseConv3d(cin, cout, 3, stride=stride, padding=padding, bias=False, indice_key=key)
    else:
        conv = m.SparseInverseConv3d(cin, cout, 3, bias=False, indice_key=key)
    return m.SparseSequential(conv, nn.BatchNorm1d(cout, eps=1e-3, momentum=0.01), nn.ReLU())


class UNetStack(nn.Module):
    """Encoder-decoder of sparse convs; ``forward`` returns the 16-channel full-resolution output."""

    def __init__(self, m: ModuleType, in_channels: int = 4, channels: tuple[int, ...] = (16, 32, 64, 64)) -> None:
        super().__init__()
        c1, c2, c3, c4 = channels
        self.m = m
        self.conv_input = _block(m, in_channels, c1, "subm", "subm1")
        self.conv1 = m.SparseSequential(_block(m, c1, c1, "subm", "subm1"), _block(m, c1, c1, "subm", "subm1"))
        self.down = nn.ModuleList()
        self.enc = nn.ModuleList()
        cs = [c1, c2, c3, c4]
        for i in range(3):
            self.down.append(_block(m, cs[i], cs[i + 1], "spconv", f"spconv{i + 2}"))
            self.enc.append(m.SparseSequential(_block(m, cs[i + 1], cs[i + 1], "subm", f"subm{i + 2}"),
                                               _block(m, cs[i + 1], cs[i + 1], "subm", f"subm{i + 2}")))
        self.lat = nn.ModuleList()
        self.fuse = nn.ModuleList()
        self.up = nn.ModuleList()
        for i in (3, 2, 1):  # from the coarsest stage back up
            self.lat.append(_block(m, cs[i], cs[i], "subm", f"subm{i + 1}"))
            self.fuse.append(_block(m, 2 * cs[i], cs[i], "subm", f"subm{i + 1}"))
            self.up.append(_block(m, cs[i], cs[i - 1], "inverse", f"spconv{i + 1}"))
        self.out = _block(m, c1, c1, "subm", "subm1")

    def forward(self, x):
        x = self.conv1(self.conv_input(x))
        skips = [x]
        for down, enc in zip(self.down, self.enc):
            x = enc(down(x))
            skips.append(x)
        for j, (lat, fuse, up) in enumerate(zip(self.lat, self.fuse, self.up)):
            skip = skips[3 - j]
            cat = torch.cat([x.features, lat(skip).features], dim=1)
            x = up(fuse(skip.replace_feature(cat)))
        return self.out(x)
