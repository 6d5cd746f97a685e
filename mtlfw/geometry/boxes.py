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


def _expand_ranges(starts: Tensor, counts: Tensor) -> Tensor:
    """Concatenation of arange(s, s + c) for each (s, c): the indices the ranges cover."""
    total = int(counts.sum())
    offs = torch.cumsum(counts, 0) - counts
    return torch.arange(total, device=starts.device) + torch.repeat_interleave(starts - offs, counts, output_size=total)


def points_in_boxes(points: Tensor, boxes: Tensor, chunk: int = 1 << 20) -> Tensor:
    """Index of the box containing each point, or -1: (N, 3+) x (M, 7) -> (N,) int64.

    A point on a face counts as inside. Where boxes overlap, the lowest index wins.
    The cost scales with the points near each box, not with N x M: a BEV grid over the boxes
    (cells the size of a typical box's half-diagonal) lists the boxes whose bounding square
    reaches each cell; a point is tested (exactly, in the box's own frame) only against the
    boxes of its cell. No sort of the points; a box with a non-finite value holds no point.
    Device-agnostic; ``chunk`` bounds the (point, box) pairs tested at once. float32 CPU
    tensors take the native version of the same rule (``mtlfw.ops.native.points_in_boxes``:
    one pass over the points, 4.9 -> 0.9 ms for a 107k-point training frame and ~55 boxes on
    one thread), whose answer is this one's bit for bit.
    """
    _check_boxes(boxes, "boxes")
    n, m = points.shape[0], boxes.shape[0]
    if points.ndim != 2 or points.shape[1] < 3:
        raise ValueError(f"points must be (N, 3+) x, y, z[, ...], got shape {tuple(points.shape)}")
    out = torch.full((n,), -1, dtype=torch.long, device=points.device)
    if n == 0 or m == 0:
        return out
    if points.dtype == boxes.dtype == torch.float32:
        from mtlfw.ops import native

        if native.usable(points, boxes):  # CPU tensors: the same test in C, one pass over the points
            return native.points_in_boxes(points, boxes)
    finite = torch.isfinite(boxes).all(dim=1)
    if not bool(finite.all()):  # a box with a non-finite value holds no point
        kept = torch.nonzero(finite).squeeze(1)
        idx = points_in_boxes(points, boxes[kept], chunk)
        return torch.where(idx >= 0, kept[idx.clamp(min=0)], out) if kept.numel() else out
    xyz = points[:, :3]
    dev = xyz.device
    reach = torch.sqrt(boxes[:, 3] ** 2 + boxes[:, 4] ** 2) / 2 * (1 + 1e-6) + 1e-6
    lo, hi = boxes[:, :2] - reach[:, None], boxes[:, :2] + reach[:, None]
    g0 = lo.min(0).values
    ext = hi.max(0).values - g0
    cell = max(float(reach.median()), float(ext.max()) / 1024, 1e-6)
    ncell = (ext / cell).floor().long() + 1
    nx, ny = int(ncell[0]), int(ncell[1])
    # the cells of each box's bounding square (floor is monotone: a point inside lands in them)
    b0 = ((lo - g0) / cell).floor().long()
    b1 = ((hi - g0) / cell).floor().long().minimum(ncell - 1)
    bw = b1 - b0 + 1
    per_box = bw[:, 0] * bw[:, 1]
    box_of = torch.repeat_interleave(torch.arange(m, device=dev), per_box)
    k = _expand_ranges(torch.zeros_like(per_box), per_box)  # each cell's place in its box's square
    wy = bw[box_of, 1]
    cells = (b0[box_of, 0] + k // wy) * ny + b0[box_of, 1] + k % wy
    cells, perm = torch.sort(cells)
    box_of = box_of[perm]
    empty = nx * ny  # the cell of every point outside the grid, with no box
    cell_count = torch.bincount(cells, minlength=empty + 1)
    cell_start = torch.cumsum(cell_count, 0) - cell_count
    # points: their cell (NaN and points off the grid compare False: the empty cell)
    fx = (xyz[:, 0] - g0[0]) / cell
    fy = (xyz[:, 1] - g0[1]) / cell
    ok = (fx >= 0) & (fx < nx) & (fy >= 0) & (fy < ny)
    pc = torch.where(ok, fx.floor().clamp(0, nx - 1).long() * ny + fy.floor().clamp(0, ny - 1).long(), empty)
    cnt = cell_count.index_select(0, pc)
    pi = torch.nonzero(cnt).squeeze(1)
    if pi.numel() == 0:
        return out
    pc, cnt = pc.index_select(0, pi), cnt.index_select(0, pi)
    best = torch.full((n,), m, dtype=torch.long, device=dev)
    half = boxes[:, 3:6] / 2
    cs_all, sn_all = torch.cos(boxes[:, 6]), torch.sin(boxes[:, 6])
    cum = torch.cumsum(cnt, 0)
    total = int(cum[-1])
    # slices of the points whose pairs number about ``chunk`` (at most chunk + m)
    edges = torch.searchsorted(cum, torch.arange(1, (total - 1) // chunk + 1, device=dev) * chunk, right=True).tolist()
    s = 0
    for e in [*edges, pi.numel()]:
        if e <= s:
            continue
        c = cnt[s:e]
        pair_pt = torch.repeat_interleave(pi[s:e], c)
        pair_box = box_of.index_select(0, _expand_ranges(cell_start.index_select(0, pc[s:e]), c))
        d = xyz.index_select(0, pair_pt) - boxes.index_select(0, pair_box)[:, :3]
        cs, sn = cs_all.index_select(0, pair_box), sn_all.index_select(0, pair_box)
        lx = d[:, 0] * cs + d[:, 1] * sn
        ly = -d[:, 0] * sn + d[:, 1] * cs
        hb = half.index_select(0, pair_box)
        inside = (lx.abs() <= hb[:, 0]) & (ly.abs() <= hb[:, 1]) & (d[:, 2].abs() <= hb[:, 2])
        best.scatter_reduce_(0, pair_pt, torch.where(inside, pair_box, m), "amin")
        s = e
    return torch.where(best < m, best, out)


def box_local_coords(points: Tensor, boxes: Tensor, box_idx: Tensor) -> Tensor:
    """Part location in [0, 1]^3: each point's position in the box ``box_idx`` of it, as a
    fraction of (l, w, h) from the box's rear-right-bottom corner. NaN where box_idx < 0."""
    out = torch.full((points.shape[0], 3), float("nan"), dtype=points.dtype, device=points.device)
    sel = torch.nonzero(box_idx >= 0).squeeze(1)  # index_select, not boolean masks: faster on the CPU
    if sel.numel() == 0:
        return out
    b = boxes.index_select(0, box_idx.index_select(0, sel))
    d = points.index_select(0, sel)[:, :3] - b[:, :3]
    c, s = torch.cos(b[:, 6]), torch.sin(b[:, 6])
    local = torch.stack([d[:, 0] * c + d[:, 1] * s, -d[:, 0] * s + d[:, 1] * c, d[:, 2]], dim=1)
    out.index_copy_(0, sel, (local / b[:, 3:6] + 0.5).clamp(0.0, 1.0).to(out.dtype))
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
