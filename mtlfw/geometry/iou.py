"""Rotated IoU of boxes (x, y, z_center, l, w, h, yaw) in bird's-eye view and 3D, and rotated NMS.

Pairwise and vectorised in torch (any device). The intersection of two convex rectangles is
the convex polygon whose vertices are the corners of each inside the other plus the
edge-edge crossings; its area follows from sorting those vertices by angle around their
centroid. Computed in float64 with inclusive inside tests, so identical, touching, contained
and nearly parallel boxes come out exact to float32 precision.
"""

from __future__ import annotations

import torch
from torch import Tensor

from mtlfw.geometry.boxes import _check_boxes, box_corners_bev


def _cross(a: Tensor, b: Tensor) -> Tensor:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _inside(points: Tensor, poly: Tensor, eps: float) -> Tensor:
    """points (..., P, 2) inside convex CCW polygons (..., 4, 2), boundary included -> (..., P)."""
    edges = torch.roll(poly, -1, dims=-2) - poly  # (..., 4, 2)
    rel = points[..., :, None, :] - poly[..., None, :, :]  # (..., P, 4, 2)
    c = _cross(edges[..., None, :, :].expand_as(rel), rel)
    return (c >= -eps).all(dim=-1)


def _intersection_area_ab(A: Tensor, B: Tensor) -> Tensor:
    """A, B (n, m, 4, 2) CCW corners, float64 -> (n, m) intersection area of each A/B pair."""
    n, m = A.shape[0], A.shape[1]
    scale = torch.maximum(A.abs().amax(dim=(-1, -2)), B.abs().amax(dim=(-1, -2))).clamp(min=1.0)
    eps = 1e-9 * scale[..., None] ** 2
    a_in_b = _inside(A, B, eps[..., None])  # (n, m, 4)
    b_in_a = _inside(B, A, eps[..., None])
    # edge-edge crossings: p + t r = q + u s
    p, r = A, torch.roll(A, -1, dims=-2) - A
    q, s = B, torch.roll(B, -1, dims=-2) - B
    p, r = p[:, :, :, None], r[:, :, :, None]  # (n, m, 4, 1, 2)
    q, s = q[:, :, None], s[:, :, None]  # (n, m, 1, 4, 2)
    denom = _cross(r, s)  # (n, m, 4, 4)
    qp = q - p
    par = denom.abs() <= 1e-12 * scale[..., None, None] ** 2
    safe = torch.where(par, torch.ones_like(denom), denom)
    t = _cross(qp, s) / safe
    u = _cross(qp, r) / safe
    tol = 1e-9
    cross_ok = ~par & (t >= -tol) & (t <= 1 + tol) & (u >= -tol) & (u <= 1 + tol)
    xpts = p + t[..., None] * r  # (n, m, 4, 4, 2)
    pts = torch.cat([A, B, xpts.reshape(n, m, 16, 2)], dim=2)  # (n, m, 24, 2)
    valid = torch.cat([a_in_b, b_in_a, cross_ok.reshape(n, m, 16)], dim=2)
    cnt = valid.sum(dim=2)
    w = valid.to(pts.dtype)
    centre = (pts * w[..., None]).sum(dim=2) / cnt.clamp(min=1)[..., None]
    rel = pts - centre[:, :, None]
    ang = torch.atan2(rel[..., 1], rel[..., 0])
    ang = torch.where(valid, ang, torch.full_like(ang, 10.0))  # invalid vertices sort last
    order = ang.argsort(dim=2)
    sp = torch.gather(rel, 2, order[..., None].expand_as(rel))
    sv = torch.gather(valid, 2, order)
    first = sp[:, :, :1].expand_as(sp)
    sp = torch.where(sv[..., None], sp, first)  # invalid -> the first vertex: zero-area edges
    nxt = torch.roll(sp, -1, dims=2)
    area = 0.5 * _cross(sp, nxt).sum(dim=2)
    return torch.where(cnt >= 3, area.abs(), torch.zeros_like(area))


def _pairwise(a: Tensor, b: Tensor, fn, chunk: int) -> Tensor:
    """fn over every (a, b) pair whose BEV circumcircles meet, ``chunk`` rows of a at a time;
    every other pair has no intersection and stays 0 (NMS, matching and pasting compare
    boxes mostly far apart, so most pairs are never clipped)."""
    _check_boxes(a, "boxes a")
    _check_boxes(b, "boxes b")
    out = torch.zeros(a.shape[0], b.shape[0], dtype=a.dtype, device=a.device)
    if a.shape[0] == 0 or b.shape[0] == 0:
        return out
    a64, b64 = a.double(), b.double()
    ca, cb = box_corners_bev(a64), box_corners_bev(b64)
    ra, rb = torch.hypot(a64[:, 3], a64[:, 4]) / 2, torch.hypot(b64[:, 3], b64[:, 4]) / 2
    for s in range(0, a.shape[0], chunk):
        e = min(s + chunk, a.shape[0])
        d2 = (a64[s:e, None, 0] - b64[None, :, 0]) ** 2 + (a64[s:e, None, 1] - b64[None, :, 1]) ** 2
        reach = (ra[s:e, None] + rb[None]) * (1 + 1e-6) + 1e-6
        ia, ib = torch.nonzero(d2 <= reach**2, as_tuple=True)  # NaN boxes compare False: 0
        if ia.numel():
            ia = ia + s
            out[ia, ib] = fn(a64[ia], b64[ib], ca[ia], cb[ib]).to(a.dtype)
    return out


def _bev(a, b, ca, cb):
    """BEV IoU of corresponding rows (float64 boxes and their corners)."""
    inter = _intersection_area_ab(ca[:, None], cb[:, None])[:, 0]
    union = a[:, 3] * a[:, 4] + b[:, 3] * b[:, 4] - inter
    return torch.where(union > 0, inter / union.clamp(min=1e-12), torch.zeros_like(inter))


def _3d(a, b, ca, cb):
    """3D IoU of corresponding rows (float64 boxes and their BEV corners)."""
    inter = _intersection_area_ab(ca[:, None], cb[:, None])[:, 0]
    top = torch.minimum(a[:, 2] + a[:, 5] / 2, b[:, 2] + b[:, 5] / 2)
    bot = torch.maximum(a[:, 2] - a[:, 5] / 2, b[:, 2] - b[:, 5] / 2)
    vol_i = inter * (top - bot).clamp(min=0)
    union = a[:, 3] * a[:, 4] * a[:, 5] + b[:, 3] * b[:, 4] * b[:, 5] - vol_i
    return torch.where(union > 0, vol_i / union.clamp(min=1e-12), torch.zeros_like(vol_i))


def box_iou_bev(a: Tensor, b: Tensor, chunk: int = 256) -> Tensor:
    """Rotated IoU in bird's-eye view: a (N, 7), b (M, 7) -> (N, M)."""
    return _pairwise(a, b, _bev, chunk)


def box_iou_3d(a: Tensor, b: Tensor, chunk: int = 256) -> Tensor:
    """3D IoU (BEV intersection x height overlap) of yaw-rotated boxes: (N, 7), (M, 7) -> (N, M)."""
    return _pairwise(a, b, _3d, chunk)


def box_iou_bev_paired(a: Tensor, b: Tensor) -> Tensor:
    """BEV IoU of corresponding rows: a (N, 7), b (N, 7) -> (N,)."""
    _check_boxes(a, "boxes a")
    _check_boxes(b, "boxes b")
    if a.shape[0] != b.shape[0]:
        raise ValueError(f"box_iou_bev_paired: {a.shape[0]} vs {b.shape[0]} boxes")
    if a.shape[0] == 0:
        return a.new_zeros(0)
    a64, b64 = a.double(), b.double()
    return _bev(a64, b64, box_corners_bev(a64), box_corners_bev(b64)).to(a.dtype)


def nms_rotated(boxes: Tensor, scores: Tensor, iou_threshold: float, labels: Tensor | None = None,
                iou: str = "bev") -> Tensor:
    """Greedy NMS on rotated boxes; returns kept indices sorted by decreasing score.

    A box is dropped when its IoU (``"bev"`` or ``"3d"``) with a higher-scored kept box
    exceeds ``iou_threshold``. With ``labels``, suppression happens within each class only.
    Ties in score keep the lower index first.
    """
    _check_boxes(boxes, "boxes")
    if scores.shape != (boxes.shape[0],):
        raise ValueError(f"nms_rotated: scores must be ({boxes.shape[0]},), got {tuple(scores.shape)}")
    if boxes.shape[0] == 0:
        return torch.zeros(0, dtype=torch.long, device=boxes.device)
    order = torch.sort(scores, descending=True, stable=True).indices
    b = boxes[order]
    ious = (box_iou_bev if iou == "bev" else box_iou_3d)(b, b)
    if labels is not None:
        lab = labels[order]
        ious = torch.where(lab[:, None] == lab[None], ious, torch.zeros_like(ious))
    over = (ious > iou_threshold).cpu()
    keep = torch.ones(b.shape[0], dtype=torch.bool)
    for i in range(b.shape[0]):
        if keep[i]:
            sup = over[i].clone()
            sup[: i + 1] = False
            keep &= ~sup
    return order[keep.to(order.device)]
