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
    order = np.argsort(xy[:, 1])  # ties in any order: each edge takes a range of y values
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


class PolygonGrid:
    """:func:`points_in_polygons` for polygons queried many times (a map's drivable area).

    Built once: a BEV grid over the polygons' extent whose cells no edge touches hold the answer
    of their centre (no edge in a cell, so every point of it has the centre's parity for every
    polygon); the cells an edge touches are marked (each edge cut into pieces no longer than a
    cell, each piece marking the cells of its bounding box, widened by ``1e-6 * cell``), and a
    run of unmarked cells along a row, connected and untouched, takes its first cell's answer,
    so the build tests one point per run. A query
    reads each point's cell and runs the exact test only on the points in marked cells, so it
    answers exactly what :func:`points_in_polygons` answers, at a fraction of the cost when the
    boundary is a small part of the area. Points off the grid are outside every polygon.

    ``cell``: the grid's cell size (the polygons' units); grown where the extent would need
    more than ``max_cells`` cells a side.
    """

    def __init__(self, polygons: Sequence[np.ndarray], cell: float = 0.5, max_cells: int = 4096) -> None:
        polys = [np.asarray(p, dtype=np.float64) for p in polygons]
        for i, p in enumerate(polys):
            if p.ndim != 2 or p.shape[1] != 2:
                raise ValueError(f"PolygonGrid: polygon {i} must be (V, 2) vertices, got shape {p.shape}")
        self.polygons = [p for p in polys if p.shape[0] >= 3]
        if not cell > 0:
            raise ValueError(f"PolygonGrid: cell must be > 0, got {cell}")
        if not self.polygons:
            self.origin, self.cell, self.state = np.zeros(2), float(cell), np.zeros((1, 1), dtype=np.int8)
            return
        a = np.concatenate(self.polygons)  # every edge's start vertex; b below, its end
        lo, hi = a.min(0), a.max(0)
        cell = max(float(cell), float((hi - lo).max()) / (max_cells - 1))
        shape = np.floor((hi - lo) / cell).astype(np.int64) + 1
        self.origin, self.cell = lo, cell
        # cells an edge touches: 2 (the exact test); the others: their centre's answer (0 / 1)
        b = np.concatenate([np.roll(p, -1, axis=0) for p in self.polygons])
        pieces = np.maximum(np.ceil(np.linalg.norm(b - a, axis=1) / cell).astype(np.int64), 1)
        edge = np.repeat(np.arange(a.shape[0]), pieces)
        k = np.arange(edge.size) - np.repeat(np.cumsum(pieces) - pieces, pieces)
        t0, t1 = (k / pieces[edge])[:, None], ((k + 1) / pieces[edge])[:, None]
        p0 = a[edge] + t0 * (b[edge] - a[edge])
        p1 = a[edge] + t1 * (b[edge] - a[edge])
        eps = 1e-6 * cell
        c0 = np.floor((np.minimum(p0, p1) - eps - lo) / cell).astype(np.int64).clip(0, shape - 1)
        c1 = np.floor((np.maximum(p0, p1) + eps - lo) / cell).astype(np.int64).clip(0, shape - 1)
        boundary = np.zeros(shape, dtype=bool)
        for dx in (0, 1, 2):  # a piece no longer than a cell, widened, spans at most three cells an axis
            for dy in (0, 1, 2):
                boundary[np.minimum(c0[:, 0] + dx, c1[:, 0]), np.minimum(c0[:, 1] + dy, c1[:, 1])] = True
        # a run of unmarked cells along a row is connected and no edge touches it: one answer,
        # its first cell's centre's
        free = ~boundary.ravel()
        first = free.copy()
        first[1:] &= ~free[:-1]
        first[:: shape[1]] = free[:: shape[1]]  # a row's first cell starts a run
        reps = np.nonzero(first)[0]
        centres = lo + (np.stack([reps // shape[1], reps % shape[1]], axis=1) + 0.5) * cell
        answer = points_in_polygons(centres, self.polygons).astype(np.int8)
        state = np.full(free.size, 2, dtype=np.int8)
        state[free] = answer[(np.cumsum(first) - 1)[free]]
        self.state = state.reshape(shape)

    def contains(self, xy: np.ndarray) -> np.ndarray:
        """(N,) bool: inside any polygon, exactly as :func:`points_in_polygons` answers."""
        xy = np.asarray(xy)
        if xy.ndim != 2 or xy.shape[1] != 2:
            raise ValueError(f"PolygonGrid.contains: xy must be (N, 2), got shape {xy.shape}")
        nx, ny = self.state.shape
        # column by column: numpy broadcasts an (N, 2) array against a (2,) one slowly
        fx = (xy[:, 0] - self.origin[0]) / self.cell
        fy = (xy[:, 1] - self.origin[1]) / self.cell
        with np.errstate(invalid="ignore"):  # NaN compares False: off the grid
            on = (fx >= 0) & (fx < nx) & (fy >= 0) & (fy < ny)
        cells = np.where(on, fx, 0).astype(np.int64) * ny + np.where(on, fy, 0).astype(np.int64)  # floor, as f >= 0
        st = np.where(on, self.state.ravel()[cells], 0)
        inside = st == 1
        exact = np.nonzero(st == 2)[0]
        if exact.size:
            inside[exact] = points_in_polygons(xy[exact], self.polygons)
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
