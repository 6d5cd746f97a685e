"""Write a checkpoint's predictions per frame of the validation split (``split=test``: the data
set's test split, e.g. KITTI's unlabelled ``testing/`` frames with ``data.test_split=testing``):

    python -m mtlfw.predict ckpt=outputs/<date>/<time>/checkpoints/best.ckpt

For each frame: ``frame_XXXXX.npz`` (the points and every head's exported arrays),
``frame_XXXXX.json`` (each head's record, e.g. the boxes with class names) and, with
``draw=true``, ``frame_XXXXX.png``: one BEV panel per point-wise head's prediction, over the
configured range, with the ground-truth boxes in white and each detection head's boxes (with
their scores) in yellow on every panel. What a task writes and draws, its head says
(:meth:`mtlfw.heads.base.Head.export`).
"""

from __future__ import annotations

import json
from pathlib import Path

import hydra
import numpy as np
import torch
from omegaconf import DictConfig

from mtlfw.apps.common import autocast, inference_precision, load_checkpoint
from mtlfw.files import atomic_path, is_disk_full, write_text
from mtlfw.viz import BoxLayer, render_bev


def predict(cfg: DictConfig) -> Path:
    from mtlfw.data.batch import collate_frames

    precision = inference_precision(cfg)
    module, dm, ckpt = load_checkpoint(cfg, "predict")
    out_dir = Path(cfg.out_dir) if cfg.get("out_dir") else ckpt.parent / "predictions"
    out_dir.mkdir(parents=True, exist_ok=True)
    split = str(cfg.get("split") or "val")
    if split not in ("val", "test"):
        raise SystemExit(f"predict: split={split!r}: expected val or test (the data set's test split)")
    try:
        frames = dm.dataset(split)
    except ValueError as e:
        raise SystemExit(f"predict: {e}") from None
    n = len(frames) if cfg.max_frames is None else min(len(frames), int(cfg.max_frames))
    pcr = dm.point_cloud_range
    for i in range(n):
        frame = frames[i]
        batch = collate_frames([frame], dm.voxelizer)
        with torch.no_grad(), autocast(precision):
            preds = module.model.predict(batch)
        arrays: dict[str, np.ndarray] = {"points": frame.points}
        record: dict = {"frame": i, "meta": {k: v for k, v in frame.meta.items() if isinstance(v, (int, float, str))}}
        point_layers, box_layers = [], [BoxLayer(frame.boxes, (255, 255, 255))]
        for task, p in preds.items():
            ex = module.model.heads[task].export(p, batch, 0, task)
            arrays.update(ex.arrays)
            if ex.record is not None:
                record[task] = ex.record
            point_layers += ex.points
            box_layers += ex.boxes
        img = None
        if cfg.draw:
            img = render_bev(frame.points, point_layers, box_layers, bounds=(pcr[0], pcr[1], pcr[3], pcr[4]),
                             px_per_m=float(cfg.get("px_per_m", 6.0)))
        try:
            _write_frame(out_dir / f"frame_{i:05d}", arrays, record, img)
        except OSError as e:
            if not is_disk_full(e):
                raise
            raise SystemExit(f"predict: no space left on the device of {out_dir} while writing frame {i}: frames "
                             f"0..{i - 1} of {n} are written (each file whole), frame {i} and later are not") from None
    print(f"wrote predictions for {n} frames to {out_dir}")
    return out_dir


def _write_frame(stem: Path, arrays: dict[str, np.ndarray], record: dict, img) -> None:
    """A frame's ``.npz``, ``.json`` and (``img``) ``.png``, each written whole or not at all
    (:func:`mtlfw.files.atomic_path`): a kill or a full disk never leaves a torn file."""
    with atomic_path(stem.with_suffix(".npz")) as tmp:
        np.savez_compressed(tmp, **arrays)
    write_text(stem.with_suffix(".json"), json.dumps(record, indent=1))
    if img is not None:
        with atomic_path(stem.with_suffix(".png")) as tmp:
            img.save(tmp)


@hydra.main(version_base="1.3", config_path="../conf", config_name="predict")
def _main(cfg: DictConfig) -> None:
    predict(cfg)


def main() -> None:
    _main()


if __name__ == "__main__":
    main()
