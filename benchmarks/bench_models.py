"""Model benchmark: parameters, GFLOP, and fp32 vs bf16 inference and training-step time.

    python benchmarks/bench_models.py            # all models, 5 repetitions
    python benchmarks/bench_models.py --reps 3 --models LidarMTL

Each model is composed from the Hydra configs exactly as ``python -m mtlfw.train`` would build
it and run on the first held-out synthetic frame (64 beams, front view, batch 1) voxelized at
the model's voxel size. Inference = eval-mode forward + decoding (NMS included); training step
= forward, losses, backward and an Adam step; bf16 = the same under ``torch.autocast`` with
bfloat16 (what ``trainer.precision=bf16-mixed`` and ``precision=bf16`` run). Times are
medians of interleaved repetitions (fp32, bf16, fp32, ...) after one warm-up run, so machine
noise hits both alike; each repetition builds every kernel map, as a new frame does.

GFLOP per frame counts the useful multiply-adds (x2) of every layer: sparse convolutions by
their valid (output, input) pairs, dense convolutions and linear layers by their shapes,
per stage (the backbone, each head). The achieved GFLOP/s of each stage (its FLOPs over its
own inference time) stands beside the matmul peak measured in the same run (4096^3, fp32
and bf16), so the distance to the machine's limit is on the page.

Writes benchmarks/results/models.json and models.md and prints the markdown tables.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import tempfile
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
from mtlfw import ops
from mtlfw.timing import host_info, interleaved, median_time

PAPER = ["od_head=paper", "data.voxel_size=[0.1,0.1,0.1]"]
MODELS = {
    "LidarMTL (UNet3D + BEV head + 5 point heads), paper head, 0.1 m": ["+task=lidarmtl", *PAPER],
    "LidarBEV (encoder + BEV head), paper head, 0.1 m": ["+task=od", "model=lidarbev", *PAPER],
    "PointPillars, 0.2 m pillars": ["+task=od", "model=pointpillars"],
    "UNet3D-OD (anchor-free), 0.1 m": ["+task=od_voxel", "data.voxel_size=[0.1,0.1,0.1]"],
    "LidarMTL, CPU preset (small head, 0.2 m)": ["+task=lidarmtl"],
    "LidarBEV, CPU preset (small head, 0.2 m)": ["+task=od", "model=lidarbev"],
}


def new_frame(batch) -> None:
    """Forget the kernel maps the last call left on ``batch``'s voxels, so each repetition builds
    all of them, as a new frame does (the first one would otherwise stay cached on the batch)."""
    cache = getattr(getattr(batch, "voxels", None), "indice_dict", None)
    if cache is not None:
        cache.clear()


def warm_median_time(fn, reps: int) -> float:
    fn()  # warm-up: kernel maps, native compilation, allocator
    return median_time(fn, reps)


def matmul_peak(reps: int = 5) -> dict:
    """GFLOP/s of a 4096^3 matmul in fp32 and bf16 on this machine, now."""
    out = {}
    for name, dt in (("fp32", torch.float32), ("bf16", torch.bfloat16)):
        a, b = torch.randn(4096, 4096, dtype=dt), torch.randn(4096, 4096, dtype=dt)
        t = warm_median_time(lambda a=a, b=b: torch.mm(a, b), reps)
        out[name] = 2 * 4096**3 / t / 1e9
    return out


def _stage(name: str) -> str:
    parts = name.split(".")
    return "backbone" if parts[0] == "backbone" else f"head {parts[1]}" if parts[0] == "heads" and len(parts) > 1 else parts[0]


def count_gflop(model, batch) -> dict[str, float]:
    """Useful GFLOP of one eval forward, per stage: sparse convolutions count 2 * C_in * C_out per
    valid (output, input) pair of their kernel map; Conv2d / ConvTranspose2d / Linear by shape."""
    import mtlfw.ops.conv as conv_mod
    from mtlfw import ops

    flops: dict[str, float] = {}
    current = [None]
    hooks = []

    def pre(name):
        def hook(mod, args):
            current[0] = name
        return hook

    def dense(name):
        def hook(mod, args, out):
            st = _stage(name)
            if isinstance(mod, torch.nn.Conv2d):
                f = 2 * out.numel() * mod.in_channels // mod.groups * mod.kernel_size[0] * mod.kernel_size[1]
            elif isinstance(mod, torch.nn.ConvTranspose2d):
                f = 2 * args[0].numel() * mod.out_channels // mod.groups * mod.kernel_size[0] * mod.kernel_size[1]
            else:  # Linear
                f = 2 * out.numel() * mod.in_features
            flops[st] = flops.get(st, 0.0) + f / 1e9
        return hook

    for name, mod in model.named_modules():
        if isinstance(mod, (ops.SubMConv3d, ops.SparseConv3d, ops.SparseInverseConv3d)):
            hooks.append(mod.register_forward_pre_hook(pre(name)))
        elif isinstance(mod, (torch.nn.Conv2d, torch.nn.ConvTranspose2d, torch.nn.Linear)):
            hooks.append(mod.register_forward_hook(dense(name)))
    orig = conv_mod.gather_gemm

    def counting(x, w2, kmap, transpose=False):
        table = kmap.table_t if transpose else kmap.table
        n_in = kmap.out_indices.shape[0] if transpose else kmap.in_indices.shape[0]
        valid = int((table < n_in).sum())
        st = _stage(current[0] or "backbone")
        flops[st] = flops.get(st, 0.0) + 2 * valid * x.shape[1] * w2.shape[1] / 1e9
        return orig(x, w2, kmap, transpose)

    conv_mod.gather_gemm = counting
    try:
        model.eval()
        with torch.enable_grad():  # autograd on: no BN folding, every convolution goes through gather_gemm
            model(batch)
    finally:
        conv_mod.gather_gemm = orig
        for h in hooks:
            h.remove()
    return flops


class _SplitTimer:
    """Exclusive time in named parts of the sparse backbone, by wrapping the functions that do
    them: building kernel maps (and their plans) and the sparse convolutions' arithmetic
    (``mtlfw.ops.conv._forward``: the native fp32 / AMX kernels or the PyTorch path, less the
    maps it asks for). Whatever else the backbone does (BatchNorm outside fused layers, adds,
    concatenations, height compression, Python) is the stage's time less these."""

    def __init__(self) -> None:
        self.acc: dict[str, float] = {"kernel maps": 0.0, "sparse convs": 0.0}
        self._stack: list[float] = []
        self._undo: list = []

    def _wrap(self, part: str, fn):
        def timed(*a, **k):
            t = time.perf_counter()
            self._stack.append(0.0)
            try:
                return fn(*a, **k)
            finally:
                child, dt = self._stack.pop(), time.perf_counter() - t
                self.acc[part] += dt - child
                if self._stack:
                    self._stack[-1] += dt
        return timed

    def __enter__(self):
        from mtlfw.ops import conv
        from mtlfw.ops.kernel_map import KernelMap

        for owner, name, part in [(conv, "build_subm_map", "kernel maps"), (conv, "build_conv_map", "kernel maps"),
                                  (KernelMap, "plan", "kernel maps"), (conv, "_forward", "sparse convs")]:
            orig = getattr(owner, name)
            self._undo.append((owner, name, orig))
            setattr(owner, name, self._wrap(part, orig))
        return self

    def __exit__(self, *exc) -> None:
        for owner, name, orig in reversed(self._undo):
            setattr(owner, name, orig)
        self._undo.clear()

    def take(self) -> dict[str, float]:
        out, self.acc = self.acc, dict.fromkeys(self.acc, 0.0)
        return out


def stage_times(model, batch, bf16: bool, reps: int) -> tuple[dict[str, float], dict[str, float]]:
    """Median ms of each stage (backbone, each head) in an eval forward, and of the backbone's
    parts (:class:`_SplitTimer`; "rest": the backbone's time less them), each a median over
    the same repetitions."""
    spans: dict[str, list[float]] = {}
    parts: dict[str, list[float]] = {}
    t0: dict[str, float] = {}
    hooks = []
    split = _SplitTimer()
    stages = [("backbone", model.backbone)] + [(f"head {t}", h) for t, h in model.heads.items()]
    for st, mod in stages:
        hooks.append(mod.register_forward_pre_hook(lambda m, a, st=st: t0.__setitem__(st, time.perf_counter())))
        hooks.append(mod.register_forward_hook(lambda m, a, o, st=st: spans.setdefault(st, []).append(time.perf_counter() - t0[st])))
    model.eval()
    try:
        with split:
            for _ in range(reps + 1):
                new_frame(batch)
                with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                    model(batch)
                got = split.take()  # the heads build no maps and run no sparse convs
                got["rest"] = spans["backbone"][-1] - sum(got.values())
                for k, v in got.items():
                    parts.setdefault(k, []).append(v)
    finally:
        for h in hooks:
            h.remove()
    med = {st: 1e3 * statistics.median(v[1:]) for st, v in spans.items()}
    return med, {k: 1e3 * statistics.median(v[1:]) for k, v in parts.items()}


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

    def infer(bf16):
        new_frame(batch)
        model.eval()
        with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            model.predict(batch)

    def train_step(bf16):
        new_frame(batch)
        model.train()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            loss = sum(model.losses(model(batch), batch).values())
        opt.zero_grad()
        loss.backward()
        opt.step()

    kernels = {}
    for what, fn in (("inference", infer), ("train_step", train_step)):
        for prec, bf16 in (("fp32", False), ("bf16", True)):
            with ops.kernels_used() as used:
                fn(bf16)
            kernels[f"{what} {prec}"] = dict(sorted(used.items()))
    inf = interleaved({"fp32": lambda: infer(False), "bf16": lambda: infer(True)}, reps)
    trn = interleaved({"fp32": lambda: train_step(False), "bf16": lambda: train_step(True)}, reps)
    gflop = count_gflop(model, batch)
    st32, parts32 = stage_times(model, batch, False, reps)
    st16, parts16 = stage_times(model, batch, True, reps)
    return {
        "model": name, "overrides": overrides, "parameters": sum(p.numel() for p in model.parameters() if p.requires_grad),
        "voxels": int(batch.voxels.features.shape[0]), "points": int(batch.points.shape[0]),
        "inference_ms": 1e3 * inf["fp32"], "inference_bf16_ms": 1e3 * inf["bf16"],
        "train_step_ms": 1e3 * trn["fp32"], "train_step_bf16_ms": 1e3 * trn["bf16"],
        "gflop": gflop, "stage_ms": {"fp32": st32, "bf16": st16}, "backbone_parts_ms": {"fp32": parts32, "bf16": parts16},
        **host_info(), "kernels": kernels,
    }


def table(rows: list[dict]) -> str:
    lines = [("| model | parameters | voxels | GFLOP/frame | inference fp32 | inference bf16 | fp32/bf16 | "
              "training step fp32 | training step bf16 | fp32/bf16 |"), "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['model']} | {r['parameters']:,} | {r['voxels']:,} | {sum(r['gflop'].values()):.1f} | "
                     f"{r['inference_ms']:.0f} ms | {r['inference_bf16_ms']:.0f} ms | "
                     f"{r['inference_ms'] / r['inference_bf16_ms']:.2f}x | {r['train_step_ms']:.0f} ms | "
                     f"{r['train_step_bf16_ms']:.0f} ms | {r['train_step_ms'] / r['train_step_bf16_ms']:.2f}x |")
    return "\n".join(lines)


def kernel_table(rows: list[dict]) -> str:
    """Which kernels each run's sparse convolutions took (:func:`mtlfw.ops.kernels_used`), per model."""
    cols = ["inference fp32", "inference bf16", "train_step fp32", "train_step bf16"]
    lines = ["| model | " + " | ".join(cols) + " |", "|---|" + "---|" * len(cols)]
    for r in rows:
        k = r.get("kernels", {})
        cells = [", ".join(f"{n} x{c}" for n, c in k.get(col, {}).items()) or "-" for col in cols]
        lines.append(f"| {r['model']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def stage_table(rows: list[dict], peak: dict) -> str:
    lines = [f"Matmul peak measured in this run (4096^3): fp32 {peak['fp32']:.0f} GFLOP/s, bf16 {peak['bf16']:.0f} GFLOP/s.",
             "", "| model | stage | GFLOP | fp32 ms | fp32 GFLOP/s (% of peak) | bf16 ms | bf16 GFLOP/s (% of peak) |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        for st, ms32 in r["stage_ms"]["fp32"].items():
            g = r["gflop"].get(st, 0.0)
            ms16 = r["stage_ms"]["bf16"].get(st, float("nan"))
            a32, a16 = g / (ms32 / 1e3), g / (ms16 / 1e3)
            lines.append(f"| {r['model']} | {st} | {g:.2f} | {ms32:.1f} | {a32:.0f} ({100 * a32 / peak['fp32']:.0f} %) | "
                         f"{ms16:.1f} | {a16:.0f} ({100 * a16 / peak['bf16']:.0f} %) |")
    return "\n".join(lines)


def parts_table(rows: list[dict]) -> str:
    """Where a backbone's inference time goes: kernel maps, sparse convolutions, the rest."""
    lines = ["| model | precision | backbone | kernel maps | sparse convs (GFLOP/s) | rest |", "|---|---|---|---|---|---|"]
    for r in rows:
        for prec in ("fp32", "bf16"):
            p = r.get("backbone_parts_ms", {}).get(prec)
            if not p:
                continue
            total = r["stage_ms"][prec]["backbone"]
            g = r["gflop"].get("backbone", 0.0)
            conv_rate = g / (p["sparse convs"] / 1e3) if p["sparse convs"] > 0 else float("nan")
            lines.append(f"| {r['model']} | {prec} | {total:.1f} ms | {p['kernel maps']:.1f} ms "
                         f"({100 * p['kernel maps'] / total:.0f} %) | {p['sparse convs']:.1f} ms ({conv_rate:.0f}) | "
                         f"{p['rest']:.1f} ms ({100 * p['rest'] / total:.0f} %) |")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--cache-dir", default=None, help="synthetic frame cache (default: a temporary folder)")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results")
    ap.add_argument("--models", nargs="*", default=None, help="only the models whose name contains one of these")
    args = ap.parse_args(argv)

    models = {k: v for k, v in MODELS.items() if not args.models or any(m in k for m in args.models)}
    peak = matmul_peak()
    with tempfile.TemporaryDirectory() as tmp:
        rows = []
        for name, ov in models.items():
            rows.append(bench(name, ov, args.reps, args.cache_dir or tmp))
            print(f"done: {name}", flush=True)
    meta = {"torch": torch.__version__, "machine": platform.machine(), **host_info(), "reps": args.reps,
            "time": time.strftime("%Y-%m-%dT%H:%M:%S"), "matmul_peak_gflops": peak}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "models.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
    md = (table(rows) + "\n\n## Kernels the sparse convolutions ran on (calls per step)\n\n" + kernel_table(rows)
          + "\n\n## GFLOP and achieved GFLOP/s per stage (inference forward)\n\n" + stage_table(rows, peak)
          + "\n\n## The backbone's inference time by part\n\nKernel maps: building the gather tables (and the fp32 "
          "kernels' plans); sparse convs: the convolutions' arithmetic (its GFLOP/s: the backbone's GFLOP over it); "
          "rest: everything else in the stage (BatchNorm outside fused layers, adds, concatenations, height "
          "compression, Python). Medians per part over the same repetitions, so the parts need not add up to the "
          "median total exactly.\n\n" + parts_table(rows))
    (args.out / "models.md").write_text(f"# Detection models: parameters, GFLOP and CPU speed, fp32 and bf16\n\n"
                                        f"{json.dumps(meta)}\n\n{md}\n")
    print(md)


if __name__ == "__main__":
    main()
