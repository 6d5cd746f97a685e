"""The native kernels as PyTorch custom operators: every C function that takes or gives
tensors is registered with :func:`torch.library.custom_op` as ``torch.ops.mtlfw.<name>`` (CPU
kernels), with a fake implementation that gives its outputs' shapes and dtypes without running
it (data-dependent sizes, such as a strided map's output sites or a plan's pairs, as unbacked
symbolic sizes). ``torch.compile`` then keeps a model's sparse convolutions inside its graphs
instead of breaking them at every call, and ``torch.export`` traces them as single nodes.

Registering is importing: :mod:`mtlfw.ops` imports every wrapper module, so loading an exported
program needs ``import mtlfw.ops`` first. The operators run exactly the kernels the wrappers
called before (same arguments, same C code): results are bit-equal, which the tests check
against the PyTorch paths and spconv as before. The convolution's gradient is
:class:`mtlfw.ops.conv._GatherGemm`'s backward, made of these same operators.
"""

from __future__ import annotations

import torch

NAMESPACE = "mtlfw"


def op(name: str):
    """Register the decorated function as the custom operator ``name`` (``mtlfw::<op>``): no
    argument mutated, CPU tensors."""
    if not name.startswith(f"{NAMESPACE}::"):
        raise ValueError(f"mtlfw custom operators live in the {NAMESPACE!r} namespace, got {name!r}")
    return torch.library.custom_op(name, mutates_args=(), device_types="cpu")


def dynamic_size(min: int = 0) -> torch.SymInt:
    """In a fake implementation: a size known only once the kernel has run (an unbacked SymInt)."""
    return torch.library.get_ctx().new_dynamic_size(min=min)


def registered() -> list[str]:
    """The names of mtlfw's custom operators registered in this process (``mtlfw::<name>``)."""
    import mtlfw.ops  # noqa: F401 - the wrapper modules register them on import

    return sorted(f"{NAMESPACE}::{n}" for n in dir(getattr(torch.ops, NAMESPACE))
                  if isinstance(getattr(getattr(torch.ops, NAMESPACE), n, None), torch._ops.OpOverloadPacket))
