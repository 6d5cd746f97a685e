"""mtlfw's compiled CPU kernels, optional: built on first use with the system C compiler
(:mod:`.build`), called through thin wrappers, one module per C file (:mod:`.gather_gemm`,
:mod:`.amx_bf16`, :mod:`.kernel_map`, :mod:`.boxes`); ``mtlfw_native.h`` declares every C
function Python calls. Nothing here is required: without a compiler, when the build fails, or
with ``MTLFW_NATIVE=0``, the PyTorch path runs and gives the same numbers (checked in the tests).
"""

from mtlfw.ops.native.amx_bf16 import (
    dp_gather_gemm,
    dp_gather_wgrad,
    dp_usable,
    gather_gemm_bf16,
    gather_wgrad_bf16,
    pack_weight_bf16,
    usable_bf16,
)
from mtlfw.ops.native.boxes import points_in_boxes
from mtlfw.ops.native.build import (
    amx_available,
    amx_emulated,
    available,
    bf16_units,
    build_error,
    compiler,
    get_lib,
    threading_backend,
    usable,
)
from mtlfw.ops.native.gather_gemm import (
    Plan,
    gather_gemm,
    gather_wgrad,
    plan,
    plan_from_transposed,
    plan_mirror,
)
from mtlfw.ops.native.kernel_map import (
    BITMAP_MAX_CELLS,
    conv_fill,
    conv_map,
    conv_table,
    keys_to_coords,
    subm_map,
    subm_table,
    voxelize,
)

__all__ = [
    "BITMAP_MAX_CELLS",
    "Plan",
    "amx_available",
    "amx_emulated",
    "available",
    "bf16_units",
    "build_error",
    "compiler",
    "conv_fill",
    "conv_map",
    "conv_table",
    "dp_gather_gemm",
    "dp_gather_wgrad",
    "dp_usable",
    "gather_gemm",
    "gather_gemm_bf16",
    "gather_wgrad",
    "gather_wgrad_bf16",
    "get_lib",
    "keys_to_coords",
    "pack_weight_bf16",
    "plan",
    "plan_from_transposed",
    "plan_mirror",
    "points_in_boxes",
    "subm_map",
    "subm_table",
    "threading_backend",
    "usable",
    "usable_bf16",
    "voxelize",
]
