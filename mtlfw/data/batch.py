"""The batch contract: a dataclass with points, the point -> voxel index, the voxel tensor and
whatever labels exist for its frames."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from mtlfw.data.frame import POINT_LABELS, Frame
from mtlfw.ops import SparseTensor, Voxelizer


@dataclass
class Batch:
    """Frames collated for a sparse network.

    points: (N, C) all frames' points, concatenated; ``point_batch`` (N,) their frame index.
    point2voxel: (N,) row of ``voxels`` holding each point, -1 for points not voxelized.
    voxels: the voxel :class:`SparseTensor` (mean point features per voxel).
    labels: per-point labels (N,) / (N, 3) for every task whose label exists in at least one
        frame; points of frames without that label carry the ignore value (-1 or NaN).
    boxes, box_labels: per frame, (M_i, 7) and (M_i,).
    """

    points: Tensor
    point_batch: Tensor
    point2voxel: Tensor
    voxels: SparseTensor
    labels: dict[str, Tensor]
    boxes: list[Tensor]
    box_labels: list[Tensor]
    batch_size: int
    class_names: tuple[str, ...] = ("VEHICLE", "PEDESTRIAN")
    meta: list[dict] = field(default_factory=list)

    def has(self, task: str) -> bool:
        return task in self.labels

    def to(self, device: torch.device | str) -> Batch:
        v = self.voxels
        vox = SparseTensor(v.features.to(device), v.indices.to(device), v.spatial_shape, v.batch_size, validate=False)
        return Batch(
            points=self.points.to(device), point_batch=self.point_batch.to(device),
            point2voxel=self.point2voxel.to(device), voxels=vox,
            labels={k: t.to(device) for k, t in self.labels.items()},
            boxes=[b.to(device) for b in self.boxes], box_labels=[b.to(device) for b in self.box_labels],
            batch_size=self.batch_size, class_names=self.class_names, meta=self.meta,
        )


def collate_frames(frames: Sequence[Frame], voxelizer: Voxelizer) -> Batch:
    """Concatenate variable-size frames and voxelize them (a batch of ``len(frames)``)."""
    if len(frames) == 0:
        raise ValueError("collate_frames: got no frames")
    pts = [torch.from_numpy(np.ascontiguousarray(f.points, dtype=np.float32)) for f in frames]
    vox = voxelizer(pts)
    labels: dict[str, Tensor] = {}
    for name, kind in POINT_LABELS.items():
        if not any(name in f.labels for f in frames):
            continue
        parts = []
        for f in frames:
            if name in f.labels:
                arr = f.labels[name]
                parts.append(torch.from_numpy(np.ascontiguousarray(arr, dtype=np.float32 if kind == "float" else np.int64)))
            else:
                shape = (f.num_points, 3) if name == "ip" else (f.num_points,)
                parts.append(torch.full(shape, float("nan")) if kind == "float" else torch.full(shape, -1, dtype=torch.long))
        labels[name] = torch.cat(parts)
    return Batch(
        points=torch.cat(pts), point_batch=torch.cat([torch.full((p.shape[0],), i, dtype=torch.long) for i, p in enumerate(pts)]),
        point2voxel=vox.point2voxel, voxels=vox.to_sparse(), labels=labels,
        boxes=[torch.from_numpy(np.ascontiguousarray(f.boxes, dtype=np.float32)) for f in frames],
        box_labels=[torch.from_numpy(np.ascontiguousarray(f.box_labels, dtype=np.int64)) for f in frames],
        batch_size=len(frames), class_names=frames[0].class_names, meta=[f.meta for f in frames],
    )
