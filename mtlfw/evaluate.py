"""Evaluate a checkpoint the way the LidarMTL paper reports it:

    python -m mtlfw.evaluate ckpt=outputs/2026-01-01/12-00-00/checkpoints/best.ckpt

Prints the tables (detection by class and range with mAP, when the model has a detection
head; FG/DA/GC; GH over all and foreground points with the ground-plane baseline; IP) and
writes the same numbers as ``<ckpt>.eval.json`` and ``<ckpt>.eval.md`` next to the checkpoint.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

import mtlfw.resolvers  # noqa: F401  (registers ${grid_shape:...})
from mtlfw.metrics import RANGE_BINS
from mtlfw.metrics.point import bin_name

BINS = ["all"] + [bin_name(*b) for b in RANGE_BINS]


def _f(v: float, scale: float = 1.0, digits: int = 2) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v * scale:.{digits}f}"


def build_tables(results: dict[str, dict[str, float]]) -> list[tuple[str, list[str], list[list[str]]]]:
    """(title, header, rows) for each table, from per-task metric dicts."""
    tables = []
    for t, m in results.items():
        if any(k.startswith("map_") for k in m):
            classes = sorted({k.split("/")[1] for k in m if k.startswith("ap_bev/")})
            rbins = [bin_name(*b) for b in RANGE_BINS]
            rows = []
            for mode in ("bev", "3d"):
                for c in classes:
                    rows.append([f"AP_{mode.upper()} {c}", *(_f(m.get(f"ap_{mode}/{c}/{b}"), 100) for b in rbins)])
                rows.append([f"mAP_{mode.upper()}", _f(m.get(f"map_{mode}"), 100), "", ""])
            tables.append((f"Object detection ({t}), AP %, R40", ["", *rbins], rows))
    seg = [(t, m) for t, m in results.items() if "iou" in m]
    if seg:
        tables.append(("Segmentation (per point), %", ["task", "AP", "IoU", "Acc"],
                       [[t.upper(), _f(m["ap"], 100), _f(m["iou"], 100), _f(m["acc"], 100)] for t, m in seg]))
    if "gh" in results:
        m = results["gh"]
        rows = []
        for label, prefix in (("GH, all points", ""), ("GH, FG points", "fg_"), ("plane baseline, all points", "plane_"),
                              ("plane baseline, FG points", "plane_fg_")):
            rows.append([label, *(f"{_f(m.get(f'{prefix}rmse_{b}'))} / {_f(m.get(f'{prefix}mae_{b}'))}" for b in BINS)])
        tables.append(("Ground height, RMSE / MAE in cm", ["", *BINS], rows))
    if "ip" in results:
        m = results["ip"]
        tables.append(("Intra-object part location (FG points), x100", ["", *BINS],
                       [["RMSE", *(_f(m.get(f"rmse_{b}")) for b in BINS)], ["MAE", *(_f(m.get(f"mae_{b}")) for b in BINS)]]))
    return tables


def to_markdown(tables) -> str:
    out = []
    for title, header, rows in tables:
        out.append(f"### {title}\n")
        out.append("| " + " | ".join(header) + " |")
        out.append("|" + "---|" * len(header))
        out.extend("| " + " | ".join(r) + " |" for r in rows)
        out.append("")
    return "\n".join(out)


def print_tables(tables) -> None:
    try:
        from rich.console import Console
        from rich.table import Table
    except ModuleNotFoundError:  # pragma: no cover
        print(to_markdown(tables))
        return
    console = Console()
    for title, header, rows in tables:
        tab = Table(title=title)
        for h in header:
            tab.add_column(h, justify="right" if h else "left")
        for r in rows:
            tab.add_row(*r)
        console.print(tab)


def _data_config(cfg: DictConfig, ckpt: Path) -> dict[str, Any]:
    """The evaluation data config: the CLI's when data was overridden, else the training run's."""
    overridden = False
    try:
        from hydra.core.hydra_config import HydraConfig

        overridden = any(o.split("=")[0].lstrip("+~").startswith("data") for o in HydraConfig.get().overrides.task)
    except ValueError:
        pass
    run_cfg = ckpt.parent.parent / ".hydra" / "config.yaml"
    if not overridden and run_cfg.exists():
        return OmegaConf.to_container(OmegaConf.load(run_cfg).data, resolve=True)  # type: ignore[return-value]
    return OmegaConf.to_container(cfg.data, resolve=True)  # type: ignore[return-value]


def load_checkpoint(cfg: DictConfig, command: str):
    """(module in eval mode, its data module, checkpoint path) for ``cfg.ckpt``, with plugins loaded."""
    from mtlfw.lit import MultiTaskLitModule
    from mtlfw.registry import DATASETS, load_plugins
    from mtlfw.train import register_builtin

    register_builtin()
    load_plugins(cfg.get("plugins") or [])
    ckpt = Path(cfg.ckpt)
    if not ckpt.is_file():
        raise SystemExit(f"{command}: checkpoint {ckpt} not found")
    module = MultiTaskLitModule.load_from_checkpoint(str(ckpt), map_location="cpu").eval()
    return module, DATASETS.build(_data_config(cfg, ckpt)), ckpt


def evaluate(cfg: DictConfig) -> dict[str, dict[str, float]]:
    module, dm, ckpt = load_checkpoint(cfg, "evaluate")
    heads = module.model.heads
    metrics = {t: h.metrics(exact=bool(cfg.exact)) for t, h in heads.items()}
    with torch.no_grad():
        for batch in dm.val_dataloader():
            if batch.voxels.features.shape[0] == 0:
                continue
            outputs = module.model(batch)
            for t, out in outputs.items():
                if heads[t].has_labels(batch):
                    heads[t].update_metrics(metrics[t], out, batch)
    results = {}
    for t, m in metrics.items():
        try:
            results[t] = {k: float(v) for k, v in m.compute().items()}
        except (RuntimeError, ValueError):
            results[t] = {}
    tables = build_tables(results)
    if not any(t.startswith("Object detection") for t, _, _ in tables):
        tables.insert(0, ("Object detection", ["note"], [["no detection head (od) in this checkpoint"]]))
    print_tables(tables)
    out_dir = Path(cfg.out_dir) if cfg.get("out_dir") else ckpt.parent
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / f"{ckpt.stem}.eval.json").write_text(json.dumps({"checkpoint": str(ckpt), "results": results}, indent=2))
    (out_dir / f"{ckpt.stem}.eval.md").write_text(f"# Evaluation of {ckpt}\n\n" + to_markdown(tables))
    print(f"wrote {out_dir / (ckpt.stem + '.eval.json')} and .md")
    return results


@hydra.main(version_base="1.3", config_path="conf", config_name="evaluate")
def main(cfg: DictConfig) -> None:
    evaluate(cfg)


if __name__ == "__main__":
    main()
