"""Write a checkpoint's predictions per frame of the validation split:

    python -m mtlfw.predict ckpt=outputs/<date>/<time>/checkpoints/best.ckpt

For each frame: ``frame_XXXXX.npz`` (points, per-point predictions of every point head, and
predicted boxes / scores / labels of a detection head), ``frame_XXXXX.json`` (the boxes with
class names) and, with ``draw=true``, ``frame_XXXXX.png``: the BEV picture of the predictions
(FG/DA/GC at 0.5, GH as a colour map) with predicted boxes in yellow over the ground truth.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import hydra
import numpy as np
import torch
from omegaconf import DictConfig

import mtlfw.resolvers  # noqa: F401


def predict(cfg: DictConfig) -> Path:
    from mtlfw.data.batch import collate_frames
    from mtlfw.data.show import render_bev
    from mtlfw.evaluate import load_checkpoint

    module, dm, ckpt = load_checkpoint(cfg, "predict")
    out_dir = Path(cfg.out_dir) if cfg.get("out_dir") else ckpt.parent / "predictions"
    out_dir.mkdir(parents=True, exist_ok=True)
    n = len(dm._val) if cfg.max_frames is None else min(len(dm._val), int(cfg.max_frames))
    for i in range(n):
        frame = dm._val[i]
        batch = collate_frames([frame], dm.voxelizer)
        with torch.no_grad():
            preds = module.model.predict(batch)
        arrays: dict[str, np.ndarray] = {"points": frame.points}
        labels: dict[str, np.ndarray] = {}
        boxes = None
        record: dict = {"frame": i, "meta": {k: v for k, v in frame.meta.items() if isinstance(v, (int, float, str))}}
        for task, p in preds.items():
            if isinstance(p, list):  # detection: one dict per frame
                d = {k: v.cpu().numpy() for k, v in p[0].items()}
                boxes = d["boxes"]
                arrays.update({f"{task}_{k}": v for k, v in d.items()})
                record[task] = [{"box": b.tolist(), "score": float(s), "class": frame.class_names[int(c)]}
                                for b, s, c in zip(d["boxes"], d["scores"], d["labels"])]
            else:
                v = p.cpu().numpy()
                arrays[f"pred_{task}"] = v
                if task in ("fg", "da", "gc"):
                    labels[task] = np.where(np.isfinite(v), v >= 0.5, -1).astype(np.int8)
                elif task == "gh":
                    labels[task] = v.astype(np.float32)
        np.savez_compressed(out_dir / f"frame_{i:05d}.npz", **arrays)
        (out_dir / f"frame_{i:05d}.json").write_text(json.dumps(record, indent=1))
        if cfg.draw:
            shown = replace(frame, labels=labels) if labels else frame
            render_bev(shown, pred_boxes=boxes).save(out_dir / f"frame_{i:05d}.png")
    print(f"wrote predictions for {n} frames to {out_dir}")
    return out_dir


@hydra.main(version_base="1.3", config_path="conf", config_name="predict")
def main(cfg: DictConfig) -> None:
    predict(cfg)


if __name__ == "__main__":
    main()
