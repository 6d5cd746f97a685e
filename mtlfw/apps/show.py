"""Draw a frame's labels in bird's-eye view, to check them by eye:

    python -m mtlfw.show index=3 out=frame.png                           # the synthetic world
    python -m mtlfw.show data=av2 data.root=/data/av2 split=val out=av2.png
    python -m mtlfw.show data=kitti data.root=/data/kitti split=val out=kitti.png
    python -m mtlfw.show data=semantickitti data.root=/data/semantickitti split=val out=sk.png
    python -m mtlfw.show data=nuscenes data.root=/data/nuscenes data.version=v1.0-mini split=val

Any data config (``data=...``, a mix, a plugin's) is read as training reads it; the frame is the
``index``-th of ``split`` as its reader gives it (uncropped, unaugmented). Writes one PNG with a
panel per label of the frame (every registered label it carries: FG, DA, GC, GH as a colour map,
IP as RGB, sem as a palette, ...), the ground-truth boxes drawn in every panel. ``viewer=rerun``
logs ``count`` frames from ``index`` on to a Rerun recording instead (``<out>.rrd``; in 3D, a
layer per label, the ego pose along the frame timeline where the data set has poses).
"""

from __future__ import annotations

from pathlib import Path

import hydra
from omegaconf import DictConfig, OmegaConf

from mtlfw.apps.common import build_datamodule, startup
from mtlfw.viz import BoxLayer, label_layers, render_bev


def show(cfg: DictConfig) -> Path:
    """Write the picture of ``cfg``'s frame; returns its path."""
    startup(cfg.get("plugins") or [])
    split = str(cfg.get("split") or "train")
    data = OmegaConf.to_container(cfg.data, resolve=True)
    if split != "train" and data.get(f"{split}_split") is not None and "train_split" in data:
        data["train_split"] = data[f"{split}_split"]  # only the split shown need exist (a copy with val alone)
    dm = build_datamodule(data)
    frames = {"train": dm.train_set, "val": dm.val_set, "test": dm.test_set}.get(split)
    if frames is None:
        raise SystemExit(f"show split={split}: {dm.name} has no such split (train, val, or test where it has one)")
    index = int(cfg.get("index", 0))
    if not 0 <= index < len(frames):
        raise SystemExit(f"show index={index}: the {split} split of {dm.name} has {len(frames)} frames")
    from mtlfw.data.labels import derive_labels

    labels = list(cfg.get("labels") or [])
    if cfg.get("viewer"):
        return _log_frames(cfg, frames, index, labels, dm.name)
    frame = derive_labels(frames[index], labels)
    e = float(cfg.extent)
    out = Path(cfg.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    render_bev(frame.points, label_layers(frame), [BoxLayer(frame.boxes, (255, 255, 255))], bounds=(-e, -e, e, e)).save(out)
    print(f"wrote {out} ({frame.num_points} points, {len(frame.boxes)} boxes, labels {sorted(frame.labels)})")
    return out


def _log_frames(cfg: DictConfig, frames, index: int, labels: list[str], name: str) -> Path:
    """``viewer=rerun``: frames ``index`` .. ``index + count - 1`` into a Rerun recording, a layer
    per label, the boxes, the ego pose where the data set gives one."""
    from mtlfw.apps.common import open_viewer
    from mtlfw.data.labels import derive_labels
    from mtlfw.viz import point_layer

    count = int(cfg.get("count") or 1)
    stop = min(len(frames), index + count)
    viewer = open_viewer(cfg, Path(cfg.out).with_suffix(".rrd"), "show")
    for i in range(index, stop):
        frame = derive_labels(frames[i], labels)
        layers = [point_layer("intensity", frame.points[:, 3])] if frame.points.shape[1] > 3 else []
        viewer.log_frame(i, frame.points, layers + label_layers(frame),
                         [("ground_truth", BoxLayer(frame.boxes, (255, 255, 255)))] if len(frame.boxes) else [], frame.pose)
    viewer.close()
    print(f"logged frames {index}..{stop - 1} of {name} to the Rerun recording {viewer.target}")
    return Path(viewer.target)


@hydra.main(version_base="1.3", config_path="../conf", config_name="show")
def _main(cfg: DictConfig) -> None:
    show(cfg)


def main() -> None:
    _main()


if __name__ == "__main__":
    main()
