"""Registered task heads."""

from mtlfw.heads.base import Head, PointHead, sigmoid_focal_loss
from mtlfw.heads.detection import AnchorDetectionHead, BEVBackbone2D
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
    "sigmoid_focal_loss",
]
