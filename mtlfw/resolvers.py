"""OmegaConf resolvers used by the configs (registered on import)."""

from __future__ import annotations

import math

from omegaconf import OmegaConf


def grid_shape(point_cloud_range, voxel_size) -> list[int]:
    """(D, H, W) voxel grid of a range and voxel size, as mtlfw.ops.Voxelizer computes it."""
    pcr, vs = list(point_cloud_range), list(voxel_size)
    x, y, z = (math.ceil(round((pcr[i + 3] - pcr[i]) / vs[i], 6)) for i in range(3))
    return [z, y, x]


if not OmegaConf.has_resolver("grid_shape"):
    OmegaConf.register_new_resolver("grid_shape", grid_shape)
