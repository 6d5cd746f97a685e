"""Registered task heads."""

from mtlfw.backbones.bev2d import BEVBackbone2D
from mtlfw.heads.base import Export, Head, Headline, PointHead, ReportTable, sigmoid_focal_loss
from mtlfw.heads.center import CenterDetectionHead
from mtlfw.heads.detection import AnchorDetectionHead, DetectionHead, VoxelDetectionHead
from mtlfw.heads.point import (
    DrivableAreaHead,
    ForegroundHead,
    GroundHead,
    GroundHeightHead,
    PartLocationHead,
)
from mtlfw.heads.semantic import SemanticHead, SemanticMetrics

__all__ = [
    "AnchorDetectionHead",
    "BEVBackbone2D",
    "CenterDetectionHead",
    "DetectionHead",
    "DrivableAreaHead",
    "Export",
    "ForegroundHead",
    "GroundHead",
    "GroundHeightHead",
    "Head",
    "Headline",
    "PartLocationHead",
    "PointHead",
    "ReportTable",
    "SemanticHead",
    "SemanticMetrics",
    "VoxelDetectionHead",
    "sigmoid_focal_loss",
]
