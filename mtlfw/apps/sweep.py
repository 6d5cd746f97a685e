"""Hydra callbacks: a summary table of every run of a sweep."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig


def summary_columns(records: list[dict]) -> list[str]:
    """``val/score``, then each task's headline metrics (as its head leads with them), in
    first-seen order."""
    cols: list[str] = []
    for rec in records:
        for task_cols in rec.get("headline", {}).values():
            cols += [k for k in task_cols if k not in cols]
    return ["val/score", *cols]


class SweepSummary(Callback):
    """After a multirun, collect each job's ``metrics.json`` into ``summary.json`` (every
    metric) and ``summary.md`` (one row per run: its overrides, ``val/score`` and each task's
    headline metrics) in the sweep directory."""

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        sweep_dir = Path(config.hydra.sweep.dir)
        rows, recs = [], []
        for mfile in sorted(sweep_dir.glob("*/metrics.json"), key=lambda p: int(p.parent.name) if p.parent.name.isdigit() else 0):
            rec = json.loads(mfile.read_text())
            recs.append(rec)
            rows.append({"run": mfile.parent.name, "overrides": rec.get("overrides", []), **rec.get("metrics", {})})
        if not rows:
            return
        (sweep_dir / "summary.json").write_text(json.dumps(rows, indent=2))
        keys = [k for k in summary_columns(recs) if any(k in r for r in rows)]
        lines = ["| run | overrides | " + " | ".join(keys) + " |", "|" + "---|" * (len(keys) + 2)]
        for r in rows:
            vals = [f"{r[k]:.4f}" if isinstance(r.get(k), float) else str(r.get(k, "")) for k in keys]
            lines.append(f"| {r['run']} | {' '.join(r['overrides'])} | " + " | ".join(vals) + " |")
        (sweep_dir / "summary.md").write_text("\n".join(lines) + "\n\nEvery metric of every run: summary.json\n")
        print(f"sweep summary: {sweep_dir / 'summary.md'}")
