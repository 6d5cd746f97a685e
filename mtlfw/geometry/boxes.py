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
    The cost scales with the points near each box, not with N x M: points are sorted by x
    once, each box tests only the points within its BEV circumradius in x and y (exactly, in
    its own frame). Device-agnostic; ``chunk`` bounds the candidates tested at once.
    """
    _check_boxes(boxes, "boxes")
    n, m = points.shape[0], boxes.shape[0]
    out = torch.full((n,), -1, dtype=torch.long, device=points.device)
    if n == 0 or m == 0:
        return out
    xyz = points[:, :3]
    if xyz.device.type == "cpu":  # numpy's quicksort is ~6x faster than torch.sort on one CPU thread
        import numpy as np

        order = torch.from_numpy(np.argsort(xyz[:, 0].detach().contiguous().numpy()))
        xs = xyz[order, 0]
    else:
        xs, order = torch.sort(xyz[:, 0])
    reach = torch.sqrt(boxes[:, 3] ** 2 + boxes[:, 4] ** 2) / 2 * (1 + 1e-6) + 1e-6
    lo = torch.searchsorted(xs, boxes[:, 0] - reach).tolist()
    hi = torch.searchsorted(xs, boxes[:, 0] + reach, right=True).tolist()
    half = boxes[:, 3:6] / 2
    for j in range(m):
        for s in range(lo[j], hi[j], chunk):
            cand = order[s : min(hi[j], s + chunk)]
            p = xyz[cand]
            near = (p[:, 1] - boxes[j, 1]).abs() <= reach[j]
            cand, p = cand[near], p[near]
            if cand.numel() == 0:
                continue
            local = points_to_box_frame(p, boxes[j : j + 1])[:, 0]
            inside = (local.abs() <= half[j]).all(dim=1) & (out[cand] < 0)
            out[cand[inside]] = j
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
