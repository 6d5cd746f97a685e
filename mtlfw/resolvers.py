"""OmegaConf resolvers used by the configs (registered on import)."""

from __future__ import annotations

from omegaconf import OmegaConf


def grid_shape(point_cloud_range, voxel_size) -> list[int]:
    """(D, H, W) voxel grid of a range and voxel size, as mtlfw.ops.Voxelizer computes it."""
    from mtlfw.ops.voxelize import grid_cells

    x, y, z = grid_cells(list(point_cloud_range), list(voxel_size))
    return [z, y, x]


def cpu_precision() -> str:
    """Lightning's precision for a CPU run: ``bf16-mixed`` where the bf16 sparse kernels run on
    the CPU's bf16 units (:func:`mtlfw.ops.native.bf16_units`: AMX, or AVX512-BF16's VDPBF16PS
    without AMX), where a training step is 1.4-2.4x faster and the default run's metrics match
    fp32's (see docs/results.md), else ``32-true`` (also under the test-only software model,
    ``MTLFW_AMX_EMULATE=1``)."""
    from mtlfw.ops import native

    return "bf16-mixed" if native.bf16_units() in ("amx", "avx512_bf16") else "32-true"


def sem_classes(data_set: str) -> list[str] | None:
    """The semantic class list of a built-in data set (``data.sem_classes``), None if it has none."""
    from mtlfw.data.semantic import semantic_classes

    return semantic_classes(str(data_set))


if not OmegaConf.has_resolver("sem_classes"):
    OmegaConf.register_new_resolver("sem_classes", sem_classes)
if not OmegaConf.has_resolver("grid_shape"):
    OmegaConf.register_new_resolver("grid_shape", grid_shape)
if not OmegaConf.has_resolver("cpu_precision"):
    OmegaConf.register_new_resolver("cpu_precision", cpu_precision)
