"""Export a checkpoint's network for other runtimes:

    python -m mtlfw.export ckpt=outputs/<date>/<time>/checkpoints/best.ckpt      # best.onnx beside it
    python -m mtlfw.export ckpt=... out=model.onnx check=false
    python -m mtlfw.export ckpt=... format=torch_export                          # best.pt2 beside it

``format=onnx``: one ONNX graph from one frame's voxels (``features`` (N, C) float32, ``indices``
(N, 4) int64, N dynamic) to every head's raw outputs, the kernel maps computed inside it
(:mod:`mtlfw.inference.export`); the file's metadata names the voxel size, range, features and
classes the pre- and post-steps need. ``check=true`` (default) runs the file on onnxruntime on
two scans of different sizes and reports each output's largest difference to PyTorch; beyond
``tolerance`` it stops with an error. Needs ``pip install 'mtlfw[export]'`` (onnx, onnxruntime).

``format=torch_export``: a ``torch.export`` program (``.pt2``) with the same inputs and
outputs, its sparse convolutions on mtlfw's native kernels as custom operators (load it with
:func:`mtlfw.inference.export.load_program`, or ``import mtlfw.ops`` then
``torch.export.load``); the check runs the saved file against the eager network. No extra
needed.
"""

from __future__ import annotations

import json
from pathlib import Path

import hydra
import numpy as np
from omegaconf import DictConfig

#: formats this command writes
FORMATS = {"onnx": ".onnx", "torch_export": ".pt2"}


def example_scans(predictor, seed: int = 0) -> list[np.ndarray]:
    """Two scans of uniform points in the checkpoint's range (20000 and 14000 points): the
    trace's example and a second size for the check."""
    rng = np.random.default_rng(seed)
    r = predictor.point_cloud_range
    c = predictor.in_channels or 4
    out = []
    for n in (20000, 14000):
        pts = rng.uniform(r[:3], r[3:], (n, 3))
        out.append(np.concatenate([pts, rng.uniform(0, 1, (n, c - 3))], axis=1).astype(np.float32))
    return out


def export(cfg: DictConfig) -> Path:
    from mtlfw.apps.predict import _predictor
    from mtlfw.inference.export import check_onnx, check_program, export_onnx, export_program

    fmt = str(cfg.format)
    if fmt not in FORMATS:
        raise SystemExit(f"export: format={fmt!r}: expected one of {', '.join(FORMATS)}")
    predictor, ckpt = _predictor(cfg, "fp32", "export")
    out = Path(cfg.out) if cfg.get("out") else ckpt.with_suffix(FORMATS[fmt])
    scans = example_scans(predictor)
    write, check, runtime = ((export_onnx, check_onnx, "onnxruntime") if fmt == "onnx"
                             else (export_program, check_program, "the torch.export program"))
    try:
        names = write(predictor, out, scans[0])
    except ImportError as e:
        raise SystemExit(f"export: {e}") from None
    except (ValueError, TypeError) as e:
        raise SystemExit(f"export: {ckpt}: {e}") from None
    print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB): inputs features, indices; outputs {', '.join(names)}")
    if cfg.check:
        diffs = check(predictor, out, scans)
        worst = max(diffs.values())
        print(f"{runtime} against PyTorch, largest difference per output: "
              + json.dumps({k: float(f"{v:.3g}") for k, v in diffs.items()}))
        if worst > float(cfg.tolerance):
            raise SystemExit(f"export: {out}: {runtime} differs from PyTorch by {worst:.3g} (> tolerance "
                             f"{cfg.tolerance}) on {max(diffs, key=diffs.get)}")
    return out


@hydra.main(version_base="1.3", config_path="../conf", config_name="export")
def _main(cfg: DictConfig) -> None:
    export(cfg)


def main() -> None:
    _main()


if __name__ == "__main__":
    main()
