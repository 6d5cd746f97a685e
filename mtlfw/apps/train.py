"""Train any subset of tasks: ``python -m mtlfw.train +task=all`` (see README)."""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Any

import hydra
from omegaconf import DictConfig, OmegaConf

from mtlfw.apps.common import build_datamodule, register_builtin, run_hydra, startup

log = logging.getLogger("mtlfw.train")

__all__ = ["build_datamodule", "headline_metrics", "main", "metrics_table", "register_builtin", "train"]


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


def headline_metrics(heads, task_metrics: dict[str, dict[str, float]]) -> dict[str, dict[str, float]]:
    """Per task, the metrics its head leads with (``Head.headline``), keyed ``val/<task>/<key>``."""
    out: dict[str, dict[str, float]] = {}
    for t, m in task_metrics.items():
        keys = [h.key for h in heads[t].headline] + [h.baseline for h in heads[t].headline if h.baseline]
        out[t] = {f"val/{t}/{k}": float(m[k]) for k in keys if k in m}
    return out


def metrics_table(heads, task_metrics: dict[str, dict[str, float]], score: float | None = None) -> str:
    """Markdown table of each task's headline metrics, as its head gives them (``Head.table_rows``),
    beside a predictor that learns nothing; the full set is in metrics.json and from
    ``python -m mtlfw.evaluate``."""
    lines = ["| task | metric | value | learns-nothing baseline |", "|---|---|---|---|"]
    for t, m in task_metrics.items():
        for name, value, base in heads[t].table_rows(m):
            lines.append(f"| {t} | {name} | {value} | {base} |")
    if score is not None:
        lines.append(f"\nval/score (mean primary score) = {score:.4f}")
    return "\n".join(lines)


def train(cfg: DictConfig) -> float | None:
    """Fit, validate, write checkpoints + metrics; return ``cfg.objective``'s final value."""
    import lightning as L
    from lightning.pytorch.callbacks import LearningRateMonitor, ModelCheckpoint, RichProgressBar

    from mtlfw.lit import MultiTaskLitModule

    startup(cfg.get("plugins") or [])
    if not cfg.heads:
        raise SystemExit("no task selected: add +task=all (or +task=fg, +task=[fg,gh], ...)")
    L.seed_everything(cfg.seed, workers=True)
    out = Path(cfg.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    model_cfg = OmegaConf.to_container(cfg.model, resolve=True)
    model_cfg["heads"] = OmegaConf.to_container(cfg.heads, resolve=True)
    module = MultiTaskLitModule(model_cfg, OmegaConf.to_container(cfg.balancer, resolve=True),
                                OmegaConf.to_container(cfg.optim, resolve=True))
    dm = build_datamodule(cfg, module.model.label_names())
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
        heads = module.model.heads
        (out / "metrics.json").write_text(json.dumps({"metrics": metrics, "headline": headline_metrics(heads, module.task_metrics),
                                                      "overrides": overrides, "fit_seconds": elapsed,
                                                      "parameters": n_params}, indent=2))
        table = metrics_table(heads, module.task_metrics, metrics.get("val/score"))
        (out / "metrics.md").write_text(table + "\n")
        print(f"\nvalidation metrics after {trainer.current_epoch} epochs ({elapsed:.0f} s):\n{table}\n"
              f"checkpoints: {out / 'checkpoints'}")
    value = metrics.get(cfg.objective)
    return None if value is None else float(value)


@hydra.main(version_base="1.3", config_path="../conf", config_name="train")
def _main(cfg: DictConfig) -> float | None:
    return train(cfg)


def main() -> float | None:
    return run_hydra(_main)


if __name__ == "__main__":
    main()
