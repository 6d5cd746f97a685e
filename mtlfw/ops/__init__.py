"""Sparse convolution and voxel ops, pure PyTorch, device-agnostic.

The public names mirror spconv's (``spconv.pytorch``), so a model written for spconv ports
by changing its import::

    import mtlfw.ops as spconv
    x = spconv.SparseConvTensor(features, indices, spatial_shape, batch_size)
    net = spconv.SparseSequential(spconv.SubMConv3d(4, 16, 3, indice_key="subm1"), ...)

Weights use spconv 2.x's layout, so ``model.load_state_dict(spconv_model.state_dict())``
works as is; see :func:`load_spconv_state_dict` for checkpoints saved in other layouts.
"""

from mtlfw.ops.compiling import compile_module
from mtlfw.ops.conv import (
    SparseBatchNorm,
    SparseConv3d,
    SparseInverseConv3d,
    SparseModule,
    SparseReLU,
    SparseSequential,
    SubMConv3d,
    gather_gemm,
    kernels_used,
)
from mtlfw.ops.dense import (
    height_compression,
    lowest_in_neighbourhood,
    pillar_scatter,
    sample_bev,
    to_dense,
)
from mtlfw.ops.kernel_map import KernelMap, build_conv_map, build_subm_map
from mtlfw.ops.sparse_tensor import SparseConvTensor, SparseTensor
from mtlfw.ops.spconv_compat import load_spconv_state_dict
from mtlfw.ops.voxelize import Voxelizer, Voxels

__all__ = [
    "KernelMap",
    "SparseBatchNorm",
    "SparseConv3d",
    "SparseConvTensor",
    "SparseInverseConv3d",
    "SparseModule",
    "SparseReLU",
    "SparseSequential",
    "SparseTensor",
    "SubMConv3d",
    "Voxelizer",
    "Voxels",
    "build_conv_map",
    "build_subm_map",
    "compile_module",
    "gather_gemm",
    "height_compression",
    "kernels_used",
    "load_spconv_state_dict",
    "lowest_in_neighbourhood",
    "pillar_scatter",
    "sample_bev",
    "to_dense",
]
