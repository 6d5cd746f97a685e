"""Registered backbones."""

from mtlfw.backbones.base import Features
from mtlfw.backbones.pointpillars import PointPillars
from mtlfw.backbones.unet3d import UNet3D, count_parameters

__all__ = ["Features", "PointPillars", "UNet3D", "count_parameters"]
