"""A backbone plus any set of heads, built from config in one place."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor, nn

from mtlfw.backbones.base import Backbone, BackboneSpec, Features
from mtlfw.data.batch import Batch
from mtlfw.heads.base import Head
from mtlfw.registry import BACKBONES, HEADS, RegistryError, config_dict


def build_backbone(cfg: Mapping[str, Any], needs: set[str]) -> Backbone:
    """The backbone of ``cfg`` (``{name: ..., **kwargs}``), built for heads that need ``needs``."""
    cfg = config_dict(cfg)
    if "name" not in cfg:
        raise RegistryError(f"backbone config needs a 'name'; registered backbones: {', '.join(BACKBONES.names())}")
    name = cfg.pop("name")
    factory = BACKBONES.get(name)
    if not (isinstance(factory, type) and issubclass(factory, Backbone)):
        raise TypeError(f"backbone {name!r} ({factory!r}) must be a subclass of mtlfw.backbones.Backbone "
                        "(forward(batch) -> Features, output_shape() -> BackboneSpec)")
    try:
        return factory.from_config(needs, **cfg)
    except TypeError as e:
        raise TypeError(f"building backbone {name!r} ({factory.__module__}.{factory.__qualname__}): {e}") from e


def _to_fp32(out: Any) -> Any:
    """Low-precision float tensors (bf16, fp16) in a head's output, nested in dicts, lists and
    tuples, as fp32; everything else as it is."""
    if isinstance(out, Tensor):
        return out.float() if out.dtype in (torch.bfloat16, torch.float16) else out
    if isinstance(out, dict):
        return {k: _to_fp32(v) for k, v in out.items()}
    if isinstance(out, (list, tuple)) and not hasattr(out, "_fields"):
        return type(out)(_to_fp32(v) for v in out)
    return out


class MultiTaskModel(nn.Module):
    """``backbone``: a registry config ``{name: ..., **kwargs}``; ``heads``: task -> head config.

    The backbone is built for the feature kinds the heads require, declares what it outputs
    (:meth:`Backbone.output_shape`), and each head is built from that declaration
    (:meth:`Head.from_spec`); a head whose required features the backbone does not declare
    fails here, naming both.
    """

    def __init__(self, backbone: Mapping[str, Any], heads: Mapping[str, Mapping[str, Any]]) -> None:
        super().__init__()
        if not heads:
            raise ValueError("MultiTaskModel needs at least one head; pick tasks with +task=all, +task=fg, +task=[fg,gh], ...")
        heads = {t: config_dict(h) for t, h in heads.items()}
        classes: dict[str, type[Head]] = {}
        for task, hcfg in heads.items():
            if "name" not in hcfg:
                raise RegistryError(f"head config for task {task!r} needs a 'name'; registered heads: {', '.join(HEADS.names())}")
            cls = HEADS.get(hcfg["name"])
            if not (isinstance(cls, type) and issubclass(cls, Head)):
                raise TypeError(f"head {hcfg['name']!r} (task {task!r}) must be a subclass of mtlfw.heads.Head, got {cls!r}")
            classes[task] = cls
        needs = {t: classes[t].required_features(**{k: v for k, v in h.items() if k != "name"}) for t, h in heads.items()}
        self.backbone = build_backbone(backbone, {kind for kinds in needs.values() for kind in kinds})
        self.spec: BackboneSpec = self.backbone.output_shape()
        bname = config_dict(backbone).get("name")
        self.heads = nn.ModuleDict()
        for task, hcfg in heads.items():
            cls = classes[task]
            name = hcfg.pop("name")
            for kind in needs[task]:
                if self.spec.get(kind) is None:
                    raise ValueError(f"head {name!r} (task {task!r}) needs {kind!r} features, but backbone {bname!r} "
                                     f"provides only {list(self.spec.provides)}")
            try:
                self.heads[task] = cls.from_spec(self.spec, **hcfg)
            except TypeError as e:
                raise TypeError(f"building head {name!r} for task {task!r} ({cls.__module__}.{cls.__qualname__}): {e}") from e

    def label_names(self) -> list[str]:
        """Every label the heads read (the data pipeline derives those a data set lacks)."""
        return list(dict.fromkeys(n for h in self.heads.values() for n in h.label_names()))

    def forward(self, batch: Batch) -> dict[str, Any]:
        return self.heads_forward(self.backbone(batch))

    def heads_forward(self, feats: Features) -> dict[str, Any]:
        """Every head's raw outputs from the backbone's features."""
        # under bf16 autocast the heads compute in bf16; what they hand on (to losses, metrics,
        # decoding) is fp32
        return {t: _to_fp32(h(feats)) for t, h in self.heads.items()}

    def loss_parts(self, outputs: Mapping[str, Any], batch: Batch) -> dict[str, dict[str, Tensor]]:
        """Per task, its loss parts, for the tasks whose labels exist in this batch (others are skipped)."""
        return {t: self.heads[t].loss(o, batch) for t, o in outputs.items() if self.heads[t].has_labels(batch)}

    def losses(self, outputs: Mapping[str, Any], batch: Batch) -> dict[str, Tensor]:
        """Per-task losses (each head's total of its parts) for the tasks labelled in this batch."""
        return {t: self.heads[t].total_loss(p) for t, p in self.loss_parts(outputs, batch).items()}

    def predict(self, batch: Batch) -> dict[str, Any]:
        return self.decode(self(batch), batch)

    def decode(self, outputs: Mapping[str, Any], batch: Batch) -> dict[str, Any]:
        """Every head's decoded predictions from its raw ``outputs`` (what :meth:`forward` gave)."""
        return {t: self.heads[t].decode(o, batch) for t, o in outputs.items()}
