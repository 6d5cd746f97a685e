"""Sweeps: a summary of every job of a multirun, failed ones included."""

from __future__ import annotations

import json
import traceback
import uuid
from pathlib import Path
from typing import Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig

SWEEP_FILE = ".mtlfw_sweep.json"


def _hydra():
    from hydra.core.hydra_config import HydraConfig

    try:
        return HydraConfig.get()
    except ValueError:  # not under Hydra
        return None


def in_multirun() -> bool:
    hc = _hydra()
    return hc is not None and str(hc.mode) in ("RunMode.MULTIRUN", "MULTIRUN")


def sweep_id() -> str | None:
    """The id of the multirun this job belongs to (written by :class:`SweepSummary` at its start)."""
    hc = _hydra()
    if hc is None or not in_multirun():
        return None
    f = Path(hc.sweep.dir) / SWEEP_FILE
    try:
        return json.loads(f.read_text())["id"]
    except (OSError, ValueError, KeyError):
        return None


def record_failure(out: Path, error: BaseException) -> None:
    """A failed job's ``metrics.json``: its overrides and the error's last line (the traceback is in its log)."""
    from mtlfw.apps.common import hydra_overrides

    out.mkdir(parents=True, exist_ok=True)
    line = f"{type(error).__name__}: {error}".strip().splitlines()
    (out / "metrics.json").write_text(json.dumps({
        "status": "failed", "error": line[0].replace("|", "/") if line else type(error).__name__, "overrides": hydra_overrides(),
        "sweep_id": sweep_id(), "traceback": traceback.format_exception(error)[-3:], "metrics": {}}, indent=2))


def summary_columns(records: list[dict]) -> list[str]:
    """``val/score``, then each task's headline metrics (as its head leads with them), in
    first-seen order."""
    cols: list[str] = []
    for rec in records:
        for task_cols in rec.get("headline", {}).values():
            cols += [k for k in task_cols if k not in cols]
    return ["val/score", *cols]


def _job_number(p: Path) -> int:
    return int(p.parent.name) if p.parent.name.isdigit() else 0


class SweepSummary(Callback):
    """After a multirun, collect the ``metrics.json`` of each job of *this* sweep (a reused sweep
    folder's older jobs are left out) into ``summary.json`` (every metric) and ``summary.md``
    (one row per job: its status, overrides, ``val/score`` and each task's headline metrics;
    a failed job with its error line). Failed jobs make the sweep exit non-zero, saying how
    many failed, after the summary is written."""

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        sweep_dir = Path(config.hydra.sweep.dir)
        sweep_dir.mkdir(parents=True, exist_ok=True)
        (sweep_dir / SWEEP_FILE).write_text(json.dumps({"id": uuid.uuid4().hex}))

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        sweep_dir = Path(config.hydra.sweep.dir)
        try:
            this = json.loads((sweep_dir / SWEEP_FILE).read_text())["id"]
        except (OSError, ValueError, KeyError):
            this = None
        rows, recs = [], []
        for mfile in sorted(sweep_dir.glob("*/metrics.json"), key=_job_number):
            try:
                rec = json.loads(mfile.read_text())
            except ValueError:
                continue
            if this is not None and rec.get("sweep_id") != this:
                continue  # a job of an earlier sweep in the same folder
            recs.append(rec)
            rows.append({"run": mfile.parent.name, "status": rec.get("status", "ok"), "overrides": rec.get("overrides", []),
                         **({"error": rec["error"]} if "error" in rec else {}), **rec.get("metrics", {})})
        if not rows:
            return
        (sweep_dir / "summary.json").write_text(json.dumps(rows, indent=2))
        keys = [k for k in summary_columns(recs) if any(k in r for r in rows)]
        lines = ["| " + " | ".join(["run", "status", "overrides", *keys, "error"]) + " |", "|" + "---|" * (len(keys) + 4)]
        for r in rows:
            vals = [f"{r[k]:.4f}" if isinstance(r.get(k), float) else str(r.get(k, "")) for k in keys]
            lines.append("| " + " | ".join([r["run"], r["status"], " ".join(r["overrides"]), *vals, r.get("error", "")]) + " |")
        failed = [r for r in rows if r["status"] != "ok"]
        lines.append(f"\n{len(rows) - len(failed)} of {len(rows)} jobs finished"
                     + (f"; {len(failed)} failed: " + ", ".join(r["run"] for r in failed) if failed else "")
                     + ". Every metric of every job: summary.json")
        (sweep_dir / "summary.md").write_text("\n".join(lines) + "\n")
        print(f"sweep summary: {sweep_dir / 'summary.md'}")
        if failed:
            raise SystemExit(f"sweep: {len(failed)} of {len(rows)} jobs failed ({', '.join(r['run'] for r in failed)}); "
                             f"see {sweep_dir / 'summary.md'}")
