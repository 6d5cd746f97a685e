"""Registered task heads."""

from mtlfw.heads.base import Head, PointHead, sigmoid_focal_loss
from mtlfw.heads.point import (
    DrivableAreaHead,
    ForegroundHead,
    GroundHead,
    GroundHeightHead,
    PartLocationHead,
)

__all__ = [
    "DrivableAreaHead",
    "ForegroundHead",
    "GroundHead",
    "GroundHeightHead",
    "Head",
    "PartLocationHead",
    "PointHead",
    "sigmoid_focal_loss",
]
