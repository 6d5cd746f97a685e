"""Loading weights of spconv models into mtlfw.ops modules.

mtlfw's sparse conv weights use spconv 2.x's default layout, (C_out, kz, ky, kx, C_in)
("KRSC"). So for a spconv 2.x model and the same architecture written with ``mtlfw.ops``::

    ours.load_state_dict(spconv_model.state_dict())

works directly. Checkpoints from spconv 1.x (OpenPCDet's older releases) store
(kz, ky, kx, C_in, C_out) ("RSCK"); :func:`load_spconv_state_dict` converts those (and
"RSKC") and drops spconv's bookkeeping buffers.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import Tensor, nn

from mtlfw.ops.conv import _SparseConvBase

_SPCONV_BUFFERS = ("_max_num_voxels_during_training",)


def convert_spconv_weight(w: Tensor, layout: str) -> Tensor:
    """A 5-d sparse conv weight in spconv ``layout`` -> (C_out, kz, ky, kx, C_in)."""
    if w.ndim != 5:
        raise ValueError(f"expected a 5-d sparse conv weight, got shape {tuple(w.shape)}")
    if layout == "KRSC":
        return w
    if layout == "RSCK":  # (kz, ky, kx, in, out)
        return w.permute(4, 0, 1, 2, 3).contiguous()
    if layout == "RSKC":  # (kz, ky, kx, out, in)
        return w.permute(3, 0, 1, 2, 4).contiguous()
    raise ValueError(f"unknown spconv weight layout {layout!r}; expected 'KRSC', 'RSCK' or 'RSKC'")


def load_spconv_state_dict(model: nn.Module, state_dict: Mapping[str, Tensor], layout: str = "KRSC", strict: bool = True):
    """Load a spconv model's ``state_dict`` into ``model`` (built from ``mtlfw.ops``).

    Args:
        layout: the weight layout the checkpoint was saved in: "KRSC" (spconv 2.x default),
            "RSCK" (spconv 1.x) or "RSKC".
    Returns whatever ``model.load_state_dict`` returns. A shape mismatch names the parameter.
    """
    conv_weights = {f"{name}.weight" if name else "weight" for name, m in model.named_modules() if isinstance(m, _SparseConvBase)}
    own = model.state_dict()
    out: dict[str, Tensor] = {}
    for k, v in state_dict.items():
        if k.rsplit(".", 1)[-1] in _SPCONV_BUFFERS:
            continue
        if k in conv_weights:
            v = convert_spconv_weight(v, layout)
            if v.shape != own[k].shape:
                raise ValueError(
                    f"load_spconv_state_dict: {k} has shape {tuple(v.shape)} after converting from {layout}, "
                    f"the model expects {tuple(own[k].shape)} (C_out, kz, ky, kx, C_in)"
                )
        out[k] = v
    with torch.no_grad():
        return model.load_state_dict(out, strict=strict)
