"""The backbone contract: what a backbone declares it outputs, and what it hands to the heads."""

from __future__ import annotations

from abc import ABCMeta, abstractmethod
from collections.abc import Set as AbstractSet
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from mtlfw.ops import SparseTensor

FEATURE_KINDS = ("voxel", "bev")


@dataclass
class Features:
    """voxel: full-resolution decoder features (one row per input voxel, same order), if the
    backbone has a decoder; bev: (B, C, H, W) bird's-eye-view map, if it has a BEV branch;
    encoder: the coarsest sparse encoder output; inputs: the voxel tensor the backbone was
    given (raw mean point features, same rows as ``voxel``)."""

    voxel: SparseTensor | None = None
    bev: Tensor | None = None
    encoder: SparseTensor | None = None
    inputs: SparseTensor | None = None


@dataclass(frozen=True)
class FeatureSpec:
    """One output of a backbone: its channels and its stride in input voxels (or pillars).
    ``channels`` None: not known from the backbone's config (``why`` says what is missing);
    a head that needs it fails with that reason."""

    channels: int | None
    stride: float = 1
    why: str = ""


@dataclass(frozen=True)
class BackboneSpec:
    """What a backbone outputs (detectron2's ``output_shape()``): heads are built from it.

    ``voxel``: per-voxel features on the input voxels; ``bev``: the BEV map; ``bev_is_final``:
    the BEV map already went through a 2D backbone (a detection head adds none of its own).
    """

    voxel: FeatureSpec | None = None
    bev: FeatureSpec | None = None
    bev_is_final: bool = False

    def get(self, kind: str) -> FeatureSpec | None:
        if kind not in FEATURE_KINDS:
            raise ValueError(f"unknown feature kind {kind!r}; expected one of {FEATURE_KINDS}")
        return getattr(self, kind)

    @property
    def provides(self) -> tuple[str, ...]:
        return tuple(k for k in FEATURE_KINDS if getattr(self, k) is not None)


class Backbone(nn.Module, metaclass=ABCMeta):
    """``forward(batch) -> Features``; ``output_shape() -> BackboneSpec``.

    A subclass must write (abstract) :meth:`forward` and :meth:`output_shape`. Optional hooks:
    :meth:`from_config` (``from_config(needs, **cfg)`` builds it for heads that need the feature
    kinds ``needs``, so a backbone with optional branches builds only those; the default ignores
    ``needs``) and :meth:`training_error`.
    """

    @classmethod
    def from_config(cls, needs: AbstractSet[str], **cfg: Any) -> Backbone:
        return cls(**cfg)

    @abstractmethod
    def forward(self, batch: Any) -> Features:
        """The features of a :class:`~mtlfw.data.batch.Batch`, as :meth:`output_shape` declares them."""

    @abstractmethod
    def output_shape(self) -> BackboneSpec:
        """What this backbone outputs (channels and stride of each feature it provides): heads are
        built from it."""

    def training_error(self, device: torch.device) -> str | None:
        """Why this backbone cannot train on ``device``, or None (the default) when it can;
        checked when fitting starts, before the first step."""
        return None
