"""Print parameter counts of the configured model, per part:

    python -m mtlfw.params +task=all
    python -m mtlfw.params +task=all model.backbone.bev=true
"""

from __future__ import annotations

import hydra
from omegaconf import DictConfig, OmegaConf

from mtlfw.apps.common import startup


def count(module) -> int:
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


def report(cfg: DictConfig) -> dict[str, int]:
    from mtlfw.model import MultiTaskModel

    startup(cfg.get("plugins") or [])
    mc = OmegaConf.to_container(cfg.model, resolve=True)
    model = MultiTaskModel(mc["backbone"], OmegaConf.to_container(cfg.heads, resolve=True))
    rows = {f"backbone ({cfg.model.backbone.name})": count(model.backbone)}
    rows.update({f"head {t}": count(h) for t, h in model.heads.items()})
    rows["total"] = count(model)
    return rows


@hydra.main(version_base="1.3", config_path="../conf", config_name="train")
def _main(cfg: DictConfig) -> None:
    rows = report(cfg)
    width = max(len(k) for k in rows)
    for k, v in rows.items():
        print(f"{k:<{width}}  {v:>12,d}")


def main() -> None:
    _main()


if __name__ == "__main__":
    main()
