"""Box geometry shared by the data labels and detection: boxes are (x, y, z_center, l, w, h, yaw)."""

from __future__ import annotations

import torch
from torch import Tensor


def _check_boxes(boxes: Tensor, name: str) -> None:
    if boxes.ndim != 2 or boxes.shape[1] != 7:
        raise ValueError(f"{name} must be (M, 7) boxes (x, y, z, l, w, h, yaw), got shape {tuple(boxes.shape)}")


def points_to_box_frame(points: Tensor, boxes: Tensor) -> Tensor:
    """Coordinates of each point in each box's frame: (N, 3) x (M, 7) -> (N, M, 3).

    The box frame has its origin at the box centre, x along the box length (heading ``yaw``),
    y along its width, z up.
    """
    _check_boxes(boxes, "boxes")
    d = points[:, None, :3] - boxes[None, :, :3]
    c, s = torch.cos(boxes[:, 6]), torch.sin(boxes[:, 6])
    lx = d[..., 0] * c + d[..., 1] * s
    ly = -d[..., 0] * s + d[..., 1] * c
    return torch.stack([lx, ly, d[..., 2]], dim=-1)


def points_in_boxes(points: Tensor, boxes: Tensor, chunk: int = 65536) -> Tensor:
    """Index of the box containing each point, or -1: (N, 3+) x (M, 7) -> (N,) int64.

    A point on a face counts as inside. Where boxes overlap, the lowest index wins.
    Runs in chunks of points so memory stays O(chunk * M); device-agnostic.
    """
    _check_boxes(boxes, "boxes")
    n, m = points.shape[0], boxes.shape[0]
    out = torch.full((n,), -1, dtype=torch.long, device=points.device)
    if n == 0 or m == 0:
        return out
    half = boxes[:, 3:6] / 2
    for s in range(0, n, chunk):
        local = points_to_box_frame(points[s : s + chunk, :3], boxes)
        inside = (local.abs() <= half[None]).all(dim=-1)  # (n, M)
        hit = inside.any(dim=1)
        first = inside.to(torch.uint8).argmax(dim=1)
        out[s : s + chunk] = torch.where(hit, first, torch.full_like(first, -1))
    return out


def box_local_coords(points: Tensor, boxes: Tensor, box_idx: Tensor) -> Tensor:
    """Part location in [0, 1]^3: each point's position in the box ``box_idx`` of it, as a
    fraction of (l, w, h) from the box's rear-right-bottom corner. NaN where box_idx < 0."""
    out = torch.full((points.shape[0], 3), float("nan"), dtype=points.dtype, device=points.device)
    sel = box_idx >= 0
    if not bool(sel.any()):
        return out
    b = boxes[box_idx[sel]]
    d = points[sel, :3] - b[:, :3]
    c, s = torch.cos(b[:, 6]), torch.sin(b[:, 6])
    local = torch.stack([d[:, 0] * c + d[:, 1] * s, -d[:, 0] * s + d[:, 1] * c, d[:, 2]], dim=1)
    out[sel] = (local / b[:, 3:6] + 0.5).clamp(0.0, 1.0)
    return out


def box_corners_bev(boxes: Tensor) -> Tensor:
    """(M, 4, 2) BEV corners, counter-clockwise from the front-left."""
    _check_boxes(boxes, "boxes")
    c, s = torch.cos(boxes[:, 6]), torch.sin(boxes[:, 6])
    hl, hw = boxes[:, 3] / 2, boxes[:, 4] / 2
    xs = torch.stack([hl, -hl, -hl, hl], dim=1)
    ys = torch.stack([hw, hw, -hw, -hw], dim=1)
    x = boxes[:, None, 0] + xs * c[:, None] - ys * s[:, None]
    y = boxes[:, None, 1] + xs * s[:, None] + ys * c[:, None]
    return torch.stack([x, y], dim=-1)
