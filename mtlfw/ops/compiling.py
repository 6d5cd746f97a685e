"""``torch.compile`` for networks of mtlfw's sparse convolutions.

Their kernel maps have data-dependent sizes (a strided convolution's output sites, a plan's
pairs): the custom operators (:mod:`mtlfw.ops.native.library`) give them as unbacked symbolic
sizes, which Dynamo keeps in the graph only with ``capture_dynamic_output_shape_ops`` (and
``capture_scalar_outputs``) set; without them it breaks the graph at every map.
:func:`compile_module` compiles with both set around every call (the settings are
read when a frame is traced), so the whole UNet3D network and its heads are one graph, and
other code in the process keeps torch's defaults.

    net = mtlfw.ops.compile_module(model, backend="inductor")   # torch.compile's arguments
    out = net(batch)
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

#: the Dynamo settings under which the sparse networks compile as whole graphs
DYNAMO_CONFIG = {"capture_dynamic_output_shape_ops": True, "capture_scalar_outputs": True}


class CompiledModule(nn.Module):
    """``torch.compile(module, **options)``, called under :data:`DYNAMO_CONFIG`. ``module`` is
    the original (its parameters are shared)."""

    def __init__(self, module: nn.Module, **options: Any) -> None:
        super().__init__()
        self.module = module
        options.setdefault("dynamic", True)  # voxels, sites and pairs change every frame
        self._compiled = torch.compile(module, **options)

    def forward(self, *args: Any, **kwargs: Any) -> Any:
        with torch._dynamo.config.patch(**DYNAMO_CONFIG):
            return self._compiled(*args, **kwargs)


def compile_module(module: nn.Module, **options: Any) -> CompiledModule:
    """``module`` compiled with ``torch.compile(**options)`` (``backend``, ``mode``, ...;
    ``dynamic`` defaults to True) so that mtlfw's sparse convolutions and kernel maps stay
    inside its graphs (see the module docstring)."""
    return CompiledModule(module, **options)
