"""Train any subset of tasks: ``python -m mtlfw.train +task=all`` (see README)."""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Any

import hydra
from omegaconf import DictConfig, OmegaConf

import mtlfw.resolvers  # noqa: F401  (registers ${grid_shape:...})

log = logging.getLogger("mtlfw.train")


def register_builtin() -> None:
    """Import the built-in plugins so their registry entries exist."""
    import mtlfw.backbones
    import mtlfw.balancers
    import mtlfw.data.datamodule
    import mtlfw.heads  # noqa: F401


def build_datamodule(cfg: DictConfig):
    from mtlfw.registry import DATASETS

    return DATASETS.build(OmegaConf.to_container(cfg.data, resolve=True))


def _loggers(cfg: DictConfig, out: Path):
    from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger

    name = cfg.logger.get("name", "csv") if cfg.get("logger") else None
    if name is None or name == "none":
        return False
    if name == "csv":
        return CSVLogger(save_dir=str(out), name="logs")
    if name == "tensorboard":
        return TensorBoardLogger(save_dir=str(out), name="tb")
    raise ValueError(f"logger.name must be csv, tensorboard or none, got {name!r}")


HEADLINE = ("ap", "iou", "acc", "rmse_all", "mae_all", "plane_rmse_all", "map_bev", "map_3d")


def metrics_table(metrics: dict[str, float]) -> str:
    """Markdown table: one row per task, its headline metrics as columns (GH in cm, IP x100;
    the full set is in metrics.json and from ``python -m mtlfw.evaluate``)."""
    per_task: dict[str, dict[str, float]] = {}
    for k, v in metrics.items():
        parts = k.split("/")
        if len(parts) == 3 and parts[2] in HEADLINE:
            per_task.setdefault(parts[1], {})[parts[2]] = v
    cols = [c for c in HEADLINE if any(c in m for m in per_task.values())]
    lines = ["| task | " + " | ".join(cols) + " |", "|" + "---|" * (len(cols) + 1)]
    for t, m in per_task.items():
        lines.append(f"| {t} | " + " | ".join(f"{m[c]:.4f}" if c in m else "-" for c in cols) + " |")
    if "val/score" in metrics:
        lines.append(f"\nval/score (mean primary score) = {metrics['val/score']:.4f}")
    return "\n".join(lines)


def train(cfg: DictConfig) -> float | None:
    """Fit, validate, write checkpoints + metrics; return ``cfg.objective``'s final value."""
    import lightning as L
    from lightning.pytorch.callbacks import LearningRateMonitor, ModelCheckpoint, RichProgressBar

    from mtlfw.lit import MultiTaskLitModule
    from mtlfw.registry import load_plugins

    register_builtin()
    load_plugins(cfg.get("plugins") or [])
    if not cfg.heads:
        raise SystemExit("no task selected: add +task=all (or +task=fg, +task=[fg,gh], ...)")
    L.seed_everything(cfg.seed, workers=True)
    out = Path(cfg.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    dm = build_datamodule(cfg)
    model_cfg = OmegaConf.to_container(cfg.model, resolve=True)
    model_cfg["heads"] = OmegaConf.to_container(cfg.heads, resolve=True)
    module = MultiTaskLitModule(model_cfg, OmegaConf.to_container(cfg.balancer, resolve=True),
                                OmegaConf.to_container(cfg.optim, resolve=True))
    n_params = sum(p.numel() for p in module.model.parameters())
    log.info("model: %s backbone, heads %s, %d parameters", cfg.model.backbone.name, list(cfg.heads), n_params)
    ckpt = ModelCheckpoint(dirpath=str(out / "checkpoints"), monitor=cfg.objective, mode=cfg.objective_mode, save_top_k=1,
                           filename="best")
    # Lightning's save_last copies last.ckpt only when the monitored checkpoint is saved, i.e. when
    # the objective improves; a second callback without a monitor writes it after every epoch
    last = ModelCheckpoint(dirpath=str(out / "checkpoints"), monitor=None, save_top_k=1, filename="last",
                           enable_version_counter=False)
    logger = _loggers(cfg, out)
    callbacks: list[Any] = [ckpt, last]
    if logger:
        callbacks.append(LearningRateMonitor(logging_interval="step"))
    if cfg.trainer.get("enable_progress_bar", True):
        try:
            callbacks.append(RichProgressBar())
        except ModuleNotFoundError:  # rich missing: Lightning's default bar
            pass
    for cb in cfg.get("callbacks") or []:
        callbacks.append(hydra.utils.instantiate(cb))
    trainer = L.Trainer(**OmegaConf.to_container(cfg.trainer, resolve=True), logger=logger,
                        callbacks=callbacks, default_root_dir=str(out), enable_model_summary=False)
    resume = cfg.get("resume")
    if resume == "last":
        resume = str(out / "checkpoints" / "last.ckpt")
    t0 = time.perf_counter()
    trainer.fit(module, datamodule=dm, ckpt_path=resume)
    elapsed = time.perf_counter() - t0
    metrics = {k: float(v) for k, v in module.final_metrics.items()}
    if trainer.is_global_zero:
        overrides: list[str] = []
        try:
            from hydra.core.hydra_config import HydraConfig

            overrides = list(HydraConfig.get().overrides.task)
        except ValueError:  # called without Hydra (tests, notebooks)
            pass
        (out / "metrics.json").write_text(json.dumps({"metrics": metrics, "overrides": overrides, "fit_seconds": elapsed,
                                                      "parameters": n_params}, indent=2))
        table = metrics_table(metrics)
        (out / "metrics.md").write_text(table + "\n")
        print(f"\nvalidation metrics after {trainer.current_epoch} epochs ({elapsed:.0f} s):\n{table}\n"
              f"checkpoints: {out / 'checkpoints'}")
    value = metrics.get(cfg.objective)
    return None if value is None else float(value)


@hydra.main(version_base="1.3", config_path="conf", config_name="train")
def main(cfg: DictConfig) -> float | None:
    return train(cfg)


if __name__ == "__main__":
    main()
