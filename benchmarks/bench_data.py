"""Data pipeline benchmark: frames per second per loader worker (one thread), as a DataLoader
worker runs it, for the synthetic world and each real data set's reader.

    python benchmarks/bench_data.py [--av2 DIR] [--kitti DIR] [--semantickitti DIR] [--reps 5]

Rows, each timed in the same run (medians): per reader (Argoverse 2, KITTI, SemanticKITTI),
reading a frame's points alone (the floor), deriving every label of the frame (no cache) and
reading it back from the label cache (these three interleaved, so their ratios come from the
same moments of a noisy machine); for the
synthetic world generating a frame and reading it from its cache; then the transform + collate
of a training batch. Ratios against reading the points are printed beside each time. Writes
benchmarks/results/data.json and data.md.
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]

from mtlfw.timing import cpu_name, interleaved, median_time


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--av2", type=Path, default=REPO.parent / "shared" / "data" / "av2")
    ap.add_argument("--kitti", type=Path, default=REPO.parent / "shared" / "data" / "kitti")
    ap.add_argument("--semantickitti", type=Path, default=REPO.parent / "shared" / "data" / "semantickitti")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)  # a loader worker's share
    from mtlfw.data.av2 import AV2Dataset, read_lidar_sweep
    from mtlfw.data.batch import collate_frames
    from mtlfw.data.synthetic import generate_frame
    from mtlfw.data.synthetic.dataset import SyntheticDataset
    from mtlfw.data.transforms import FRONT_VIEW_RANGE, build_transforms
    from mtlfw.ops import Voxelizer

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        if args.av2.exists():
            plain = AV2Dataset(args.av2, cache_dir=None)
            cached = AV2Dataset(args.av2, cache_dir=Path(tmp) / "av2")
            log, ts = plain.items[0]
            sweep = log / "sensors" / "lidar" / f"{ts}.feather"
            plain[0], cached[0]  # the log's map and annotations are read once per log; the cache is filled
            # interleaved, so that the machine's noise hits the three alike and the ratios hold
            t = interleaved({"points": lambda: read_lidar_sweep(sweep), "derived": lambda: plain[0],
                             "cached": lambda: cached[0]}, args.reps)
            base = t["points"]
            f = plain[0]
            info = f"{f.num_points:,} points, {len(f.boxes)} boxes"
            rows.append(("AV2 sweep: points alone", info, base, base))
            rows.append(("AV2 sweep: every label derived (no cache)", info, t["derived"], base))
            rows.append(("AV2 sweep: every label, from the label cache", info, t["cached"], base))
        rows += _reader_rows("KITTI frame", args.kitti, Path(tmp), args.reps)
        rows += _reader_rows("SemanticKITTI scan", args.semantickitti, Path(tmp), args.reps)
        f = generate_frame(1)
        info = f"{f.num_points:,} points, {len(f.boxes)} boxes"
        syn = SyntheticDataset(1, "val", seed=0, cache_dir=Path(tmp) / "syn")
        syn[0]
        gen = median_time(lambda: generate_frame(1), max(2, args.reps // 2))
        rows.append(("synthetic frame: generated (64 beams)", info, gen, None))
        rows.append(("synthetic frame: from the cache", info, median_time(lambda: syn[0], args.reps), None))
        tf = build_transforms(FRONT_VIEW_RANGE, True)
        vox = Voxelizer([0.2] * 3, FRONT_VIEW_RANGE)
        import numpy as np

        frames = [f, f]
        rows.append(("augment + crop + collate of a batch of 2 (0.2 m voxels)", info,
                     median_time(lambda: collate_frames([tf(x, np.random.default_rng(0)) for x in frames], vox), args.reps), None))
    lines = ["| step | frame | time (1 thread) | frames/s per worker | x reading the points |", "|---|---|---|---|---|"]
    out = []
    for name, info, t, base in rows:
        ratio = f"{t / base:.1f}x" if base else ""
        lines.append(f"| {name} | {info} | {t * 1e3:.1f} ms | {1 / t:.0f} | {ratio} |")
        out.append({"step": name, "frame": info, "seconds": t, "per_worker_fps": 1 / t,
                    "ratio_to_points": (t / base) if base else None})
    meta = {"torch": torch.__version__, "threads": 1, "machine": platform.machine(), "cpu": cpu_name(), "reps": args.reps,
            "time": time.strftime("%Y-%m-%dT%H:%M:%S")}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "data.json").write_text(json.dumps({"meta": meta, "rows": out}, indent=2))
    md = "\n".join(lines)
    (args.out / "data.md").write_text(f"# Data pipeline: frames per second per loader worker\n\n{json.dumps(meta)}\n\n{md}\n")
    print(md)


def _reader_rows(what: str, root: Path, tmp: Path, reps: int) -> list[tuple]:
    """Points alone, every label derived and every label from the cache, for the first frame of
    a KITTI or SemanticKITTI root (none where it is absent)."""
    from mtlfw.data.kitti import KITTIDataset, read_scan
    from mtlfw.data.semantickitti import SemanticKITTIDataset

    if what.startswith("KITTI"):
        if not (root / "training" / "velodyne").is_dir():
            return []
        plain, cached = KITTIDataset(root, "val", cache_dir=None), KITTIDataset(root, "val", cache_dir=tmp / "kitti")
        scan = root / "training" / "velodyne" / f"{plain.ids[0]}.bin"
    else:
        if not (root / "sequences").is_dir():
            return []
        plain = SemanticKITTIDataset(root, "val", cache_dir=None)
        cached = SemanticKITTIDataset(root, "val", cache_dir=tmp / "semantickitti")
        scan = root / "sequences" / plain.items[0][0] / "velodyne" / f"{plain.items[0][1]}.bin"
    cached[0]
    t = interleaved({"points": lambda: read_scan(scan), "derived": lambda: plain[0], "cached": lambda: cached[0]}, reps)
    f = plain[0]
    info = f"{f.num_points:,} points, {len(f.boxes)} boxes"
    base = t["points"]
    return [(f"{what}: points alone", info, base, base), (f"{what}: every label derived (no cache)", info, t["derived"], base),
            (f"{what}: every label, from the label cache", info, t["cached"], base)]


if __name__ == "__main__":
    main()
