"""Map-based localization with LidarMTL's semantics (the paper's Sec. IV-E):

    python -m mtlfw.localize                                   # ground-truth labels, synthetic drives
    python -m mtlfw.localize ckpt=outputs/.../best.ckpt        # and the checkpoint's FG / DA predictions
    python -m mtlfw.localize noise.translation=1.0 noise.yaw=3  # perturbed initial guesses
    python -m mtlfw.localize data=av2 ckpt=...                 # the AV2 log's sweeps (a toy: one scan each)

Synthetic: for each of ``trajectories`` worlds, a mapping drive builds the map (its scans with
ground-truth FG and DA removed, 0.2 m voxels); a later visit to the same street (other parked
cars, other traffic and pedestrians; right and left lane in turn, the ego weaving in its lane)
is localized scan by scan against it with small_gicp (VGICP, 1 m voxels), from the true first
pose and speed, then by constant velocity. Other data sets: each posed sweep is localized
against the map of the others, from the pose of its neighbour. Every scan is fed four ways
(raw, no DA, no FG, no DA + FG) with labels from ground truth and, with ``ckpt``, from the
network. Writes ``localization.{md,json}`` and ``trajectories_<labels>.png`` to ``out_dir``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import hydra
import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from mtlfw.apps.common import (
    autocast,
    build_datamodule,
    inference_precision,
    load_checkpoint,
    output_dir,
    startup,
)
from mtlfw.data.frame import Frame
from mtlfw.data.transforms import FULL_RANGE, RangeCrop
from mtlfw.localization.experiment import (
    INPUTS,
    Labeller,
    Noise,
    Track,
    build_map,
    ground_truth_labels,
    keep_mask,
    localize,
    summarize,
    track_errors,
)
from mtlfw.localization.registration import RegistrationConfig, ScanMatcher

#: the paper's claim (Sec. IV-E: NDT at 1 m voxels in Autoware, on its own drives)
PAPER_CLAIM = "success rate 83.3 % on raw scans, 95.8-100 % with FG and / or DA removed"


@dataclass
class Trajectory:
    name: str
    map_frames: list[Frame]  # full scans with ground-truth labels, posed
    frames: list[Frame]  # the scans to localize, posed (the truth)
    start: np.ndarray  # guess for the first scan
    motion: np.ndarray | None  # ego motion between scans at the start (ego_prev_SE3_ego)


class NetworkLabeller:
    """FG / DA per point from a checkpoint's heads (probability >= ``threshold``; points
    outside the network's voxels are unknown, -1, and kept)."""

    def __init__(self, module, voxelizer, precision: str, threshold: float = 0.5, labels=("fg", "da")) -> None:
        missing = [t for t in labels if t not in module.model.heads]
        if missing:
            raise SystemExit(f"localize: the checkpoint has no {', '.join(m.upper() for m in missing)} head (its heads: "
                             f"{', '.join(module.model.heads)}); predicted labels need fg and da")
        self.module, self.voxelizer, self.precision = module, voxelizer, precision
        self.threshold, self.labels = float(threshold), tuple(labels)

    def __call__(self, frame: Frame) -> dict[str, np.ndarray]:
        from mtlfw.data.batch import collate_frames

        batch = collate_frames([frame], self.voxelizer)
        with torch.no_grad(), autocast(self.precision):
            preds = self.module.model.predict(batch)
        out = {}
        for t in self.labels:
            p = preds[t].float().cpu().numpy()
            out[t] = np.where(np.isnan(p), -1, p >= self.threshold).astype(np.int8)
        return out


def synthetic_trajectories(cfg: DictConfig) -> list[Trajectory]:
    from mtlfw.data.synthetic.dataset import SyntheticDrive

    s = OmegaConf.to_container(cfg.synthetic, resolve=True)
    data = OmegaConf.to_container(cfg.data, resolve=True)
    world = {**(data.get("world") or {}), **(s.get("world") or {})}
    common = {"beams": int(data.get("beams", 64)), "world": world, "cache_dir": data.get("cache_dir", "default")}
    out = []
    for k in range(int(cfg.trajectories)):
        seed = int(s["first_seed"]) + k
        mapping = SyntheticDrive(seed, session=0, **s["map_drive"], **common)
        lane = "right" if k % 2 == 0 else "left"
        d = dict(s["drive"])
        d["start"] = float(d["start"]) if lane == "right" else -float(d["start"])
        drive = SyntheticDrive(seed, session=1, lane=lane, **d, **common)
        frames = [drive[i] for i in range(len(drive))]
        motion = np.linalg.inv(frames[0].pose) @ frames[1].pose if len(frames) > 1 else None
        out.append(Trajectory(f"world {seed}, {lane} lane", [mapping[i] for i in range(len(mapping))], frames,
                              frames[0].pose, motion))
    return out


def posed_frame_trajectories(cfg: DictConfig) -> list[Trajectory]:
    """Each posed sweep of the data set's validation split against a map of the others, from
    the pose of the nearest other sweep (the last known pose)."""
    dm = build_datamodule(cfg)
    ds = dm.val_set
    frames = [ds[i] for i in range(len(ds))]
    if len(frames) < 2:
        raise SystemExit(f"localize: {dm.description} has {len(frames)} sweep(s); localizing needs two or more posed sweeps")
    for f in frames:
        if f.pose is None:
            raise SystemExit(f"localize: a sweep of {dm.description} has no pose ({f.meta})")
    n = int(cfg.trajectories)
    out = []
    for i, f in enumerate(frames[:n]):
        others = [g for j, g in enumerate(frames) if j != i]
        near = min(others, key=lambda g: float(np.linalg.norm(g.pose[:3, 3] - f.pose[:3, 3])))
        out.append(Trajectory(f"sweep {i} ({f.meta.get('timestamp_ns', i)})", others, [f], near.pose, None))
    return out


def _table(summary: dict, sources: list[str]) -> str:
    lines = ["| labels | input | x (m) | y (m) | z (m) | yaw (°) | success (%) | ms / scan | points / scan |",
             "|---|---|---|---|---|---|---|---|---|"]
    for src in sources:
        for name in INPUTS:
            r = summary[src][name]
            lines.append(f"| {src} | {name} | {r['rmse_x']:.3f} | {r['rmse_y']:.3f} | {r['rmse_z']:.3f} | {r['rmse_yaw_deg']:.3f} | "
                         f"{100 * r['success_rate']:.1f} | {r['ms_per_scan']:.1f} | "
                         f"{r['points_per_scan']:.0f} |")
    return "\n".join(lines)


def _plot(path: Path, tracks: dict[str, list[Track]], names: list[str], errors: dict[str, list[dict]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows, cols = len(names), len(INPUTS)
    fig, axes = plt.subplots(rows, cols, figsize=(3.6 * cols, 2.2 * rows), squeeze=False)
    for c, inp in enumerate(INPUTS):
        for r in range(rows):
            ax = axes[r][c]
            tr = tracks[inp][r]
            ax.plot(tr.true[:, 0, 3], tr.true[:, 1, 3], "k-", lw=2.5, alpha=0.5, label="true")
            ax.plot(tr.estimated[:, 0, 3], tr.estimated[:, 1, 3], ".-", color="C3", lw=1, ms=3, label="estimated")
            e = errors[inp][r]
            ax.set_title(f"{inp}: {e['rmse_translation']:.2f} m, {e['rmse_yaw_deg']:.2f}°"
                         + ("" if e["success"] else " (failed)"), fontsize=8)
            ax.tick_params(labelsize=7)
            if c == 0:
                ax.set_ylabel(f"{names[r]}\ny (m)", fontsize=7)
            if r == rows - 1:
                ax.set_xlabel("x (m)", fontsize=7)
    axes[0][0].legend(fontsize=7)
    fig.suptitle("Estimated vs true ego positions (world frame) by input type", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.3 / rows))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run(cfg: DictConfig) -> dict:
    if int(cfg.trajectories) < 1:
        raise SystemExit(f"localize: trajectories={cfg.trajectories}: expected 1 or more (the drives localized)")
    startup(cfg.get("plugins") or [])
    reg = RegistrationConfig(**OmegaConf.to_container(cfg.registration, resolve=True))
    noise = Noise(**OmegaConf.to_container(cfg.noise, resolve=True))
    labellers: dict[str, Labeller] = {"gt": ground_truth_labels}
    scan_range = cfg.get("scan_range")
    if cfg.get("ckpt"):
        module, dm, _ckpt = load_checkpoint(cfg, "localize")
        labellers["pred"] = NetworkLabeller(module, dm.voxelizer, inference_precision(cfg), float(cfg.threshold))
        scan_range = scan_range or dm.point_cloud_range
    crop = RangeCrop(scan_range or FULL_RANGE)
    trajectories = synthetic_trajectories(cfg) if cfg.data.name == "synthetic" else posed_frame_trajectories(cfg)
    sources = list(labellers)
    tracks = {s: {i: [] for i in INPUTS} for s in sources}
    errors = {s: {i: [] for i in INPUTS} for s in sources}
    for n, traj in enumerate(trajectories):
        matcher = ScanMatcher(build_map(traj.map_frames, float(cfg.map.voxel), max_range=cfg.map.get("max_range")), reg)
        scans = [crop(f) for f in traj.frames]
        true = [f.pose for f in traj.frames]
        for src, labeller in labellers.items():
            labels = [labeller(f) for f in scans]
            for name, drop in INPUTS.items():
                pts = [f.points[keep_mask(lab, drop, f.num_points, f"scan {f.meta}")] for f, lab in zip(scans, labels)]
                tr = localize(matcher, pts, true, traj.start, traj.motion, noise, seed=int(cfg.seed) + n)
                e = track_errors(tr, float(cfg.success.max_translation), float(cfg.success.max_rotation))
                tracks[src][name].append(tr)
                errors[src][name].append(e)
        print(f"{traj.name}: " + " | ".join(f"{name} {errors['gt'][name][-1]['rmse_translation']:.3f} m"
                                           for name in INPUTS) + " (gt labels)", flush=True)
    summary = {s: {i: summarize(errors[s][i]) for i in INPUTS} for s in sources}
    out = output_dir(cfg.get("out_dir"), Path.cwd() / "localization")
    out.mkdir(parents=True, exist_ok=True)
    names = [t.name for t in trajectories]
    report = {"summary": summary, "trajectories": names, "per_trajectory": errors, "paper": PAPER_CLAIM,
              "registration": OmegaConf.to_container(cfg.registration, resolve=True),
              "noise": OmegaConf.to_container(cfg.noise, resolve=True), "scan_range": [float(v) for v in crop.range]}
    (out / "localization.json").write_text(json.dumps(report, indent=1))
    table = _table(summary, sources)
    md = (f"# Localization against a map without FG and DA ({len(trajectories)} trajectories)\n\n"
          f"Translation RMSE in the true ego frame (x forward, y left, z up) and yaw RMSE, mean over trajectories; "
          f"a trajectory fails when its translation RMSE exceeds {cfg.success.max_translation} m or its rotation RMSE "
          f"{cfg.success.max_rotation}°. Registration: small_gicp {reg.method} ({reg.voxel} m voxels); initial-guess "
          f"noise {noise.translation} m / {noise.yaw}°. The paper: {PAPER_CLAIM}.\n\n{table}\n")
    (out / "localization.md").write_text(md)
    for src in sources:
        _plot(out / f"trajectories_{src}.png", tracks[src], names, errors[src])
    print(table)
    print(f"wrote {out / 'localization.md'}, localization.json and trajectories_*.png")
    return report


@hydra.main(version_base="1.3", config_path="../conf", config_name="localize")
def _main(cfg: DictConfig) -> None:
    run(cfg)


def main() -> None:
    _main()


if __name__ == "__main__":
    main()
