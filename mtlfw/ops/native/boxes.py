"""Wrapper of boxes.c: which box (if any) holds each point, as the custom operator
``torch.ops.mtlfw.points_in_boxes`` (:mod:`mtlfw.ops.native.library`)."""

from __future__ import annotations

import torch
from torch import Tensor

from mtlfw.ops.native.build import _ptr, require_lib
from mtlfw.ops.native.library import op


@op("mtlfw::points_in_boxes")
def _points_in_boxes_op(points: Tensor, boxes: Tensor) -> Tensor:
    lib = require_lib()
    pts = points if points.stride(1) == 1 else points.contiguous()
    b = boxes.contiguous()
    cs, sn = torch.cos(b[:, 6]).contiguous(), torch.sin(b[:, 6]).contiguous()
    half = (b[:, 3:6] / 2).contiguous()
    finite = torch.isfinite(b).all(dim=1).to(torch.uint8)
    out = torch.empty(pts.shape[0], dtype=torch.long)
    if lib.mtlfw_points_in_boxes(_ptr(pts), pts.shape[0], pts.stride(0), _ptr(b), _ptr(cs), _ptr(sn), _ptr(half),
                                 _ptr(finite), b.shape[0], _ptr(out)) != 0:
        raise MemoryError(f"points_in_boxes: out of memory for {pts.shape[0]} points and {b.shape[0]} boxes")
    return out


@_points_in_boxes_op.register_fake
def _(points, boxes):
    return points.new_empty(points.shape[0], dtype=torch.long)


def points_in_boxes(points: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
    """:func:`mtlfw.geometry.boxes.points_in_boxes` for float32 CPU tensors: (N, 3+) points,
    (M, 7) boxes -> (N,) int64, the same answer bit for bit (boxes.c does the PyTorch path's
    arithmetic; the cosines, sines and half sizes are torch's, computed here)."""
    return torch.ops.mtlfw.points_in_boxes(points, boxes)
