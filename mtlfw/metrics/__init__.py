"""The paper's metrics as torchmetrics Metrics (DDP-safe)."""

from mtlfw.metrics.detection import DetectionAP, interpolated_ap, match_frame
from mtlfw.metrics.point import (
    RANGE_BINS,
    BinarySegmentationMetrics,
    BinnedErrors,
    GroundHeightMetrics,
    PartLocationMetrics,
)

__all__ = [
    "RANGE_BINS",
    "BinarySegmentationMetrics",
    "BinnedErrors",
    "DetectionAP",
    "GroundHeightMetrics",
    "PartLocationMetrics",
    "interpolated_ap",
    "match_frame",
]
