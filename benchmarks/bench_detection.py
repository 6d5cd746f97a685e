"""Detection learning curves: AP_BEV against wall-clock training minutes on this machine.

    python benchmarks/bench_detection.py [--epochs 25] [--runs lidarbev,lidarmtl,pointpillars] [--head od] [--parallel 2]

Each run trains with ``experiment=detection_cpu`` (``experiment=lidarmtl_cpu`` for ``+task=all``) (``--epochs`` overrides its 25) through the
train command, in a subprocess, on the same machine: LidarBEV (``+task=od model=lidarbev``),
LidarMTL (``+task=lidarmtl``, the paper's composition, or with ``--head od_center``
``+task=all``, the main command's) and PointPillars (``+task=od model=pointpillars``);
``--head od_center`` swaps the anchor head for the centre-heatmap one. ``--parallel N`` runs
N at a time, each on cores / N threads (on 2 cores two one-thread runs each train about as
fast as one run on both); ``--reuse lidarmtl=DIR`` charts a finished training's output directory
instead of training that run. Every epoch's validation AP (VEHICLE AP_BEV@0.7 and @0.5 at 0-30 m,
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
    "lidarmtl": ("LidarMTL (all six tasks)", ["+task={mtl}"]),
    "pointpillars": ("PointPillars", ["+task={od}", "model=pointpillars"]),
}
#: the joint network's composition for each detection head
MTL = {"od": "lidarmtl", "od_center": "all"}
KEYS = {"VEHICLE AP_BEV@0.7 0-30m": "val/od/ap_bev/VEHICLE/0-30m", "VEHICLE AP_BEV@0.5 0-30m": "val/od/ap_bev@0.5/VEHICLE/0-30m",
        "PEDESTRIAN AP_BEV@0.5 0-30m": "val/od/ap_bev/PEDESTRIAN/0-30m", "mAP_BEV": "val/od/map_bev",
        "VEHICLE matches facing the right way": "val/od/heading_acc/VEHICLE",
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
    ap.add_argument("--epochs", type=int, default=25)
    ap.add_argument("--runs", default="lidarbev,lidarmtl,pointpillars")
    ap.add_argument("--head", default="od", help="od (anchor head) or od_center")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results")
    ap.add_argument("--extra", nargs="*", default=[], help="more overrides for every run")
    ap.add_argument("--parallel", type=int, default=1, help="runs at a time (each on cores / N threads)")
    ap.add_argument("--reuse", nargs="*", default=[], metavar="RUN=DIR",
                    help="take a run from a finished training's output directory instead of training it")
    args = ap.parse_args(argv)
    if args.head not in MTL:
        raise SystemExit(f"bench_detection: --head must be one of {sorted(MTL)}, got {args.head!r}")
    keys = args.runs.split(",")
    unknown = [k for k in keys if k not in RUNS]
    if unknown:
        raise SystemExit(f"bench_detection: unknown run(s) {unknown}; expected some of {sorted(RUNS)}")
    threads = max((os.cpu_count() or 1) // max(args.parallel, 1), 1)
    env = dict(os.environ, **({"OMP_NUM_THREADS": str(threads)} if args.parallel > 1 else {}))
    results = {}
    for item in args.reuse:
        key, _, path = item.partition("=")
        run_dir = Path(path)
        if key not in RUNS or not (run_dir / "metrics.json").is_file():
            raise SystemExit(f"bench_detection: --reuse {item!r}: expected RUN=DIR with RUN one of {sorted(RUNS)} and "
                             f"DIR a finished training's output directory (with metrics.json)")
        done = json.loads((run_dir / "metrics.json").read_text())
        results[key] = {"label": RUNS[key][0], "command": "mtlfw.train " + " ".join(done.get("overrides", [])),
                        "wall_s": float(done.get("fit_seconds", float("nan"))), "curve": curve(run_dir), "reused": str(run_dir)}
    with tempfile.TemporaryDirectory() as tmp:
        pending = [k for k in keys if k not in results]
        running: dict[str, tuple] = {}
        while pending or running:
            while pending and len(running) < max(args.parallel, 1):
                key = pending.pop(0)
                label, overrides = RUNS[key]
                run_dir = Path(tmp) / key
                ovs = [o.format(od=args.head, mtl=MTL[args.head]) for o in overrides]
                # all six tasks on the CPU detection schedule is its own experiment (finer centre maps, IP at 10)
                ovs = ["experiment=lidarmtl_cpu"] if ovs == ["+task=all"] else [*ovs, "experiment=detection_cpu"]
                cmd = [sys.executable, "-m", "mtlfw.train", *ovs, f"trainer.max_epochs={args.epochs}", "trainer.enable_progress_bar=false",
                       f"hydra.run.dir={run_dir}", *args.extra]
                print("$", " ".join(cmd[2:]), flush=True)
                running[key] = (subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.DEVNULL), time.perf_counter(), cmd, run_dir)
            time.sleep(1.0)
            for key, (proc, t0, cmd, run_dir) in list(running.items()):
                if proc.poll() is None:
                    continue
                del running[key]
                if proc.returncode != 0:
                    for other in running.values():
                        other[0].kill()
                    raise SystemExit(f"bench_detection: {' '.join(cmd[2:])} failed (exit {proc.returncode})")
                label = RUNS[key][0]
                results[key] = {"label": label, "command": " ".join(cmd[2:]), "wall_s": time.perf_counter() - t0,
                                "curve": curve(run_dir)}
                best = max((p["VEHICLE AP_BEV@0.7 0-30m"] for p in results[key]["curve"]), default=float("nan"))
                print(f"  {label}: {results[key]['wall_s'] / 60:.1f} min, best VEHICLE AP_BEV@0.7 0-30m {best:.3f}", flush=True)
    results = {k: results[k] for k in keys if k in results}
    import torch

    from mtlfw.ops import native
    from mtlfw.resolvers import cpu_precision

    # the precision the runs trained in: trainer.precision is ${cpu_precision:}
    meta = {"torch": torch.__version__, "threads": threads if args.parallel > 1 else torch.get_num_threads(),
            "parallel": args.parallel, "machine": platform.machine(), "amx_bf16_kernels": native.amx_available(),
            "precision": cpu_precision(), "epochs": args.epochs, "head": args.head,
            "time": time.strftime("%Y-%m-%dT%H:%M:%S")}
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
        ax.set_xlabel(f"training wall-clock (min; {meta['threads']} thread(s) per run, {args.parallel} at a time)")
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
