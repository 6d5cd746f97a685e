"""Hydra callbacks: a summary table of every run of a sweep."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig


class SweepSummary(Callback):
    """After a multirun, collect each job's ``metrics.json`` into ``summary.json`` and
    ``summary.md`` in the sweep directory: one row per run with its overrides and metrics."""

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        sweep_dir = Path(config.hydra.sweep.dir)
        rows = []
        for mfile in sorted(sweep_dir.glob("*/metrics.json"), key=lambda p: int(p.parent.name) if p.parent.name.isdigit() else 0):
            rec = json.loads(mfile.read_text())
            rows.append({"run": mfile.parent.name, "overrides": rec.get("overrides", []), **rec.get("metrics", {})})
        if not rows:
            return
        (sweep_dir / "summary.json").write_text(json.dumps(rows, indent=2))
        keys = sorted({k for r in rows for k in r if k not in ("run", "overrides")})
        lines = ["| run | overrides | " + " | ".join(keys) + " |", "|" + "---|" * (len(keys) + 2)]
        for r in rows:
            vals = [f"{r[k]:.4f}" if isinstance(r.get(k), float) else str(r.get(k, "")) for k in keys]
            lines.append(f"| {r['run']} | {' '.join(r['overrides'])} | " + " | ".join(vals) + " |")
        (sweep_dir / "summary.md").write_text("\n".join(lines) + "\n")
        print(f"sweep summary: {sweep_dir / 'summary.md'}")
