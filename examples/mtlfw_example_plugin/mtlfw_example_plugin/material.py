"""A whole new task from outside mtlfw: what each ray hit (the synthetic world's 8 materials).

Its label ``mat`` is derived from the synthetic frames' per-point ``material`` attribute; its
head reuses the built-in semantic head (a softmax over classes, cross entropy, mIoU beside the
most frequent class) over its own class list. Nothing in mtlfw names it.
"""

from __future__ import annotations

import numpy as np

from mtlfw.data.labels import LabelSpec, register_label
from mtlfw.data.synthetic import MATERIALS
from mtlfw.heads.semantic import SemanticHead
from mtlfw.registry import HEADS


def material_of_point(frame) -> np.ndarray | None:
    """The material index of each point; None where the data set has no materials."""
    m = frame.attributes.get("material")
    return None if m is None else m.astype(np.int8)


register_label(LabelSpec("mat", "int", doc="what the ray hit: " + ", ".join(MATERIALS), derive=material_of_point))


@HEADS.register("mat")
class MaterialHead(SemanticHead):
    """The material of each point, over :data:`mtlfw.data.synthetic.MATERIALS`."""

    task = "mat"

    def __init__(self, in_channels: int = 16, hidden: int = 0) -> None:
        super().__init__(in_channels, MATERIALS, hidden)
