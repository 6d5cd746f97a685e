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

import hydra
from omegaconf import DictConfig

from mtlfw.apps.common import PRECISIONS, inference_precision, load_checkpoint, run_hydra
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


def evaluate(cfg: DictConfig) -> dict[str, dict[str, float]]:
    import lightning as L

    precision = inference_precision(cfg)
    module, dm, ckpt = load_checkpoint(cfg, "evaluate")
    module.use_exact_metrics(bool(cfg.exact))
    print(f"evaluating {ckpt} on {dm.description}, voxel size {list(dm.voxel_size)}"
          + (" (the checkpoint's)" if module.data_spec.get("voxel_size") is not None else "") + f", {precision}")
    trainer = L.Trainer(accelerator=cfg.get("accelerator", "auto"), devices=1, logger=False, enable_checkpointing=False,
                        enable_progress_bar=False, enable_model_summary=False, inference_mode=False,
                        precision=PRECISIONS[precision])
    trainer.validate(module, datamodule=dm, verbose=False)
    results = {t: dict(module.task_metrics.get(t, {})) for t in module.model.heads}
    tables = build_tables(module.model.heads, results)
    print_tables(tables)
    out_dir = Path(cfg.out_dir) if cfg.get("out_dir") else ckpt.parent
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / f"{ckpt.stem}.eval.json").write_text(json.dumps({"checkpoint": str(ckpt), "precision": precision, "results": results}, indent=2))
    (out_dir / f"{ckpt.stem}.eval.md").write_text(f"# Evaluation of {ckpt}\n\n" + to_markdown(tables))
    print(f"wrote {out_dir / (ckpt.stem + '.eval.json')} and .md")
    return results


@hydra.main(version_base="1.3", config_path="../conf", config_name="evaluate")
def _main(cfg: DictConfig) -> None:
    evaluate(cfg)


def main() -> None:
    run_hydra(_main)


if __name__ == "__main__":
    main()
