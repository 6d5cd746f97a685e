"""Sparse-op benchmark: mtlfw.ops against spconv 2.x, same inputs, same process, same threads.

    python benchmarks/bench_ops.py                 # AV2 sweep + 100k synthetic, threads = torch default
    python benchmarks/bench_ops.py --threads 1 2   # several thread counts
    python benchmarks/bench_ops.py --quick         # fewer repetitions

Writes benchmarks/results/ops.json and ops.md and prints the markdown table. Times are the
median of interleaved repetitions (ours, spconv, ours, ...), so machine noise hits both
alike; the ratio is spconv_time / our_time (> 1: we are faster). spconv's CPU build cannot
run a backward pass, so forward+backward is ours alone (and dense conv3d where it fits).
Note: spconv's CPU kernels race with more than one torch thread (their output changes from
run to run); the timings are still reported at the same thread count.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from mtlfw import ops
from mtlfw.backbones.unet3d import UNet3D
from mtlfw.timing import host_info, interleaved, median_time

FRONT_RANGE = (0.0, -40.0, -1.5, 70.4, 40.0, 4.0)
FULL_RANGE = (-70.4, -70.4, -1.5, 70.4, 70.4, 4.0)
AV2_LIDAR = REPO.parent / "shared" / "data" / "av2" / "sensor" / "val" / "7fab2350-7eaf-3b7e-a39d-6937a4c1bede" / "sensors" / "lidar"


def load_av2():
    from mtlfw.data.av2 import read_lidar_sweep

    files = sorted(AV2_LIDAR.glob("*.feather"))
    if not files:
        return None
    pts = torch.from_numpy(read_lidar_sweep(files[0]))
    v = ops.Voxelizer([0.1, 0.1, 0.1], FRONT_RANGE)(pts)
    return v.features, v.coords, v.spatial_shape


def synthetic_sites(n_target: int, seed: int = 0):
    """LiDAR-like surface voxels on the full-range grid: an undulating ground, walls and
    box-shaped objects, sampled densely enough to be connected surfaces at 0.1 m, then the
    ``n_target`` voxels nearest the sensor (so the set stays a coherent scene)."""
    g = torch.Generator().manual_seed(seed)
    vox = ops.Voxelizer([0.1, 0.1, 0.1], FULL_RANGE)
    pts = []
    m = 12 * n_target
    x = torch.rand(m, generator=g) * 60 - 30
    y = torch.rand(m, generator=g) * 60 - 30
    pts.append(torch.stack([x, y, -1.2 + 0.3 * torch.sin(x / 7) * torch.cos(y / 9)], 1))
    for _ in range(60):  # walls and boxes
        cx, cy = (torch.rand(2, generator=g) * 50 - 25).tolist()
        ln, ht = float(torch.rand(1, generator=g) * 6 + 2), float(torch.rand(1, generator=g) * 2 + 1)
        k = int(ln * ht * 400)
        t = torch.rand(k, generator=g) * ln
        z = torch.rand(k, generator=g) * ht - 1.2
        pts.append(torch.stack([cx + t, torch.full((k,), cy), z], 1))
        pts.append(torch.stack([torch.full((k,), cx), cy + t, z], 1))
    p = torch.cat(pts)
    v = vox(torch.cat([p, torch.rand(p.shape[0], 1, generator=g)], 1))
    rng = v.features[:, :2].norm(dim=1)
    keep = torch.argsort(rng)[:n_target].sort().values
    return v.features[keep], v.coords[keep], v.spatial_shape


def _peak_child(q, lib, train, feats, coords, shape, threads):
    torch.set_num_threads(threads)
    if lib == "spconv":
        import spconv.pytorch as m

        net = UNet3D(bev=False, sparse_ops=m).eval()

        def make():
            return m.SparseConvTensor(feats, coords, list(shape), 1)
    else:
        net = UNet3D(bev=False, sparse_ops=ops).train(train)
        feats = feats.clone().requires_grad_(train)

        def make():
            return ops.SparseTensor(feats, coords, shape, 1, validate=False)
    base = _status_kb("VmRSS")
    if train:
        net(make()).voxel.features.sum().backward()
    else:
        with torch.no_grad():
            net(make())
    q.put((_status_kb("VmHWM") - base) / 1024)


def peak_mb(lib, train, feats, coords, shape) -> float | None:
    """Peak resident memory added by one UNet pass, measured in a fresh process (Linux)."""
    import multiprocessing as mp

    try:
        _status_kb("VmRSS")
    except OSError:
        return None
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_peak_child, args=(q, lib, train, feats, coords, shape, torch.get_num_threads()))
    p.start()
    p.join()
    return q.get() if p.exitcode == 0 and not q.empty() else None


def _status_kb(field: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise OSError(field)


def bench_layers(sp, name, feats, coords, shape, reps, rows):
    n = coords.shape[0]
    for c in (16, 32, 64):
        g = torch.Generator().manual_seed(c)
        x_f = torch.randn(n, c, generator=g)
        specs = {
            "subm3": lambda m, c=c: m.SubMConv3d(c, c, 3, bias=False, indice_key="s"),
            "spconv3_s2": lambda m, c=c: m.SparseConv3d(c, c, 3, 2, 1, bias=False, indice_key="d"),
        }
        for lname, make in specs.items():
            ours = make(ops)
            ref = make(sp) if sp else None
            if ref is not None:
                ours.load_state_dict(ref.state_dict())

            def run_ours(ours=ours, x_f=x_f):
                with torch.no_grad():
                    return ours(ops.SparseTensor(x_f, coords, shape, 1, validate=False))

            fns = {"ours": run_ours, "ours_bf16": lambda run_ours=run_ours: _bf16(run_ours)}
            if ref is not None:
                fns["spconv"] = lambda ref=ref, x_f=x_f: _no_grad(ref, sp.SparseConvTensor(x_f, coords, list(shape), 1))
            t = interleaved(fns, reps)
            xg = x_f.clone().requires_grad_(True)

            def fwd_bwd(ours=ours, xg=xg):
                ours(ops.SparseTensor(xg, coords, shape, 1, validate=False)).features.sum().backward()

            t_fb = median_time(fwd_bwd, max(2, reps // 2))
            t_map = median_time(
                (lambda: ops.build_subm_map(coords, shape, (3, 3, 3))) if lname == "subm3"
                else (lambda: ops.build_conv_map(coords, shape, (3, 3, 3), (2, 2, 2), (1, 1, 1))), reps)
            rows.append(_row(name, f"{lname} {c}->{c}", n, t, t_fb, t_map))
        # inverse conv, given the forward map (cached in both libraries)
        down_o = ops.SparseConv3d(c, c, 3, 2, 1, bias=False, indice_key="d")
        up_o = ops.SparseInverseConv3d(c, c, 3, indice_key="d", bias=False)
        with torch.no_grad():
            mid_o = down_o(ops.SparseTensor(x_f, coords, shape, 1, validate=False))
        fns = {"ours": lambda up_o=up_o, mid_o=mid_o: _no_grad(up_o, mid_o),
               "ours_bf16": lambda up_o=up_o, mid_o=mid_o: _bf16(lambda: _no_grad(up_o, mid_o))}
        if sp:
            down_r = sp.SparseConv3d(c, c, 3, 2, 1, bias=False, indice_key="d")
            up_r = sp.SparseInverseConv3d(c, c, 3, indice_key="d", bias=False)
            up_o.load_state_dict(up_r.state_dict())
            mid_r = _no_grad(down_r, sp.SparseConvTensor(x_f, coords, list(shape), 1))
            fns["spconv"] = lambda up_r=up_r, mid_r=mid_r: _no_grad(up_r, mid_r)
        t = interleaved(fns, reps)
        hg = mid_o.features.clone().requires_grad_(True)
        t_fb = median_time(
            lambda up_o=up_o, mid_o=mid_o, hg=hg: up_o(mid_o.replace_feature(hg)).features.sum().backward(),
            max(2, reps // 2),
        )
        rows.append(_row(name, f"inverse3 {c}->{c}", n, t, t_fb, None))
        # dense conv3d baseline (forward+backward) where the grid fits comfortably
        cells = shape[0] * shape[1] * shape[2]
        if c == 16 and cells * c * 4 * 6 < 8e9:
            rows[-3]["dense_conv3d_fwd_bwd_s"] = _dense_subm(x_f, coords, shape, c)


def _dense_subm(x_f, coords, shape, c):
    dense_x = ops.SparseTensor(x_f, coords, shape, 1).dense().requires_grad_(True)
    w = torch.randn(c, c, 3, 3, 3, requires_grad=True)
    return median_time(lambda: F.conv3d(dense_x, w, padding=1).sum().backward(), 1)


def bench_dense_crop(name, feats, coords, shape, reps, rows, half_cells=100):
    """Sparse vs dense conv3d (forward+backward) on a window small enough for the dense grid:
    the 20 m x 20 m (at 0.1 m) nearest the sensor in y, just ahead in x."""
    cy = shape[1] // 2
    keep = (coords[:, 2] >= cy - half_cells) & (coords[:, 2] < cy + half_cells) & (coords[:, 3] < 2 * half_cells)
    sub = coords[keep].clone()
    sub[:, 2] -= cy - half_cells
    crop_shape = (shape[0], 2 * half_cells, 2 * half_cells)
    f = torch.randn(int(keep.sum()), 16)
    layer = ops.SubMConv3d(16, 16, 3, bias=False)
    fg = f.clone().requires_grad_(True)
    t_fb = median_time(lambda: layer(ops.SparseTensor(fg, sub, crop_shape, 1, validate=False)).features.sum().backward(), reps)
    t_dense = _dense_subm(f, sub, crop_shape, 16)
    rows.append({"data": f"{name}, 20x20 m crop", "op": "subm3 16->16 vs dense conv3d", "voxels": int(keep.sum()),
                 "ours_fwd_s": None, "spconv_fwd_s": None, "ratio_fwd": None, "ours_fwd_bwd_s": t_fb,
                 "ours_map_build_s": None, "dense_conv3d_fwd_bwd_s": t_dense})


def _no_grad(m, x):
    with torch.no_grad():
        return m(x)


def _bf16(fn):
    """``fn`` under bf16 autocast (our sparse convs then run the AMX bf16 kernels where the CPU has them)."""
    with torch.autocast("cpu", dtype=torch.bfloat16):
        return fn()


def _kernels(fn) -> dict[str, int]:
    """Which kernels one call of ``fn`` ran its sparse convolutions on (:func:`mtlfw.ops.kernels_used`)."""
    with ops.kernels_used() as used:
        fn()
    return dict(sorted(used.items()))


def _row(data, layer, n, t, t_fb, t_map):
    ours, ref, bf = t["ours"], t.get("spconv"), t.get("ours_bf16")
    return {
        "data": data, "op": layer, "voxels": n, "ours_fwd_s": ours, "spconv_fwd_s": ref,
        "ratio_fwd": (ref / ours) if ref else None, "ours_bf16_fwd_s": bf,
        "ratio_fwd_bf16": (ref / bf) if ref and bf else None, "ours_fwd_bwd_s": t_fb, "ours_map_build_s": t_map,
    }


def bench_unet(sp, name, feats, coords, shape, reps, rows):
    ref = UNet3D(bev=False, sparse_ops=sp).eval() if sp else None
    ours = UNet3D(bev=False, sparse_ops=ops).eval()
    if ref is not None:
        ours.load_state_dict(ref.state_dict())
    fns = {"ours": lambda: _no_grad(ours, ops.SparseTensor(feats, coords, shape, 1, validate=False)),
           "ours_bf16": lambda: _bf16(lambda: _no_grad(ours, ops.SparseTensor(feats, coords, shape, 1, validate=False)))}
    if ref is not None:
        fns["spconv"] = lambda: _no_grad(ref, sp.SparseConvTensor(feats, coords, list(shape), 1))
    t = interleaved(fns, reps)
    # kernel maps alone: every map the stack builds
    def maps_only():
        x = ops.SparseTensor(feats, coords, shape, 1, validate=False)
        ops.build_subm_map(x.indices, shape, (3, 3, 3))
        for pad in ((1, 1, 1), (1, 1, 1), (0, 1, 1)):  # UNet3D's three strided convs
            km = ops.build_conv_map(x.indices, x.spatial_shape, (3, 3, 3), (2, 2, 2), pad)
            ops.build_subm_map(km.out_indices, km.out_spatial_shape, (3, 3, 3))
            x = ops.SparseTensor(feats[:0].new_zeros(km.out_indices.shape[0], 1), km.out_indices, km.out_spatial_shape, 1, validate=False)
    t_map = median_time(maps_only, reps)
    train = UNet3D(bev=False, sparse_ops=ops).train()
    fg = feats.clone().requires_grad_(True)
    def fwd_bwd():
        train(ops.SparseTensor(fg, coords, shape, 1, validate=False)).voxel.features.sum().backward()

    t_fb = median_time(fwd_bwd, max(2, reps // 2))
    row = _row(name, "UNet3D (backbone)", coords.shape[0], t, t_fb, t_map)
    row["kernels"] = {"fp32": _kernels(fns["ours"]), "bf16": _kernels(fns["ours_bf16"]), "fwd_bwd fp32": _kernels(fwd_bwd)}
    row["ours_peak_mb_fwd"] = peak_mb("ours", False, feats, coords, shape)
    if ref is not None:
        row["spconv_peak_mb_fwd"] = peak_mb("spconv", False, feats, coords, shape)
    row["ours_peak_mb_fwd_bwd"] = peak_mb("ours", True, feats, coords, shape)
    rows.append(row)


def _kernel_names(r) -> str:
    """The forward kernels a row's fp32 and bf16 runs used, e.g. ``native_fp32 / dpbf16``."""
    k = r.get("kernels")
    if not k:
        return "-"
    names = [", ".join(sorted({n.split(":", 1)[1] for n in k.get(p, {}) if n.startswith("fwd:")})) or "-"
             for p in ("fp32", "bf16")]
    return " / ".join(names)


def fmt(v, unit="ms"):
    if v is None:
        return "-"
    return f"{v * 1e3:.1f}" if unit == "ms" else f"{v:.2f}"


def table(rows):
    head = ("| threads | data | op | voxels | ours fwd ms | spconv fwd ms | spconv/ours | ours bf16 fwd ms | "
            "spconv/ours bf16 | ours fwd+bwd ms | map build ms | dense conv3d fwd+bwd ms | "
            "peak MB fwd ours / spconv / ours fwd+bwd | kernels fp32 / bf16 |")
    lines = [head, "|" + "|".join(["---"] * (head.count("|") - 1)) + "|"]
    for r in rows:
        r.setdefault("ours_fwd_s", None)
        peak = "-"
        if r.get("ours_peak_mb_fwd") is not None:
            peak = " / ".join(
                "-" if r.get(k) is None else f"{r[k]:.0f}"
                for k in ("ours_peak_mb_fwd", "spconv_peak_mb_fwd", "ours_peak_mb_fwd_bwd")
            )
        lines.append(
            f"| {r['threads']} | {r['data']} | {r['op']} | {r['voxels']} | {fmt(r['ours_fwd_s'])} | {fmt(r['spconv_fwd_s'])} | "
            f"{fmt(r['ratio_fwd'], 'x')} | {fmt(r.get('ours_bf16_fwd_s'))} | {fmt(r.get('ratio_fwd_bf16'), 'x')} | "
            f"{fmt(r['ours_fwd_bwd_s'])} | {fmt(r['ours_map_build_s'])} | "
            f"{fmt(r.get('dense_conv3d_fwd_bwd_s'))} | {peak} | {_kernel_names(r)} |"
        )
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, nargs="*", default=[torch.get_num_threads()])
    ap.add_argument("--reps", type=int, default=7)
    ap.add_argument("--quick", action="store_true", help="3 repetitions, UNet stack only")
    ap.add_argument("--synthetic-voxels", type=int, default=100_000)
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results")
    args = ap.parse_args(argv)
    reps = 3 if args.quick else args.reps
    try:
        import spconv.pytorch as sp
    except ImportError:
        sp = None
        print("spconv not installed (pip install spconv): timing mtlfw.ops alone")
    sets = []
    av2 = load_av2()
    if av2 is not None:
        sets.append(("av2 sweep (front view)", *av2))
    else:
        print(f"Argoverse 2 sweeps not found under {AV2_LIDAR}; skipping them")
    sets.append((f"synthetic {args.synthetic_voxels // 1000}k", *synthetic_sites(args.synthetic_voxels)))
    rows = []
    for th in args.threads:
        torch.set_num_threads(th)
        for name, feats, coords, shape in sets:
            start = len(rows)
            bench_unet(sp, name, feats, coords, shape, reps, rows)
            if not args.quick:
                bench_layers(sp, name, feats, coords, shape, reps, rows)
                if name.startswith("av2"):
                    bench_dense_crop(name, feats, coords, shape, reps, rows)
            for r in rows[start:]:
                r.update(host_info())
            print(f"done: {name} at {th} thread(s)", flush=True)
    meta = {
        "torch": torch.__version__, "spconv": getattr(sys.modules.get("spconv"), "__version__", None),
        "machine": platform.machine(), **host_info(), "reps": reps, "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "ops.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
    md = table(rows)
    (args.out / "ops.md").write_text(f"# mtlfw.ops vs spconv\n\n{json.dumps(meta)}\n\n{md}\n")
    print(md)


if __name__ == "__main__":
    main()
