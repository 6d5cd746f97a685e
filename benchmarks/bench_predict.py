"""Inference latency of the Predictor: points in, results out, against the network's forward alone.

    python benchmarks/bench_predict.py                      # every model, 20 repetitions
    python benchmarks/bench_predict.py --ckpt outputs/.../best.ckpt   # a trained default-run model

Each model is composed from the Hydra configs as ``python -m mtlfw.train`` builds it (untrained,
seed 0, unless ``--ckpt`` gives the default run's model trained weights: an untrained detection
head sends its maximum of boxes to NMS, a trained one far fewer) and run on whole synthetic
scans (64 beams, all around the car, so the range crop has work to do), one scan per call,
cycling over the held-out frames:

- ``predictor``: ``Predictor.__call__`` on the raw numpy scan: checks, range crop, voxelization,
  the network, decoding (NMS included), hand-back to every input point, numpy results;
- ``forward``: the network's forward alone (its kernel maps included) on the same scan's batch,
  voxelized beforehand;
- ``predictor / forward``: what everything around the network costs;
- with ``--onnx``: the network exported by ``python -m mtlfw.export`` run by onnxruntime (CPU), and
  by OpenVINO's runtime (CPU, fp32) where installed, on the same voxels, against ``forward`` (fp32);
- with ``--compile BACKEND``: the network's forward through ``torch.compile``
  (``mtlfw.ops.compile_module``, one graph, compiled during the warm-up) on the same batches,
  against ``forward`` (fp32); written to predict_compiled.json / .md instead.

Median and p95 of interleaved repetitions (fp32, bf16, fp32, ...; after a warm-up), so machine
noise hits both alike. Writes benchmarks/results/predict.json and predict.md.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
from mtlfw.timing import host_info

DEFAULT = "default run (+task=all: UNet3D, centre head, 5 point heads), 0.2 m"
MODELS = {
    DEFAULT: ["+task=all"],
    "LidarMTL, CPU preset (small anchor head, 0.2 m)": ["+task=lidarmtl"],
    "LidarMTL, paper config (paper anchor head, 0.1 m)": ["+task=lidarmtl", "od_head=paper", "data.voxel_size=[0.1,0.1,0.1]"],
}


def p95(xs: list[float]) -> float:
    return float(np.percentile(np.asarray(xs), 95))


def build(overrides: list[str], cache_dir: str, ckpt: Path | None, frames: int):
    """(predictor, raw scans) of one model."""
    from hydra import compose, initialize_config_module

    from mtlfw.apps.train import build_module
    from mtlfw.inference import Predictor
    from mtlfw.registry.builtins import register_builtin

    register_builtin()
    if ckpt is not None:
        predictor = Predictor.from_checkpoint(ckpt, precision="fp32")
    with initialize_config_module("mtlfw.conf", version_base="1.3"):
        cfg = compose("train", overrides=[*overrides, "data.train_frames=1", f"data.val_frames={frames}",
                                          f"data.cache_dir={cache_dir}", "logger.name=none"])
    torch.manual_seed(0)
    module, dm = build_module(cfg)
    if ckpt is None:
        predictor = Predictor(module.model, module.data_spec, module.hparams["model"], precision="fp32")
    scans = [dm.val_set[i].points for i in range(len(dm.val_set))]
    return predictor, scans


def bench(name: str, overrides: list[str], reps: int, cache_dir: str, ckpt: Path | None, frames: int,
          onnx_dir: Path | None = None, compile_backend: str | None = None) -> dict:
    from mtlfw.apps.common import autocast

    predictor, scans = build(overrides, cache_dir, ckpt, frames)
    batches = [predictor.batch([predictor.crop(s)]) for s in scans]
    model = predictor.model

    def call(prec: str, i: int) -> float:
        predictor.precision = prec
        t = time.perf_counter()
        predictor(scans[i % len(scans)])
        return time.perf_counter() - t

    def forward(prec: str, i: int) -> float:
        b = batches[i % len(batches)]
        b.voxels.indice_dict.clear()  # the network builds its kernel maps, as in every real call
        t = time.perf_counter()
        with torch.no_grad(), autocast(prec):
            model(b)
        return time.perf_counter() - t

    fns = {("predictor", "fp32"): lambda i: call("fp32", i), ("forward", "fp32"): lambda i: forward("fp32", i),
           ("predictor", "bf16"): lambda i: call("bf16", i), ("forward", "bf16"): lambda i: forward("bf16", i)}
    if onnx_dir is not None:  # the same network as one ONNX graph on onnxruntime, from the same voxels
        import onnxruntime as ort

        from mtlfw.inference.export import export_onnx, voxel_inputs

        path = onnx_dir / f"{abs(hash(name))}.onnx"
        export_onnx(predictor, path, scans[0])
        so = ort.SessionOptions()
        # onnxruntime's threads spin on after a run by default, taking the cores from whatever is
        # timed next: off, so the interleaved rows measure each runtime alone
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
        sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
        feeds = [dict(zip(("features", "indices"), (t.numpy() for t in voxel_inputs(predictor, s)), strict=True))
                 for s in scans]

        def onnxruntime(i: int) -> float:
            t = time.perf_counter()
            sess.run(None, feeds[i % len(feeds)])
            return time.perf_counter() - t

        fns[("onnxruntime", "fp32")] = onnxruntime
        try:  # and on OpenVINO's runtime, where installed (the openvino extra)
            from mtlfw.inference.export import openvino_session

            ov_run = openvino_session(path)
        except ImportError:
            ov_run = None
        if ov_run is not None:
            def openvino(i: int) -> float:
                t = time.perf_counter()
                ov_run(**feeds[i % len(feeds)])
                return time.perf_counter() - t

            fns[("openvino", "fp32")] = openvino
    compile_s = None
    if compile_backend is not None:  # the same network through torch.compile, on the same batches
        from mtlfw.ops import compile_module

        compiled = compile_module(model, backend=compile_backend)

        def compiled_forward(i: int) -> float:
            b = batches[i % len(batches)]
            b.voxels.indice_dict.clear()
            t = time.perf_counter()
            with torch.no_grad():
                compiled(b)
            return time.perf_counter() - t

        compile_s = compiled_forward(0)  # the compilation
        fns = {("forward", "fp32"): fns[("forward", "fp32")], ("compiled", "fp32"): compiled_forward}
    for fn in fns.values():
        fn(0)  # warm-up: native build, allocator, kernel-map buffers
    ts: dict[tuple[str, str], list[float]] = {k: [] for k in fns}
    for i in range(reps):
        for k, fn in fns.items():
            ts[k].append(fn(i))
    predictor.precision = "fp32"
    res = predictor(scans[0])
    out = {"model": name, "overrides": overrides, "trained": ckpt is not None and name == DEFAULT,
           "points": int(np.mean([len(s) for s in scans])), "points_in_range": int(res.in_range.sum()),
           "voxels": int(np.mean([b.voxels.features.shape[0] for b in batches])),
           "boxes": {t: len(d) for t, d in res.detections.items()}, "reps": reps, **host_info()}
    if compile_s is not None:
        out.update(compile_backend=compile_backend, compile_first_call_s=compile_s)
    for (what, prec), xs in ts.items():
        out[f"{what}_{prec}_median_ms"] = 1e3 * statistics.median(xs)
        out[f"{what}_{prec}_p95_ms"] = 1e3 * p95(xs)
    return out


def onnx_table(rows: list[dict]) -> str:
    lines = [("| model | forward alone, ours (fp32) | onnxruntime (fp32), same voxels | ours / onnxruntime | OpenVINO (fp32), "
              "same voxels | ours / OpenVINO |"), "|---|---|---|---|---|---|"]
    for r in rows:
        if "onnxruntime_fp32_median_ms" in r:
            a, b = r["forward_fp32_median_ms"], r["onnxruntime_fp32_median_ms"]
            line = (f"| {r['model']} | {a:.0f} ms (p95 {r['forward_fp32_p95_ms']:.0f}) | {b:.0f} ms "
                    f"(p95 {r['onnxruntime_fp32_p95_ms']:.0f}) | {a / b:.2f}x |")
            if "openvino_fp32_median_ms" in r:
                c = r["openvino_fp32_median_ms"]
                line += f" {c:.0f} ms (p95 {r['openvino_fp32_p95_ms']:.0f}) | {a / c:.2f}x |"
            else:
                line += " - | - |"
            lines.append(line)
    return "\n".join(lines)


def compiled_table(rows: list[dict]) -> str:
    lines = [("| model | voxels | forward alone, eager (fp32) | torch.compile (fp32) | eager / compiled | first call "
              "(compiling) |"), "|---|---|---|---|---|---|"]
    for r in rows:
        a, b = r["forward_fp32_median_ms"], r["compiled_fp32_median_ms"]
        lines.append(f"| {r['model']} | {r['voxels']:,} | {a:.0f} ms (p95 {r['forward_fp32_p95_ms']:.0f}) | {b:.0f} ms "
                     f"(p95 {r['compiled_fp32_p95_ms']:.0f}, {r['compile_backend']}) | {a / b:.2f}x | "
                     f"{r['compile_first_call_s']:.0f} s |")
    return "\n".join(lines)


def table(rows: list[dict]) -> str:
    lines = [("| model | points (in range) | voxels | boxes | precision | Predictor median | p95 | forward alone median "
             "| p95 | Predictor / forward |"), "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        for prec in ("fp32", "bf16"):
            pm, fm = r[f"predictor_{prec}_median_ms"], r[f"forward_{prec}_median_ms"]
            boxes = ", ".join(f"{t} {n}" for t, n in r["boxes"].items()) or "-"
            lines.append(f"| {r['model']}{' (trained)' if r['trained'] else ' (untrained)'} | {r['points']:,} "
                         f"({r['points_in_range']:,}) | {r['voxels']:,} | {boxes} | {prec} | {pm:.0f} ms | "
                         f"{r[f'predictor_{prec}_p95_ms']:.0f} ms | {fm:.0f} ms | {r[f'forward_{prec}_p95_ms']:.0f} ms | "
                         f"{pm / fm:.2f}x |")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=20)
    ap.add_argument("--frames", type=int, default=4, help="held-out synthetic scans cycled over")
    ap.add_argument("--ckpt", type=Path, default=None, help="trained weights for the default-run model")
    ap.add_argument("--cache-dir", default=None, help="synthetic frame cache (default: a temporary folder)")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results")
    ap.add_argument("--models", nargs="*", default=None, help="only the models whose name contains one of these")
    ap.add_argument("--onnx", action="store_true", help="also the network exported to ONNX, on onnxruntime")
    ap.add_argument("--compile", default=None, metavar="BACKEND",
                    help="only the forward, eager against torch.compile(backend=BACKEND): predict_compiled.*")
    args = ap.parse_args(argv)

    models = {k: v for k, v in MODELS.items() if not args.models or any(m in k for m in args.models)}
    with tempfile.TemporaryDirectory() as tmp:
        rows = []
        for name, ov in models.items():
            rows.append(bench(name, ov, args.reps, args.cache_dir or tmp, args.ckpt if name == DEFAULT else None,
                              args.frames, Path(tmp) if args.onnx else None, args.compile))
            print(f"done: {name}", flush=True)
    meta = {"torch": torch.__version__, "machine": platform.machine(), **host_info(), "reps": args.reps,
            "time": time.strftime("%Y-%m-%dT%H:%M:%S")}
    args.out.mkdir(parents=True, exist_ok=True)
    if args.compile:
        (args.out / "predict_compiled.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
        md = compiled_table(rows)
        (args.out / "predict_compiled.md").write_text(
            "# The network's forward, eager against torch.compile (mtlfw.ops.compile_module: one graph)\n\n"
            f"{json.dumps(meta)}\n\n{md}\n")
        print(md)
        return
    (args.out / "predict.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
    md = table(rows)
    if args.onnx:
        md += "\n\n## The network alone: ours against onnxruntime (the exported graph, kernel maps inside)\n\n" + onnx_table(rows)
    (args.out / "predict.md").write_text(f"# Inference: the Predictor's latency, points in to results out\n\n"
                                         f"{json.dumps(meta)}\n\n{md}\n")
    print(md)


if __name__ == "__main__":
    main()
