"""What a backbone hands to the heads."""

from __future__ import annotations

from dataclasses import dataclass

from torch import Tensor

from mtlfw.ops import SparseTensor


@dataclass
class Features:
    """voxel: full-resolution decoder features (one row per input voxel, same order), if the
    backbone has a decoder; bev: (B, C, H, W) bird's-eye-view map, if it has a BEV branch;
    encoder: the coarsest sparse encoder output; inputs: the voxel tensor the backbone was
    given (raw mean point features, same rows as ``voxel``)."""

    voxel: SparseTensor | None = None
    bev: Tensor | None = None
    encoder: SparseTensor | None = None
    inputs: SparseTensor | None = None


FEATURE_KINDS = ("voxel", "bev")
