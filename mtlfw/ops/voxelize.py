"""Voxelization: points -> one voxel per occupied cell, with the point -> voxel index."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from mtlfw.ops import native
from mtlfw.ops.sparse_tensor import SparseTensor, keys_to_indices


@dataclass
class Voxels:
    """Output of :class:`Voxelizer`.

    features: (V, C) mean of the kept points' values (x, y, z and extra channels).
    coords: (V, 4) int32 (batch, z, y, x), sorted by frame, then z, y, x.
    num_points: (V,) int32 points averaged into each voxel (after the per-voxel cap).
    point2voxel: (N,) int64 voxel row of every input point, -1 where the point is outside
        the range or was dropped by a cap.
    spatial_shape: (D, H, W).
    batch_size: B.
    """

    features: Tensor
    coords: Tensor
    num_points: Tensor
    point2voxel: Tensor
    spatial_shape: tuple[int, int, int]
    batch_size: int

    def to_sparse(self) -> SparseTensor:
        return SparseTensor(self.features, self.coords, self.spatial_shape, self.batch_size, validate=False)


def grid_cells(point_cloud_range: Sequence[float], cell_size: Sequence[float]) -> tuple[int, ...]:
    """Cells per axis of a range: ``ceil((max - min) / size)``, rounded first so that
    70.4 / 0.1 is 704 cells, not 705. ``cell_size`` may cover the first 2 or all 3 axes (x, y, z)."""
    if len(point_cloud_range) != 6:
        raise ValueError(f"point_cloud_range must be 6 values (x_min, y_min, z_min, x_max, y_max, z_max), got {list(point_cloud_range)}")
    if not all(float(c) > 0 for c in cell_size):
        raise ValueError(f"voxel/pillar size must be > 0 on every axis, got {list(cell_size)}")
    if not all(point_cloud_range[i + 3] > point_cloud_range[i] for i in range(3)):
        raise ValueError(f"point_cloud_range must have max > min on every axis, got {list(point_cloud_range)}")
    return tuple(
        math.ceil(round((point_cloud_range[i + 3] - point_cloud_range[i]) / cell_size[i], 6)) for i in range(len(cell_size))
    )


class Voxelizer:
    """Mean voxelization over a point-cloud range.

    Args:
        voxel_size: (vx, vy, vz) metres.
        point_cloud_range: (x_min, y_min, z_min, x_max, y_max, z_max) metres; a point is in
            range when ``min <= p < max`` on every axis.
        max_voxels: per-frame cap on voxels, or None. When a frame has more occupied cells,
            the voxels kept are those whose *first point comes earliest in that frame's point
            order* (the rule of spconv's PointToVoxel / OpenPCDet's voxel generator), so the
            choice is deterministic and independent of the device.
        max_points_per_voxel: cap on points averaged into one voxel, or None; the first points
            in input order are kept, the rest are marked -1 in ``point2voxel``.

    The grid is (D, H, W) = ceil((max - min) / voxel_size) along (z, y, x).
    """

    def __init__(
        self,
        voxel_size: Sequence[float],
        point_cloud_range: Sequence[float],
        max_voxels: int | None = None,
        max_points_per_voxel: int | None = None,
    ) -> None:
        if len(voxel_size) != 3 or any(v <= 0 for v in voxel_size):
            raise ValueError(f"voxel_size must be three positive metres (x, y, z), got {list(voxel_size)}")
        if len(point_cloud_range) != 6 or any(point_cloud_range[i + 3] <= point_cloud_range[i] for i in range(3)):
            raise ValueError(
                f"point_cloud_range must be (x_min, y_min, z_min, x_max, y_max, z_max) with min < max, got {list(point_cloud_range)}"
            )
        if max_voxels is not None and max_voxels <= 0:
            raise ValueError(f"max_voxels must be a positive count or None, got {max_voxels}")
        if max_points_per_voxel is not None and max_points_per_voxel <= 0:
            raise ValueError(f"max_points_per_voxel must be a positive count or None, got {max_points_per_voxel}")
        self.voxel_size = tuple(float(v) for v in voxel_size)
        self.point_cloud_range = tuple(float(v) for v in point_cloud_range)
        self.max_voxels = max_voxels
        self.max_points_per_voxel = max_points_per_voxel
        self.grid_size = grid_cells(point_cloud_range, voxel_size)  # (x, y, z)
        self.spatial_shape = (self.grid_size[2], self.grid_size[1], self.grid_size[0])  # (D, H, W)

    def __call__(self, points: Tensor | Sequence[Tensor], batch_idx: Tensor | None = None) -> Voxels:
        """Voxelize one frame (N, 3+F), a list of frames, or stacked points with ``batch_idx`` (N,)."""
        if isinstance(points, (list, tuple)):
            if len(points) == 0:
                raise ValueError("Voxelizer: got an empty list of frames")
            for i, p in enumerate(points):
                _check_points(p, f"points[{i}]")
            if len({p.shape[1] for p in points}) != 1:
                raise ValueError(f"Voxelizer: frames have different channel counts {[p.shape[1] for p in points]}")
            batch_idx = torch.cat([torch.full((p.shape[0],), i, dtype=torch.long, device=p.device) for i, p in enumerate(points)])
            batch_size = len(points)
            points = torch.cat(list(points), dim=0)
        else:
            _check_points(points, "points")
            if batch_idx is None:
                batch_idx = torch.zeros(points.shape[0], dtype=torch.long, device=points.device)
                batch_size = 1
            else:
                if batch_idx.shape != (points.shape[0],):
                    raise ValueError(f"Voxelizer: batch_idx must be ({points.shape[0]},), got {tuple(batch_idx.shape)}")
                batch_idx = batch_idx.long()
                if batch_idx.numel() and int(batch_idx.min()) < 0:
                    raise ValueError(f"Voxelizer: batch_idx must be >= 0, got a minimum of {int(batch_idx.min())}")
                batch_size = int(batch_idx.max()) + 1 if batch_idx.numel() else 1
        return self._voxelize(points, batch_idx, batch_size)

    def _voxelize(self, points: Tensor, batch_idx: Tensor, batch_size: int) -> Voxels:
        if points.dtype == torch.float32 and native.usable(points, batch_idx):
            feats, vkeys, counts, point2voxel = native.voxelize(
                points, batch_idx, batch_size, self.point_cloud_range, self.voxel_size, self.grid_size,
                self.max_points_per_voxel, self.max_voxels)
            return Voxels(feats, keys_to_indices(vkeys, self.spatial_shape), counts, point2voxel, self.spatial_shape,
                          batch_size)
        device = points.device
        n = points.shape[0]
        d, h, w = self.spatial_shape
        lo = torch.tensor(self.point_cloud_range[:3], device=device, dtype=points.dtype)
        vs = torch.tensor(self.voxel_size, device=device, dtype=points.dtype)
        cell = torch.floor((points[:, :3] - lo) / vs).long()  # (N, 3) as x, y, z
        inside = ((cell >= 0) & (cell < torch.tensor(self.grid_size, device=device))).all(dim=1)
        inside &= torch.isfinite(points[:, :3]).all(dim=1)
        key = ((batch_idx * d + cell[:, 2]) * h + cell[:, 1]) * w + cell[:, 0]
        big = batch_size * d * h * w
        key = torch.where(inside, key, torch.full_like(key, big))  # out of range sorts last

        # a stable sort groups points by cell and keeps input order inside each cell
        skey, order = _stable_sort(key, big)
        is_start = torch.ones(n, dtype=torch.bool, device=device)
        is_start[1:] = skey[1:] != skey[:-1]
        group = torch.cumsum(is_start.long(), 0) - 1  # cell group of each sorted point
        starts = torch.nonzero(is_start).squeeze(1)
        keep = skey < big
        if self.max_points_per_voxel is not None:
            keep &= torch.arange(n, device=device) - starts[group] < self.max_points_per_voxel

        gkey = skey[starts]
        gvalid = gkey < big
        if self.max_voxels is not None:
            # per frame, keep the cells whose first point comes earliest in input order
            first = order[starts]  # stable sort: the group's first element is its earliest point
            frame = gkey // (d * h * w)
            rank_order = torch.argsort(frame * (n + 1) + first)
            fsorted = frame[rank_order]
            fstart = torch.ones_like(fsorted, dtype=torch.bool)
            fstart[1:] = fsorted[1:] != fsorted[:-1]
            fgroup_start = torch.nonzero(fstart).squeeze(1)
            pos_in_frame = torch.arange(fsorted.numel(), device=device) - fgroup_start[torch.cumsum(fstart.long(), 0) - 1]
            within = torch.empty_like(gvalid)
            within[rank_order] = pos_in_frame < self.max_voxels
            gvalid &= within
            keep &= gvalid[group]

        vox_id = torch.cumsum(gvalid.long(), 0) - 1  # kept cells keep their key order
        point2voxel = torch.full((n,), -1, dtype=torch.long, device=device)
        point2voxel[order[keep]] = vox_id[group[keep]]
        vkeys = gkey[gvalid]
        nvox = vkeys.numel()
        kept = point2voxel >= 0
        pv = point2voxel[kept]
        ones = torch.ones(pv.numel(), dtype=points.dtype, device=device)
        counts = torch.zeros(nvox, dtype=points.dtype, device=device).index_add_(0, pv, ones)
        feats = torch.zeros(nvox, points.shape[1], dtype=points.dtype, device=device).index_add_(0, pv, points[kept])
        feats = feats / counts.clamp(min=1).unsqueeze(1)
        coords = keys_to_indices(vkeys, self.spatial_shape)
        return Voxels(feats, coords, counts.int(), point2voxel, self.spatial_shape, batch_size)


def _stable_sort(key: Tensor, big: int) -> tuple[Tensor, Tensor]:
    """``torch.sort(key, stable=True)`` for keys in [0, big]. On the CPU: numpy's vectorised sort
    of key * n + position (unique values, so their order is the stable order), ~4x faster on one
    thread than torch's stable sort."""
    n = key.numel()
    if key.device.type != "cpu" or n == 0 or (big + 1) * n >= 2**62:
        return torch.sort(key, stable=True)
    comp = np.sort((key * n + torch.arange(n)).numpy())
    return torch.from_numpy(comp // n), torch.from_numpy(comp % n)


def _check_points(p: Tensor, name: str) -> None:
    if not isinstance(p, Tensor) or p.ndim != 2 or p.shape[1] < 3 or not p.is_floating_point():
        raise ValueError(
            f"Voxelizer: {name} must be a float (N, 3+F) tensor of x, y, z[, features], got "
            f"{getattr(p, 'dtype', type(p))} of shape {tuple(getattr(p, 'shape', ()))}"
        )
