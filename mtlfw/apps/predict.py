"""Write a checkpoint's predictions per frame of the validation split (``split=test``: the data
set's test split, e.g. KITTI's unlabelled ``testing/`` frames with ``data.test_split=testing``),
or per scan file of a folder (``input=<dir>``: ``.bin``, ``.npy``, ``.feather``, ``.pcd``; read
by :mod:`mtlfw.data.scans`, ``scan.*`` says how):

    python -m mtlfw.predict ckpt=outputs/<date>/<time>/checkpoints/best.ckpt
    python -m mtlfw.predict ckpt=... input=path/to/velodyne scan.z_offset=1.73

For each frame: ``frame_XXXXX.npz`` (the points in range and every head's exported arrays; a
scan's files are named after it and add ``input_index``, each point's row in the file),
``frame_XXXXX.json`` (each head's record, e.g. the boxes with class names) and, with
``draw=true``, ``frame_XXXXX.png``: one BEV panel per point-wise head's prediction, over the
configured range, with the ground-truth boxes in white and each detection head's boxes (with
their scores) in yellow on every panel. What a task writes and draws, its head says
(:meth:`mtlfw.heads.base.Head.export`).
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import hydra
import numpy as np
import torch
from omegaconf import DictConfig

from mtlfw.apps.common import inference_precision, load_checkpoint, open_viewer
from mtlfw.files import atomic_path, is_disk_full, write_text
from mtlfw.inference import Predictor
from mtlfw.viz import BoxLayer, point_layer, render_bev

log = logging.getLogger("mtlfw.predict")


def predict(cfg: DictConfig) -> Path:
    """Predict every frame (``data=...``, ``split``) or every scan file (``input=<dir or file>``)
    and write each one's files; the folder written to."""
    precision = inference_precision(cfg)
    if cfg.get("input"):
        predictor, ckpt = _predictor(cfg, precision)
        items = _scan_items(cfg, predictor)
    else:
        module, dm, ckpt = load_checkpoint(cfg, "predict")
        predictor = Predictor(module.model, module.data_spec, module.hparams["model"], precision=precision)
        items = _frame_items(cfg, dm)
    out_dir = Path(cfg.out_dir) if cfg.get("out_dir") else ckpt.parent / "predictions"
    out_dir.mkdir(parents=True, exist_ok=True)
    pcr = predictor.point_cloud_range
    kind = "scans" if cfg.get("input") else "frames"
    viewer = open_viewer(cfg, out_dir / "predictions.rrd", "predict")  # rerun.out, else this
    n = 0
    for n, (stem, points, gt_boxes, record, arrays, pose) in enumerate(items, start=1):
        arrays = {"points": points.cpu().numpy(), **arrays}
        point_layers, box_layers = [], [BoxLayer(gt_boxes, (255, 255, 255))]
        named_boxes = [("ground_truth", box_layers[0])] if len(gt_boxes) else []
        if points.shape[0]:
            batch, preds = predictor.run([points])
            for task, p in preds.items():
                ex = predictor.model.heads[task].export(p, batch, 0, task)
                arrays.update(ex.arrays)
                if ex.record is not None:
                    record[task] = ex.record
                point_layers += ex.points
                box_layers += ex.boxes
                named_boxes += [(task if len(ex.boxes) == 1 else f"{task}_{i}", b) for i, b in enumerate(ex.boxes)]
        if viewer is not None:
            scan = [point_layer("intensity", arrays["points"][:, 3])] if arrays["points"].shape[1] > 3 else []
            viewer.log_frame(n - 1, arrays["points"], scan + point_layers, named_boxes, pose)
        img = None
        if cfg.draw:
            img = render_bev(arrays["points"], point_layers, box_layers, bounds=(pcr[0], pcr[1], pcr[3], pcr[4]),
                             px_per_m=float(cfg.get("px_per_m", 6.0)))
        try:
            _write_frame(out_dir / stem, arrays, record, img)
        except OSError as e:
            if not is_disk_full(e):
                raise
            raise SystemExit(f"predict: no space left on the device of {out_dir} while writing {stem}: the "
                             f"{n - 1} {kind} before it are written (each file whole), {stem} and later are not") from None
    if viewer is not None:
        viewer.close()
        print(f"logged {n} {kind} to the Rerun recording {viewer.target}"
              + (f" (rerun {viewer.out} opens it)" if viewer.out else ""))
    print(f"wrote predictions for {n} {kind} to {out_dir}")
    return out_dir


def _predictor(cfg: DictConfig, precision: str, command: str = "predict") -> tuple[Predictor, Path]:
    """The checkpoint's :class:`Predictor`, without the data module (and without Lightning)."""
    from mtlfw.checkpoint import CheckpointError
    from mtlfw.registry import PluginError, RegistryError

    ckpt = Path(cfg.ckpt)
    try:
        return Predictor.from_checkpoint(ckpt, precision=precision, plugins=list(cfg.get("plugins") or [])), ckpt
    except (CheckpointError, RegistryError, PluginError, ValueError) as e:
        raise SystemExit(f"{command}: {e}") from None


def _frame_items(cfg: DictConfig, dm):
    """(name, points, ground-truth boxes, record, extra arrays, pose) of each frame of the data set's split."""
    split = str(cfg.get("split") or "val")
    if split not in ("val", "test"):
        raise SystemExit(f"predict: split={split!r}: expected val or test (the data set's test split)")
    try:
        frames = dm.dataset(split)
    except ValueError as e:
        raise SystemExit(f"predict: {e}") from None
    n = len(frames) if cfg.max_frames is None else min(len(frames), int(cfg.max_frames))
    for i in range(n):
        frame = frames[i]
        record = {"frame": i, "meta": {k: v for k, v in frame.meta.items() if isinstance(v, (int, float, str))}}
        yield (f"frame_{i:05d}", torch.from_numpy(np.ascontiguousarray(frame.points, dtype=np.float32)), frame.boxes,
               record, {}, frame.pose)


def _scan_items(cfg: DictConfig, predictor: Predictor):
    """(name, points in range, no boxes, record, {input_index}, no pose) of each scan file of ``cfg.input``:
    read (:mod:`mtlfw.data.scans`), checked and cropped to the checkpoint's range as the
    :class:`Predictor` does; ``input_index`` maps each written point to its row in the file."""
    from mtlfw.data.scans import ScanFormat, list_scans, read_scan, scan_name

    try:
        files = list_scans(cfg.input)
        fmt = ScanFormat(**dict(cfg.get("scan") or {}))
    except (OSError, ValueError, TypeError) as e:
        raise SystemExit(f"predict: input={cfg.input}: {e}") from None
    if cfg.max_frames is not None:
        files = files[: int(cfg.max_frames)]
    features = predictor.in_channels or 4
    for f in files:
        try:
            pts = predictor.as_points(read_scan(f, fmt, features), str(f))
        except (OSError, ValueError, TypeError, ImportError) as e:
            raise SystemExit(f"predict: {e}") from None
        keep = predictor.in_range(pts)
        record = {"scan": str(f), "points": int(pts.shape[0]), "points_in_range": int(keep.sum())}
        if features >= 4 and pts.shape[0] and float(pts[:, 3].max()) > 1.0 + 1e-6:
            log.warning("%s: intensity up to %.1f, but mtlfw's scale is [0, 1]: set scan.intensity_scale "
                        "(e.g. 0.00392 for 0-255)", f, float(pts[:, 3].max()))
        yield scan_name(f), pts[keep], np.zeros((0, 7), np.float32), record, {
            "input_index": np.flatnonzero(keep.cpu().numpy())}, None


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
