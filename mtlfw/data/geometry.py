"""Small numpy geometry helpers for data sets (polygons, rigid transforms)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def points_in_polygons(xy: np.ndarray, polygons: Sequence[np.ndarray]) -> np.ndarray:
    """(N,) bool: inside any polygon (even-odd rule per polygon; a union over polygons).

    Each polygon is a (V, 2) array of vertices, open or closed. The points are sorted by y
    once; each edge tests only the points whose y lies in its span (a ray to +x crosses the
    edge only there), so the cost scales with the points near the boundary, not N x V.
    """
    n = xy.shape[0]
    inside = np.zeros(n, dtype=bool)
    if n == 0:
        return inside
    order = np.argsort(xy[:, 1], kind="stable")
    ys = xy[order, 1]
    xs = xy[order, 0]
    for poly in polygons:
        poly = np.asarray(poly, dtype=np.float64)
        if poly.shape[0] < 3:
            continue
        odd = np.zeros(n, dtype=bool)  # in sorted order
        x1, y1 = poly[:, 0], poly[:, 1]
        x2, y2 = np.roll(x1, -1), np.roll(y1, -1)
        lo_y, hi_y = np.minimum(y1, y2), np.maximum(y1, y2)
        # the crossing rule (b > py) != (d > py) holds exactly for lo_y <= py < hi_y
        starts = np.searchsorted(ys, lo_y, side="left")
        ends = np.searchsorted(ys, hi_y, side="left")
        for a, b, c, d, s0, s1 in zip(x1, y1, x2, y2, starts, ends):
            if s1 <= s0:
                continue
            py, px = ys[s0:s1], xs[s0:s1]
            xint = a + (py - b) * (c - a) / (d - b)
            odd[s0:s1] ^= px < xint
        inside[order[odd]] = True
    return inside


def se2(x: float, y: float, yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, x], [s, c, y], [0, 0, 1.0]])


def quat_to_yaw(qw, qx, qy, qz):
    """Heading about z of a rotation given as a quaternion (arrays allowed)."""
    return np.arctan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))


def quat_to_matrix(qw, qx, qy, qz) -> np.ndarray:
    """(..., 3, 3) rotation matrices from unit quaternions (w, x, y, z)."""
    qw, qx, qy, qz = (np.asarray(a, dtype=np.float64) for a in (qw, qx, qy, qz))
    n = np.sqrt(qw**2 + qx**2 + qy**2 + qz**2)
    qw, qx, qy, qz = qw / n, qx / n, qy / n, qz / n
    return np.stack(
        [
            np.stack([1 - 2 * (qy**2 + qz**2), 2 * (qx * qy - qz * qw), 2 * (qx * qz + qy * qw)], -1),
            np.stack([2 * (qx * qy + qz * qw), 1 - 2 * (qx**2 + qz**2), 2 * (qy * qz - qx * qw)], -1),
            np.stack([2 * (qx * qz - qy * qw), 2 * (qy * qz + qx * qw), 1 - 2 * (qx**2 + qy**2)], -1),
        ],
        -2,
    )
