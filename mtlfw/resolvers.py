"""OmegaConf resolvers used by the configs (registered on import)."""

from __future__ import annotations

from omegaconf import OmegaConf


def grid_shape(point_cloud_range, voxel_size) -> list[int]:
    """(D, H, W) voxel grid of a range and voxel size, as mtlfw.ops.Voxelizer computes it."""
    from mtlfw.ops.voxelize import grid_cells

    x, y, z = grid_cells(list(point_cloud_range), list(voxel_size))
    return [z, y, x]


if not OmegaConf.has_resolver("grid_shape"):
    OmegaConf.register_new_resolver("grid_shape", grid_shape)
