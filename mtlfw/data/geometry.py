"""Small numpy geometry helpers for data sets (polygons, rigid transforms)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def points_in_polygons(xy: np.ndarray, polygons: Sequence[np.ndarray]) -> np.ndarray:
    """(N,) bool: inside any polygon (even-odd rule per polygon; a union over polygons).

    Each polygon is a (V, 2) array of vertices, open or closed. Vectorised over points; a
    bounding-box test skips far polygons.
    """
    inside = np.zeros(xy.shape[0], dtype=bool)
    x, y = xy[:, 0], xy[:, 1]
    for poly in polygons:
        poly = np.asarray(poly, dtype=np.float64)
        if poly.shape[0] < 3:
            continue
        lo, hi = poly.min(0), poly.max(0)
        cand = np.nonzero((x >= lo[0]) & (x <= hi[0]) & (y >= lo[1]) & (y <= hi[1]) & ~inside)[0]
        if cand.size == 0:
            continue
        px, py = x[cand], y[cand]
        odd = np.zeros(cand.size, dtype=bool)
        x1, y1 = poly[:, 0], poly[:, 1]
        x2, y2 = np.roll(x1, -1), np.roll(y1, -1)
        for a, b, c, d in zip(x1, y1, x2, y2):
            crosses = (b > py) != (d > py)
            with np.errstate(divide="ignore", invalid="ignore"):
                xint = a + (py - b) * (c - a) / (d - b)
            odd ^= crosses & (px < xint)
        inside[cand[odd]] = True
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
