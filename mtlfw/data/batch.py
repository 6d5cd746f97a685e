"""The batch contract: a dataclass with points, the point -> voxel index, the voxel tensor and
whatever labels exist for its frames."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from mtlfw.data.frame import Frame
from mtlfw.data.labels import label_spec
from mtlfw.ops import SparseTensor, Voxelizer


@dataclass
class Batch:
    """Frames collated for a sparse network.

    points: (N, C) all frames' points, concatenated; ``point_batch`` (N,) their frame index.
    point2voxel: (N,) row of ``voxels`` holding each point, -1 for points not voxelized.
    voxels: the voxel :class:`SparseTensor` (mean point features per voxel).
    labels: per-point labels, (N, *spec.shape), for every registered label that exists in at
        least one frame; points of frames without it carry the spec's ignore value (-1 or NaN).
    attributes: raw per-point attributes present in every frame (e.g. ``ring``).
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
    attributes: dict[str, Tensor] = field(default_factory=dict)

    def frame_points(self, i: int) -> Tensor:
        """Indices of the points of frame ``i``."""
        return torch.nonzero(self.point_batch == i).squeeze(1)

    def has(self, task: str) -> bool:
        return task in self.labels

    def box_frames(self) -> list[int]:
        """The frames whose boxes are annotations (``meta["annotated_boxes"]`` not False): the
        frames detection trains and scores on."""
        return [i for i in range(self.batch_size)
                if not (i < len(self.meta) and isinstance(self.meta[i], dict) and self.meta[i].get("annotated_boxes") is False)]

    def to(self, device: torch.device | str) -> Batch:
        v = self.voxels
        vox = SparseTensor(v.features.to(device), v.indices.to(device), v.spatial_shape, v.batch_size, validate=False)
        return Batch(
            points=self.points.to(device), point_batch=self.point_batch.to(device),
            point2voxel=self.point2voxel.to(device), voxels=vox,
            labels={k: t.to(device) for k, t in self.labels.items()},
            boxes=[b.to(device) for b in self.boxes], box_labels=[b.to(device) for b in self.box_labels],
            batch_size=self.batch_size, class_names=self.class_names, meta=self.meta,
            attributes={k: t.to(device) for k, t in self.attributes.items()},
        )


def collate_frames(frames: Sequence[Frame], voxelizer: Voxelizer) -> Batch:
    """Concatenate variable-size frames and voxelize them (a batch of ``len(frames)``)."""
    if len(frames) == 0:
        raise ValueError("collate_frames: got no frames")
    pts = [torch.from_numpy(np.ascontiguousarray(f.points, dtype=np.float32)) for f in frames]
    vox = voxelizer(pts)
    labels: dict[str, Tensor] = {}
    names = sorted({k for f in frames for k in f.labels})
    for name in names:
        spec = label_spec(name)
        parts = [np.ascontiguousarray(f.labels[name], dtype=spec.numpy_dtype) if name in f.labels else spec.unknown(f.num_points)
                 for f in frames]
        labels[name] = torch.from_numpy(np.concatenate(parts))
    common = set.intersection(*(set(f.attributes) for f in frames))
    attributes = {k: torch.from_numpy(np.concatenate([f.attributes[k] for f in frames])) for k in sorted(common)}
    return Batch(
        points=torch.cat(pts), point_batch=torch.cat([torch.full((p.shape[0],), i, dtype=torch.long) for i, p in enumerate(pts)]),
        point2voxel=vox.point2voxel, voxels=vox.to_sparse(), labels=labels,
        boxes=[torch.from_numpy(np.ascontiguousarray(f.boxes, dtype=np.float32)) for f in frames],
        box_labels=[torch.from_numpy(np.ascontiguousarray(f.box_labels, dtype=np.int64)) for f in frames],
        batch_size=len(frames), class_names=frames[0].class_names, meta=[f.meta for f in frames], attributes=attributes,
    )
