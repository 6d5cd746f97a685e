"""Balancer benchmark: the training step of ``+task=all`` with each balancer against ``fixed``.

    python benchmarks/bench_balancers.py                 # every registered balancer, 8 timed steps
    python benchmarks/bench_balancers.py --balancers fixed upgrad pcgrad --steps 12

Each balancer trains the default run's network (``python -m mtlfw.train +task=all``, the CPU
model, its precision: ``trainer.precision`` as configured, bf16-mixed where the bf16 sparse
kernels run) through Lightning on the same synthetic frames in the same order, from the same
initial weights; a step is timed from ``on_train_batch_start`` to ``on_train_batch_end``
(forward, the balancer's work, backward, clipping, the Adam step). Reported: the median of the
steps after ``--warmup`` untimed ones, and its ratio to ``fixed``. ``fixed`` runs first and last
(the ratio is against the mean of the two; their difference is the drift of the machine over the
run). Gradient-aggregating balancers run at ``level=features`` (their default) and, with
``--parameters``, at ``level=parameters`` too.

Writes benchmarks/results/balancers.json and balancers.md and prints the markdown table.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import tempfile
import time
from pathlib import Path

import lightning as L
import torch

from mtlfw.timing import host_info

REPO = Path(__file__).resolve().parents[1]


class StepTimer(L.Callback):
    def __init__(self) -> None:
        self.times: list[float] = []
        self._t0 = 0.0

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        self._t0 = time.perf_counter()

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        self.times.append(time.perf_counter() - self._t0)


def run(balancer: list[str], steps: int, warmup: int, cache_dir: str, frames: int) -> dict:
    from hydra import compose, initialize_config_module

    from mtlfw.apps.train import build_module
    from mtlfw.registry.builtins import register_builtin

    register_builtin()
    with initialize_config_module("mtlfw.conf", version_base="1.3"):
        cfg = compose("train", overrides=["+task=all", *balancer, f"data.train_frames={frames}", "data.val_frames=1",
                                          f"data.cache_dir={cache_dir}", "data.num_workers=0"])
    L.seed_everything(0, workers=True, verbose=False)
    module, dm = build_module(cfg)
    timer = StepTimer()
    trainer = L.Trainer(accelerator="cpu", devices=1, max_steps=warmup + steps, limit_val_batches=0, logger=False,
                        enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
                        precision=cfg.trainer.precision, gradient_clip_val=cfg.trainer.gradient_clip_val,
                        num_sanity_val_steps=0, callbacks=[timer])
    trainer.fit(module, datamodule=dm)
    timed = timer.times[warmup:]
    return {"balancer": " ".join(balancer) or "fixed", "kind": module.balancer.kind,
            "level": getattr(module.balancer, "level", None), "step_ms": 1e3 * statistics.median(timed),
            "steps_ms": [1e3 * t for t in timed], "precision": str(cfg.trainer.precision),
            "final_weights": module.balancer.weights()}


def table(rows: list[dict], base: float) -> str:
    lines = ["| balancer | kind | level | step (median) | vs fixed |", "|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['balancer'].replace('balancer.', '').replace('balancer=', '')} | {r['kind']} | {r['level'] or '-'} | {r['step_ms']:.0f} ms | {r['step_ms'] / base:.2f}x |")
    return "\n".join(lines)


def main(argv=None):
    from mtlfw.registry import BALANCERS
    from mtlfw.registry.builtins import register_builtin

    register_builtin()
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--balancers", nargs="*", default=None, help="names (default: every registered one)")
    ap.add_argument("--steps", type=int, default=8, help="timed training steps per balancer")
    ap.add_argument("--warmup", type=int, default=2, help="untimed steps first (kernel maps, solvers)")
    ap.add_argument("--frames", type=int, default=8, help="synthetic training frames (the steps cycle over them)")
    ap.add_argument("--parameters", action="store_true", help="gradient balancers also at level=parameters")
    ap.add_argument("--cache-dir", default=None)
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results")
    args = ap.parse_args(argv)
    names = [n for n in (args.balancers or BALANCERS.names()) if n != "fixed"]
    runs = [["balancer=fixed"]]
    for n in names:
        runs.append([f"balancer={n}"])
        if args.parameters and getattr(BALANCERS.get(n), "kind", "loss") == "gradient":
            runs.append([f"balancer={n}", "balancer.level=parameters"])
    runs.append(["balancer=fixed"])
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for ov in runs:
            rows.append(run(ov, args.steps, args.warmup, args.cache_dir or tmp, args.frames))
            print(f"done: {' '.join(ov)}: {rows[-1]['step_ms']:.0f} ms", flush=True)
    fixed = [r["step_ms"] for r in rows if r["balancer"] == "balancer=fixed"]
    base = sum(fixed) / len(fixed)
    for r in rows:
        r["ratio_to_fixed"] = r["step_ms"] / base
    meta = {"torch": torch.__version__, "machine": platform.machine(), **host_info(), "steps": args.steps,
            "warmup": args.warmup, "frames": args.frames, "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
            "fixed_ms": fixed, "precision": rows[0]["precision"]}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "balancers.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
    md = table(rows, base)
    (args.out / "balancers.md").write_text(
        "# Balancers: the +task=all training step against fixed weights\n\n"
        f"{json.dumps(meta)}\n\nFixed ran first and last ({', '.join(f'{t:.0f}' for t in fixed)} ms): the ratios are "
        f"against their mean. Precision {meta['precision']}.\n\n{md}\n")
    print(md)


if __name__ == "__main__":
    main()
