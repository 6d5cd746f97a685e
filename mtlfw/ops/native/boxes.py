"""Wrapper of boxes.c: which box (if any) holds each point."""

from __future__ import annotations

import torch

from mtlfw.ops.native.build import _ptr, require_lib


def points_in_boxes(points: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
    """:func:`mtlfw.geometry.boxes.points_in_boxes` for float32 CPU tensors: (N, 3+) points,
    (M, 7) boxes -> (N,) int64, the same answer bit for bit (boxes.c does the PyTorch path's
    arithmetic; the cosines, sines and half sizes are torch's, computed here)."""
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
