"""Model benchmark: parameters, inference and training-step time of every detection model.

    python benchmarks/bench_models.py            # all models, 5 repetitions
    python benchmarks/bench_models.py --reps 3

Each model is composed from the Hydra configs exactly as ``python -m mtlfw.train`` would build
it and run on the first held-out synthetic frame (64 beams, front view, batch 1) voxelized at
the model's voxel size. Inference = eval-mode forward + decoding (NMS included); training step
= forward, losses, backward and an Adam step. Times are medians after one warm-up run.
Writes benchmarks/results/models.json and models.md and prints the markdown table.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_ops import median_time  # the sibling script's timer

PAPER = ["od_head=paper", "data.voxel_size=[0.1,0.1,0.1]"]
MODELS = {
    "LidarMTL (UNet3D + BEV head + 5 point heads), paper head, 0.1 m": ["+task=lidarmtl", *PAPER],
    "LidarBEV (encoder + BEV head), paper head, 0.1 m": ["+task=od", "model=lidarbev", *PAPER],
    "PointPillars, 0.2 m pillars": ["+task=od", "model=pointpillars"],
    "UNet3D-OD (anchor-free), 0.1 m": ["+task=od_voxel", "data.voxel_size=[0.1,0.1,0.1]"],
    "LidarMTL, CPU preset (small head, 0.2 m)": ["+task=lidarmtl"],
    "LidarBEV, CPU preset (small head, 0.2 m)": ["+task=od", "model=lidarbev"],
}


def warm_median_time(fn, reps: int) -> float:
    fn()  # warm-up: kernel maps, native compilation, allocator
    return median_time(fn, reps)


def bench(name: str, overrides: list[str], reps: int, cache_dir: str) -> dict:
    from hydra import compose, initialize_config_module
    from omegaconf import OmegaConf

    from mtlfw.model import MultiTaskModel
    from mtlfw.train import build_datamodule, register_builtin

    register_builtin()
    with initialize_config_module("mtlfw.conf", version_base="1.3"):
        cfg = compose("train", overrides=[*overrides, "data.train_frames=1", "data.val_frames=1", "data.batch_size=1",
                                          f"data.cache_dir={cache_dir}"])
    dm = build_datamodule(cfg)
    dm.setup("validate")
    batch = next(iter(dm.val_dataloader()))
    torch.manual_seed(0)
    model = MultiTaskModel(OmegaConf.to_container(cfg.model.backbone, resolve=True), OmegaConf.to_container(cfg.heads, resolve=True))
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)

    def infer():
        model.eval()
        with torch.no_grad():
            model.predict(batch)

    def train_step():
        model.train()
        loss = sum(model.losses(model(batch), batch).values())
        opt.zero_grad()
        loss.backward()
        opt.step()

    return {
        "model": name, "overrides": overrides, "parameters": sum(p.numel() for p in model.parameters() if p.requires_grad),
        "voxels": int(batch.voxels.features.shape[0]), "points": int(batch.points.shape[0]),
        "inference_ms": 1e3 * warm_median_time(infer, reps), "train_step_ms": 1e3 * warm_median_time(train_step, reps),
    }


def table(rows: list[dict]) -> str:
    lines = ["| model | parameters | voxels | inference | training step |", "|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['model']} | {r['parameters']:,} | {r['voxels']:,} | {r['inference_ms']:.0f} ms | "
                     f"{r['train_step_ms']:.0f} ms |")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--cache-dir", default=None, help="synthetic frame cache (default: a temporary folder)")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        rows = []
        for name, ov in MODELS.items():
            rows.append(bench(name, ov, args.reps, args.cache_dir or tmp))
            print(f"done: {name}", flush=True)
    meta = {"torch": torch.__version__, "threads": torch.get_num_threads(), "machine": platform.machine(),
            "reps": args.reps, "time": time.strftime("%Y-%m-%dT%H:%M:%S")}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "models.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
    md = table(rows)
    (args.out / "models.md").write_text(f"# Detection models: parameters and CPU speed\n\n{json.dumps(meta)}\n\n{md}\n")
    print(md)


if __name__ == "__main__":
    main()
