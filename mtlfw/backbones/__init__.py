"""Registered backbones."""

from mtlfw.backbones.base import Backbone, BackboneSpec, Features, FeatureSpec
from mtlfw.backbones.pointpillars import PointPillars
from mtlfw.backbones.unet3d import LidarBEV, UNet3D, count_parameters

__all__ = ["Backbone", "BackboneSpec", "FeatureSpec", "Features", "LidarBEV", "PointPillars", "UNet3D", "count_parameters"]
