"""Registered task heads."""

from mtlfw.backbones.bev2d import BEVBackbone2D
from mtlfw.heads.base import Head, PointHead, sigmoid_focal_loss
from mtlfw.heads.detection import AnchorDetectionHead, VoxelDetectionHead
from mtlfw.heads.point import (
    DrivableAreaHead,
    ForegroundHead,
    GroundHead,
    GroundHeightHead,
    PartLocationHead,
)

__all__ = [
    "AnchorDetectionHead",
    "BEVBackbone2D",
    "DrivableAreaHead",
    "ForegroundHead",
    "GroundHead",
    "GroundHeightHead",
    "Head",
    "PartLocationHead",
    "PointHead",
    "VoxelDetectionHead",
    "sigmoid_focal_loss",
]
