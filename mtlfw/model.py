"""A backbone plus any set of heads, built from config in one place."""

from __future__ import annotations

import inspect
from collections.abc import Mapping
from typing import Any

from torch import Tensor, nn

from mtlfw.backbones.base import Features
from mtlfw.data.batch import Batch
from mtlfw.heads.base import Head
from mtlfw.registry import BACKBONES, HEADS, RegistryError


def _plain(cfg: Any) -> dict:
    try:
        from omegaconf import DictConfig, OmegaConf

        if isinstance(cfg, DictConfig):
            return dict(OmegaConf.to_container(cfg, resolve=True))  # type: ignore[arg-type]
    except ImportError:  # pragma: no cover
        pass
    return dict(cfg)


class MultiTaskModel(nn.Module):
    """``backbone``: a registry config ``{name: ..., **kwargs}``; ``heads``: task -> head config.

    A head whose required features (``Head.requires``) the backbone does not provide fails
    here, at build time, naming both.
    """

    def __init__(self, backbone: Mapping[str, Any], heads: Mapping[str, Mapping[str, Any]]) -> None:
        super().__init__()
        if not heads:
            raise ValueError("MultiTaskModel needs at least one head; pick tasks with +task=all, +task=fg, +task=[fg,gh], ...")
        backbone = _plain(backbone)
        heads = {t: _plain(h) for t, h in heads.items()}
        # a backbone with an optional BEV branch (UNet3D) builds it only when a head needs it
        needs = {getattr(HEADS.get(h["name"]), "requires", "voxel") for h in heads.values() if "name" in h}
        if "bev" not in backbone and "name" in backbone:
            factory = BACKBONES.get(backbone["name"])
            if "bev" in inspect.signature(factory).parameters:
                backbone["bev"] = "bev" in needs
        self.backbone = BACKBONES.build(backbone)
        provides = tuple(getattr(self.backbone, "provides", ()))
        self.heads = nn.ModuleDict()
        for task, hcfg in heads.items():
            hcfg = _plain(hcfg)
            if "name" not in hcfg:
                raise RegistryError(f"head config for task {task!r} needs a 'name'; registered heads: {', '.join(HEADS.names())}")
            cls = HEADS.get(hcfg["name"])
            requires = getattr(cls, "requires", "voxel")
            if requires not in provides:
                raise ValueError(
                    f"head {hcfg['name']!r} (task {task!r}) needs {requires!r} features, but backbone "
                    f"{backbone.get('name')!r} provides only {list(provides)}"
                )
            if requires == "voxel" and "in_channels" not in hcfg:
                hcfg["in_channels"] = self.backbone.voxel_channels
            elif requires == "bev":
                hcfg.setdefault("in_channels", self.backbone.bev_out_channels)
                if getattr(self.backbone, "bev_is_final", False):
                    hcfg["bev_backbone"] = False  # the backbone already ends in its own 2D backbone
            head: Head = HEADS.build(hcfg)
            self.heads[task] = head

    def forward(self, batch: Batch) -> dict[str, Tensor]:
        feats: Features = self.backbone(batch if getattr(self.backbone, "takes_batch", False) else batch.voxels)
        return {t: h(feats) for t, h in self.heads.items()}

    def losses(self, outputs: Mapping[str, Tensor], batch: Batch) -> dict[str, Tensor]:
        """Per-task losses for the tasks whose labels exist in this batch (others are skipped)."""
        return {t: self.heads[t].loss(o, batch) for t, o in outputs.items() if self.heads[t].has_labels(batch)}

    def predict(self, batch: Batch) -> dict[str, Tensor]:
        outputs = self(batch)
        return {t: self.heads[t].decode(o, batch) for t, o in outputs.items()}
