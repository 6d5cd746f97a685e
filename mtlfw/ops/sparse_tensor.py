"""The sparse voxel tensor that every sparse op consumes and produces."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor

from mtlfw.ops import native


def _as_shape(spatial_shape: Sequence[int] | Tensor, name: str = "spatial_shape") -> tuple[int, int, int]:
    shape = tuple(int(s) for s in (spatial_shape.tolist() if isinstance(spatial_shape, Tensor) else spatial_shape))
    if len(shape) != 3 or any(s <= 0 for s in shape):
        raise ValueError(f"{name} must be three positive ints (D, H, W) = (z, y, x) sizes, got {shape}")
    return shape  # type: ignore[return-value]


def linear_keys(indices: Tensor, spatial_shape: Sequence[int]) -> Tensor:
    """Row-major int64 key of (batch, z, y, x) coords: ``((b*D + z)*H + y)*W + x``."""
    d, h, w = spatial_shape
    idx = indices.long()
    return ((idx[:, 0] * d + idx[:, 1]) * h + idx[:, 2]) * w + idx[:, 3]


def keys_to_indices(keys: Tensor, spatial_shape: Sequence[int]) -> Tensor:
    """Inverse of :func:`linear_keys` (keys >= 0); returns int32 (N, 4) coords (batch, z, y, x)."""
    if keys.dtype == torch.int64 and keys.dim() == 1 and native.usable(keys):
        return native.keys_to_coords(keys, spatial_shape)
    d, h, w = spatial_shape
    x = keys % w
    r = keys // w
    y = r % h
    r = r // h
    z = r % d
    b = r // d
    return torch.stack([b, z, y, x], dim=1).int()


class SparseTensor:
    """Sparse voxel features on a (batch, z, y, x) grid.

    Args:
        features: (N, C) float features, one row per active site.
        indices: (N, 4) int coords (batch, z, y, x); stored as int32.
        spatial_shape: (D, H, W), the grid size along z, y, x.
        batch_size: number of frames B; batch ids lie in [0, B).
        indice_dict: kernel-map cache shared by every tensor derived from this one
            (``replace_feature`` and every conv output share it), keyed by ``indice_key``.
        validate: check indices (dtype, shape, bounds, duplicates); costs one sort.

    The same constructor signature as spconv's ``SparseConvTensor``, so spconv models port by
    changing their import (``SparseConvTensor`` is an alias of this class).
    """

    def __init__(
        self,
        features: Tensor,
        indices: Tensor,
        spatial_shape: Sequence[int] | Tensor,
        batch_size: int,
        indice_dict: dict[Any, Any] | None = None,
        validate: bool = True,
    ) -> None:
        self.spatial_shape = _as_shape(spatial_shape)
        self.batch_size = int(batch_size)
        if validate:
            _validate(features, indices, self.spatial_shape, self.batch_size)
        self._features = features
        self.indices = indices if indices.dtype == torch.int32 else indices.int()
        self.indice_dict: dict[Any, Any] = {} if indice_dict is None else indice_dict

    @property
    def features(self) -> Tensor:
        return self._features

    @features.setter
    def features(self, value: Tensor) -> None:
        if value.ndim != 2 or value.shape[0] != self.indices.shape[0]:
            raise ValueError(
                f"features must be (N={self.indices.shape[0]}, C) to match indices, got {tuple(value.shape)}"
            )
        self._features = value

    def replace_feature(self, features: Tensor) -> SparseTensor:
        """A tensor with new features on the same sites, sharing the kernel-map cache."""
        if features.ndim != 2 or features.shape[0] != self.indices.shape[0]:
            raise ValueError(
                f"replace_feature: expected ({self.indices.shape[0]}, C) features, got {tuple(features.shape)}"
            )
        return SparseTensor(features, self.indices, self.spatial_shape, self.batch_size, self.indice_dict, validate=False)

    @property
    def num_channels(self) -> int:
        return self._features.shape[1]

    def __len__(self) -> int:
        return self.indices.shape[0]

    def find_indice_pair(self, key: Any) -> Any:
        return self.indice_dict.get(key)

    def dense(self, channels_first: bool = True) -> Tensor:
        """Zero-filled dense grid (B, C, D, H, W), or (B, D, H, W, C) with ``channels_first=False``."""
        from mtlfw.ops.dense import to_dense

        out = to_dense(self)
        return out if channels_first else out.permute(0, 2, 3, 4, 1).contiguous()

    def __repr__(self) -> str:
        return (
            f"SparseTensor(n={len(self)}, channels={self.num_channels}, spatial_shape={self.spatial_shape}, "
            f"batch_size={self.batch_size}, device={self._features.device})"
        )


SparseConvTensor = SparseTensor


def _validate(features: Tensor, indices: Tensor, shape: tuple[int, int, int], batch_size: int) -> None:
    if not isinstance(features, Tensor) or not features.is_floating_point() or features.ndim != 2:
        raise TypeError(
            f"SparseTensor features must be a floating-point (N, C) tensor, got "
            f"{getattr(features, 'dtype', type(features))} of shape {tuple(getattr(features, 'shape', ()))}"
        )
    if not isinstance(indices, Tensor) or indices.dtype not in (torch.int32, torch.int64) or indices.ndim != 2 or indices.shape[1] != 4:
        raise TypeError(
            f"SparseTensor indices must be an int32/int64 (N, 4) tensor of (batch, z, y, x), got "
            f"{getattr(indices, 'dtype', type(indices))} of shape {tuple(getattr(indices, 'shape', ()))}"
        )
    if indices.shape[0] != features.shape[0]:
        raise ValueError(f"SparseTensor: {indices.shape[0]} indices but {features.shape[0]} feature rows")
    if indices.device != features.device:
        raise ValueError(f"SparseTensor: indices on {indices.device} but features on {features.device}")
    if batch_size <= 0:
        raise ValueError(f"SparseTensor batch_size must be positive, got {batch_size}")
    if indices.shape[0] == 0:
        return
    lo = indices.min(dim=0).values
    hi = indices.max(dim=0).values
    limits = (batch_size, *shape)
    names = ("batch", "z", "y", "x")
    for d in range(4):
        if lo[d] < 0 or hi[d] >= limits[d]:
            raise ValueError(
                f"SparseTensor indices column {d} ({names[d]}) spans [{int(lo[d])}, {int(hi[d])}] but must lie in "
                f"[0, {limits[d]}) for batch_size={batch_size}, spatial_shape={shape}"
            )
    keys = linear_keys(indices, shape)
    sk = keys.sort().values
    dup = sk[1:] == sk[:-1]
    if bool(dup.any()):
        first = int(sk[1:][dup][0])
        coord = keys_to_indices(torch.tensor([first]), shape)[0].tolist()
        raise ValueError(
            f"SparseTensor indices contain {int(dup.sum())} duplicate coordinate(s), e.g. (batch, z, y, x) = {coord}; "
            "each active site must appear once (voxelize or aggregate first)"
        )
