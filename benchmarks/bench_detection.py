"""Detection learning curves: AP_BEV against wall-clock training minutes on this machine.

    python benchmarks/bench_detection.py [--epochs 40] [--runs lidarbev,lidarmtl,pointpillars] [--head od]

Each run trains with ``experiment=detection_cpu`` (``--epochs`` overrides its 40) through the
train command, in a subprocess, one after the other on the same machine: LidarBEV
(``+task=od model=lidarbev``), LidarMTL (the five point-wise tasks with it)
and PointPillars (``+task=od model=pointpillars``); ``--head od_center`` swaps the anchor head
for the centre-heatmap one. Every epoch's validation AP (VEHICLE AP_BEV@0.7 and @0.5 at 0-30 m,
mAP_BEV) is read from the run's CSV log beside its cumulative training seconds
(``time/train_s``, validation excluded). Writes benchmarks/results/detection.json,
detection.md and detection_curve.png.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

RUNS = {
    "lidarbev": ("LidarBEV", ["+task={od}", "model=lidarbev"]),
    "lidarmtl": ("LidarMTL (all six tasks)", ["+task=[fg,ip,da,gc,gh,{od}]"]),
    "pointpillars": ("PointPillars", ["+task={od}", "model=pointpillars"]),
}
KEYS = {"VEHICLE AP_BEV@0.7 0-30m": "val/od/ap_bev/VEHICLE/0-30m", "VEHICLE AP_BEV@0.5 0-30m": "val/od/ap_bev@0.5/VEHICLE/0-30m",
        "PEDESTRIAN AP_BEV@0.5 0-30m": "val/od/ap_bev/PEDESTRIAN/0-30m", "mAP_BEV": "val/od/map_bev",
        "IP RMSE x100": "val/ip/rmse_all"}  # IP only where the run has it (LidarMTL)


def curve(run_dir: Path) -> list[dict]:
    """Per epoch: its cumulative training seconds and validation AP (from the CSV log)."""
    with open(next((run_dir / "logs").glob("version_*/metrics.csv"))) as f:
        rows = list(csv.DictReader(f))
    seconds: dict[int, float] = {}
    points: dict[int, dict] = {}
    for r in rows:
        e = int(float(r["epoch"])) if r.get("epoch") else None
        if e is None:
            continue
        if r.get("time/train_s"):
            seconds[e] = float(r["time/train_s"])
        if r.get("val/od/map_bev"):
            points[e] = {name: float(r[k]) if r.get(k) else float("nan") for name, k in KEYS.items()}
    return [{"epoch": e + 1, "train_minutes": seconds[e] / 60, **points[e]} for e in sorted(points) if e in seconds]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--epochs", type=int, default=40)
    ap.add_argument("--runs", default="lidarbev,lidarmtl,pointpillars")
    ap.add_argument("--head", default="od", help="od (anchor head) or od_center")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results")
    ap.add_argument("--extra", nargs="*", default=[], help="more overrides for every run")
    args = ap.parse_args(argv)
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for key in args.runs.split(","):
            label, overrides = RUNS[key]
            run_dir = Path(tmp) / key
            cmd = [sys.executable, "-m", "mtlfw.train", *(o.format(od=args.head) for o in overrides), "experiment=detection_cpu",
                   f"trainer.max_epochs={args.epochs}", "trainer.enable_progress_bar=false", f"hydra.run.dir={run_dir}",
                   *args.extra]
            print("$", " ".join(cmd[2:]), flush=True)
            t0 = time.perf_counter()
            subprocess.run(cmd, check=True, cwd=REPO, env=dict(os.environ), stdout=subprocess.DEVNULL)
            results[key] = {"label": label, "command": " ".join(cmd[2:]), "wall_s": time.perf_counter() - t0,
                            "curve": curve(run_dir)}
            best = max((p["VEHICLE AP_BEV@0.7 0-30m"] for p in results[key]["curve"]), default=float("nan"))
            print(f"  {label}: {results[key]['wall_s'] / 60:.1f} min, best VEHICLE AP_BEV@0.7 0-30m {best:.3f}", flush=True)
    import torch

    meta = {"torch": torch.__version__, "threads": torch.get_num_threads(), "machine": platform.machine(),
            "epochs": args.epochs, "head": args.head, "time": time.strftime("%Y-%m-%dT%H:%M:%S")}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "detection.json").write_text(json.dumps({"meta": meta, "runs": results}, indent=1))
    lines = ["# Detection: AP_BEV against training minutes (`experiment=detection_cpu`)", "", json.dumps(meta), "",
             "| model | command | training min | best epoch | " + " | ".join(KEYS) + " |",
             "|---|---|---|---|" + "---|" * len(KEYS)]
    for r in results.values():
        if not r["curve"]:
            continue
        b = max(r["curve"], key=lambda p: p["mAP_BEV"])
        lines.append(f"| {r['label']} | `{r['command']}` | {r['curve'][-1]['train_minutes']:.1f} | {b['epoch']} | "
                     + " | ".join("-" if b[k] != b[k] else f"{b[k]:.3f}" for k in KEYS) + " |")
    (args.out / "detection.md").write_text("\n".join(lines) + "\n")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for ax, key in zip(axes, ("VEHICLE AP_BEV@0.7 0-30m", "VEHICLE AP_BEV@0.5 0-30m")):
        for r in results.values():
            ax.plot([p["train_minutes"] for p in r["curve"]], [p[key] for p in r["curve"]], marker="o", ms=3, label=r["label"])
        ax.set_xlabel("training wall-clock (min, 2 CPU cores)")
        ax.set_ylabel(f"{key} (R40)")
        ax.set_ylim(0, 1)
        ax.grid(alpha=0.3)
        ax.legend()
    fig.suptitle(f"Detection on the synthetic world, {args.head} head, experiment=detection_cpu")
    fig.tight_layout()
    fig.savefig(args.out / "detection_curve.png", dpi=110)
    print((args.out / "detection.md").read_text())


if __name__ == "__main__":
    main()
