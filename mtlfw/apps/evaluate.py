"""Evaluate a checkpoint the way the LidarMTL paper reports it:

    python -m mtlfw.evaluate ckpt=outputs/2026-01-01/12-00-00/checkpoints/best.ckpt

Runs Lightning's validation loop with the module's own metrics (exact AP) over the
checkpoint's validation data, prints each head's tables (detection by class and range with
mAP; FG/DA/GC; GH over all and foreground points with the ground-plane baseline; IP with the
constant predictors; any plugin task's own) and writes the same numbers as
``<ckpt>.eval.json`` and ``<ckpt>.eval.md`` next to the checkpoint.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import hydra
from omegaconf import DictConfig

from mtlfw.apps.common import PRECISIONS, inference_precision, load_checkpoint
from mtlfw.heads.base import ReportTable


def merge_tables(tables: list[ReportTable]) -> list[ReportTable]:
    """Tables with the same title and header become one (rows in order)."""
    merged: dict[tuple, ReportTable] = {}
    for t in tables:
        key = (t.title, tuple(t.header))
        if key in merged:
            merged[key].rows.extend(t.rows)
        else:
            merged[key] = ReportTable(t.title, list(t.header), [list(r) for r in t.rows])
    return list(merged.values())


def build_tables(heads, results: dict[str, dict[str, float]]) -> list[ReportTable]:
    """Every head's report tables for its results, merged where they share a title."""
    return merge_tables([tab for t, m in results.items() for tab in heads[t].report(m, t)])


def to_markdown(tables: list[ReportTable]) -> str:
    out = []
    for t in tables:
        out.append(f"### {t.title}\n")
        out.append("| " + " | ".join(t.header) + " |")
        out.append("|" + "---|" * len(t.header))
        out.extend("| " + " | ".join(r) + " |" for r in t.rows)
        out.append("")
    return "\n".join(out)


def print_tables(tables: list[ReportTable]) -> None:
    try:
        from rich.console import Console
        from rich.table import Table
    except ModuleNotFoundError:  # pragma: no cover
        print(to_markdown(tables))
        return
    console = Console()
    for t in tables:
        tab = Table(title=t.title)
        for h in t.header:
            tab.add_column(h, justify="right" if h else "left")
        for r in t.rows:
            tab.add_row(*r)
        console.print(tab)


def validate(module, dm, split: str = "val", precision: str = "fp32", accelerator: str = "auto") -> dict[str, dict[str, float]]:
    """Each task's metrics of ``module`` over ``dm``'s ``split`` ("val" or "test"); those of each
    data set of a mix are in ``module.set_task_metrics`` after it."""
    import lightning as L

    from mtlfw.apps.common import lightning_logs_through_root

    lightning_logs_through_root()
    loader = dm.eval_dataloader(split)
    trainer = L.Trainer(accelerator=accelerator, devices=1, logger=False, enable_checkpointing=False,
                        enable_progress_bar=False, enable_model_summary=False, inference_mode=False,
                        precision=PRECISIONS[precision])
    trainer.validate(module, dataloaders=loader, verbose=False)
    return {t: dict(module.task_metrics.get(t, {})) for t in module.model.heads}


def load_run(ckpt: str | Path, data: dict | None = None, exact: bool = True, plugins=()):
    """(module in eval mode, data module) of a training run's checkpoint, on the run's own data
    settings (its ``.hydra/config.yaml``) updated with ``data`` (e.g. ``{"density": {"beams":
    16}}``); the model-defining settings come from the checkpoint (read as data:
    :func:`mtlfw.checkpoint.read_checkpoint`)."""
    from mtlfw.apps.common import (
        MODEL_DATA_KEYS,
        build_datamodule,
        load_module,
        run_config_path,
        run_data,
        startup,
    )

    startup(list(plugins))
    ckpt = Path(ckpt)
    settings = run_data(ckpt)
    if settings is None:
        raise FileNotFoundError(f"evaluate {ckpt}: its training run's config {run_config_path(ckpt)} is missing "
                                "(the data to evaluate on)")
    module = load_module(ckpt)
    module.use_exact_metrics(exact)
    settings.update(data or {})
    settings.update({k: v for k, v in module.data_spec.items() if k in MODEL_DATA_KEYS})
    return module, build_datamodule(settings, module.model.label_names())


def evaluate_run(ckpt: str | Path, split: str = "test", data: dict | None = None, precision: str = "fp32",
                 exact: bool = True, plugins=()) -> tuple[dict[str, dict[str, float]], Any]:
    """A training run's checkpoint (:func:`load_run`) evaluated on ``split``: each task's
    metrics, and the model's heads."""
    module, dm = load_run(ckpt, data, exact, plugins)
    return validate(module, dm, split, precision), module.model.heads


def evaluate(cfg: DictConfig) -> dict[str, dict[str, float]]:
    precision = inference_precision(cfg)
    module, dm, ckpt = load_checkpoint(cfg, "evaluate")
    module.use_exact_metrics(bool(cfg.exact))
    split = str(cfg.get("split") or "val")
    print(f"evaluating {ckpt} on {dm.description}, {split} split, voxel size {list(dm.voxel_size)}"
          + (" (the checkpoint's)" if module.data_spec.get("voxel_size") is not None else "") + f", {precision}")
    try:
        results = validate(module, dm, split, precision, cfg.get("accelerator", "auto"))
    except ValueError as e:  # no such split
        raise SystemExit(f"evaluate split={split}: {e}") from None
    tables = build_tables(module.model.heads, results)
    by_set = {n: m for n, m in module.set_task_metrics.items()}  # data=mix: a block of tables per data set
    for n, m in by_set.items():
        tables += [ReportTable(f"{n}: {t.title}", t.header, t.rows) for t in build_tables(module.model.heads, m)]
    print_tables(tables)
    out_dir = Path(cfg.out_dir) if cfg.get("out_dir") else ckpt.parent
    out_dir.mkdir(parents=True, exist_ok=True)
    stem = ckpt.stem if split == "val" else f"{ckpt.stem}.{split}"
    (out_dir / f"{stem}.eval.json").write_text(json.dumps({"checkpoint": str(ckpt), "split": split, "precision": precision,
                                                           "results": results,
                                                           **({"results_by_set": by_set} if by_set else {})}, indent=2))
    (out_dir / f"{stem}.eval.md").write_text(f"# Evaluation of {ckpt} ({split} split)\n\n" + to_markdown(tables))
    print(f"wrote {out_dir / (stem + '.eval.json')} and .md")
    return results


@hydra.main(version_base="1.3", config_path="../conf", config_name="evaluate")
def _main(cfg: DictConfig) -> None:
    evaluate(cfg)


def main() -> None:
    _main()


if __name__ == "__main__":
    main()
