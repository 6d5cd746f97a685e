"""Train any subset of tasks: ``python -m mtlfw.train +task=all`` (see README)."""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Any

import hydra
from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf

from mtlfw.apps.common import (
    MODEL_DATA_KEYS,
    build_datamodule,
    die_with_parent,
    lightning_logs_through_root,
    register_builtin,
    startup,
)

log = logging.getLogger("mtlfw.train")

__all__ = ["build_datamodule", "build_module", "headline_metrics", "main", "metrics_table", "register_builtin", "train"]


def _csv_logger(out: Path, resume_step: int | None):
    """The run's CSV log, ``logs/version_0/metrics.csv``. Resumed at ``resume_step`` (the
    checkpoint's global step), it continues the same file: the rows logged before that step
    are kept and those of the interrupted part, which is trained again, are dropped."""
    import csv

    from lightning.pytorch.loggers import CSVLogger

    logger = CSVLogger(save_dir=str(out), name="logs", version=0)
    path = Path(logger.log_dir) / "metrics.csv"
    kept, header = [], []
    if resume_step is not None and path.is_file():
        with path.open(newline="") as f:
            reader = csv.DictReader(f)
            header = list(reader.fieldnames or [])
            kept = [r for r in reader if r.get("step", "") != "" and int(float(r["step"])) < resume_step]
    writer = logger.experiment  # created now: Lightning's writer clears an old metrics.csv here
    if header:
        with path.open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=header)
            w.writeheader()
            w.writerows(kept)
        writer.metrics_keys = sorted(header)
    return logger


def _loggers(cfg: DictConfig, out: Path, resume_step: int | None = None):
    from lightning.pytorch.loggers import TensorBoardLogger

    name = cfg.logger.get("name", "csv") if cfg.get("logger") else None
    if name is None or name == "none":
        return False
    if name == "csv":
        return _csv_logger(out, resume_step)
    if name == "tensorboard":
        return TensorBoardLogger(save_dir=str(out), name="tb", version=0)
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


def build_module(cfg: DictConfig):
    """The LightningModule (model, balancer, optimiser settings, the data settings that define
    the model) and the data module of a train config, as the train command builds them."""
    from mtlfw.lit import MultiTaskLitModule

    model_cfg = OmegaConf.to_container(cfg.model, resolve=True)
    model_cfg["heads"] = OmegaConf.to_container(cfg.heads, resolve=True)
    data_cfg = OmegaConf.to_container(cfg.data, resolve=True)
    module = MultiTaskLitModule(model_cfg, OmegaConf.to_container(cfg.balancer, resolve=True),
                                OmegaConf.to_container(cfg.optim, resolve=True),
                                data_spec={k: data_cfg[k] for k in MODEL_DATA_KEYS if k in data_cfg},
                                nonfinite_loss=str(cfg.get("nonfinite_loss", "stop")))
    return module, build_datamodule(cfg, module.model.label_names())


def _clear_earlier_checkpoints(folder: Path, overwrite: bool) -> None:
    """A fresh run's checkpoint folder must not hold an earlier run's checkpoints: refused, or
    (``overwrite``, and every job of a sweep) deleted, so that best.ckpt and last.ckpt are always
    this run's."""
    earlier = sorted(folder.glob("*.ckpt")) if folder.is_dir() else []
    if not earlier:
        return
    names = ", ".join(p.name for p in earlier)
    if not overwrite:
        raise SystemExit(f"{folder} holds the checkpoints of an earlier run ({names}): continue it with resume=last, "
                         "replace it with overwrite=true, or choose another hydra.run.dir")
    for p in earlier + sorted(folder.glob("*.eval.json")) + sorted(folder.glob("*.eval.md")):  # and their reports
        p.unlink()
    log.warning("deleted the earlier run's checkpoints in %s (%s) and their evaluation reports", folder, names)


def train(cfg: DictConfig) -> float | None:
    """Fit, validate, write checkpoints + metrics; return ``cfg.objective``'s final value. The
    run folder (``cfg.output_dir``) is locked for the run: another live run holding it raises
    :class:`mtlfw.run_lock.RunFolderInUse`."""
    from mtlfw.run_lock import locked

    lightning_logs_through_root()
    startup(cfg.get("plugins") or [])
    if not cfg.heads:
        raise SystemExit("no task selected: add +task=all (or +task=fg, +task=[fg,gh], ...)")
    out = Path(cfg.output_dir)
    with locked(out):  # one writer per run folder (a no-op where the Hydra callback holds it already)
        return _train(cfg, out)


def _train(cfg: DictConfig, out: Path) -> float | None:
    import lightning as L
    from lightning.pytorch.callbacks import LearningRateMonitor, ModelCheckpoint, RichProgressBar

    from mtlfw.lit import FiniteModelCheckpoint, SafeCheckpointIO

    L.seed_everything(cfg.seed, workers=True)
    out.mkdir(parents=True, exist_ok=True)
    module, dm = build_module(cfg)
    if hasattr(dm, "check_fit"):  # a plugin's data module need not have it
        dm.check_fit()
    n_params = sum(p.numel() for p in module.model.parameters())
    log.info("model: %s backbone, heads %s, %d parameters", cfg.model.backbone.name, list(cfg.heads), n_params)
    resume = cfg.get("resume")
    if resume is None:
        from mtlfw.apps.sweep import in_multirun

        # a sweep launched again into its folder replaces its jobs (as Hydra does their configs)
        _clear_earlier_checkpoints(out / "checkpoints", bool(cfg.get("overwrite", False)) or in_multirun())
    # no version counter: best.ckpt is replaced in place (Lightning's default would write best-v1.ckpt
    # beside a best.ckpt it finds, and evaluate ckpt=.../best.ckpt would read the earlier one)
    ckpt = FiniteModelCheckpoint(dirpath=str(out / "checkpoints"), monitor=cfg.objective, mode=cfg.objective_mode,
                                 save_top_k=1, filename="best", enable_version_counter=False)
    # Lightning's save_last copies last.ckpt only when the monitored checkpoint is saved, i.e. when
    # the objective improves; a second callback without a monitor writes it after every epoch
    last = ModelCheckpoint(dirpath=str(out / "checkpoints"), monitor=None, save_top_k=1, filename="last",
                           enable_version_counter=False)
    resume_step = None
    if resume is not None:
        from mtlfw.checkpoint import CheckpointError, read_mtlfw_checkpoint

        resume = str(out / "checkpoints" / "last.ckpt") if resume == "last" else str(resume)
        if not Path(resume).is_file():
            raise SystemExit(f"resume={cfg.get('resume')}: no checkpoint at {resume} (the run's checkpoints/last.ckpt, "
                             "or give resume=<path to a .ckpt>)")
        try:
            resume_step = int(read_mtlfw_checkpoint(resume).get("global_step", 0))
        except CheckpointError as e:
            raise SystemExit(f"resume={cfg.get('resume')}: {e}") from None
    logger = _loggers(cfg, out, resume_step)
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
    trainer = L.Trainer(**OmegaConf.to_container(cfg.trainer, resolve=True), logger=logger, callbacks=callbacks,
                        default_root_dir=str(out), enable_model_summary=False, plugins=[SafeCheckpointIO()])
    t0 = time.perf_counter()
    trainer.fit(module, datamodule=dm, ckpt_path=resume)
    elapsed = time.perf_counter() - t0
    metrics = {k: float(v) for k, v in module.final_metrics.items()}
    if trainer.is_global_zero:
        from mtlfw.apps.common import hydra_overrides

        overrides = hydra_overrides()
        heads = module.model.heads
        from mtlfw.apps.sweep import sweep_id

        (out / "metrics.json").write_text(json.dumps({"status": "ok", "metrics": metrics,
                                                      "headline": headline_metrics(heads, module.task_metrics),
                                                      "overrides": overrides, "sweep_id": sweep_id(), "fit_seconds": elapsed,
                                                      "parameters": n_params}, indent=2))
        table = metrics_table(heads, module.task_metrics, metrics.get("val/score"))
        (out / "metrics.md").write_text(table + "\n")
        best = ckpt.best_model_score
        best_note = (f"; checkpoints/best.ckpt is the epoch with the highest {ckpt.monitor}, {float(best):.4f} "
                     "(python -m mtlfw.evaluate ckpt=... gives its tables)") if best is not None else ""
        print(f"\nvalidation metrics of the last of {trainer.current_epoch} epochs ({elapsed:.0f} s){best_note}:\n{table}\n"
              f"checkpoints: {out / 'checkpoints'}")
    value = metrics.get(cfg.objective)
    return None if value is None else float(value)


class RunFolderLock(Callback):
    """Locks a single run's folder (``hydra.run.dir``) before Hydra writes its config files and
    log there (:mod:`mtlfw.run_lock`): a second run into it stops at once, naming the holder,
    and leaves the first one's files as they were. A sweep's jobs are locked by ``train``."""

    def on_run_start(self, config: DictConfig, **kwargs: Any) -> None:
        from mtlfw import run_lock

        folder = Path(str(config.hydra.run.dir)).absolute()
        try:
            run_lock.acquire(folder)  # released at the run's end, or at exit
        except run_lock.RunFolderInUse as e:
            raise SystemExit(f"train: {e}") from None

    def on_run_end(self, config: DictConfig, **kwargs: Any) -> None:
        from mtlfw import run_lock

        run_lock.release(Path(str(config.hydra.run.dir)).absolute())


@hydra.main(version_base="1.3", config_path="../conf", config_name="train")
def _main(cfg: DictConfig) -> float | None:
    from mtlfw.apps.sweep import in_multirun, record_failure
    from mtlfw.lit import NonFiniteLoss
    from mtlfw.run_lock import RunFolderInUse

    if not in_multirun():
        try:
            return train(cfg)
        except RunFolderInUse as e:
            raise SystemExit(f"train: {e}") from None
        except NonFiniteLoss as e:  # the run's record says so; its last good checkpoint stays
            record_failure(Path(cfg.output_dir), e)
            raise SystemExit(f"train: {e}") from None
    try:
        return train(cfg)
    except RunFolderInUse as e:  # another process trains this job: its folder is left to it
        log.error("this sweep job was not run: %s", e)
        return float("nan")
    except Exception as e:  # one failed job of a sweep: recorded for the summary, the sweep goes on
        log.exception("this sweep job failed")
        record_failure(Path(cfg.output_dir), e)
        return float("nan")


def main() -> float | None:
    die_with_parent()  # a study's multirun: dies with the study
    return _main()


if __name__ == "__main__":
    main()
