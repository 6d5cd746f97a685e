"""Draw a frame's labels in bird's-eye view, to check them by eye.

    python -m mtlfw.data.show --source synthetic --seed 3 --out frame.png
    python -m mtlfw.data.show --source av2 --root ../shared/data/av2 --index 0 --out av2.png

Writes one PNG with four panels (FG, DA, GC, GH as a colour map), ground-truth boxes drawn
in every panel (and predicted boxes, when given, in yellow).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from PIL import Image, ImageDraw

from mtlfw.data.frame import Frame
from mtlfw.ops.boxes import box_corners_bev


def _viridis(v: np.ndarray) -> np.ndarray:
    anchors = np.array([[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], float)
    v = np.clip(v, 0, 1) * (len(anchors) - 1)
    i = np.minimum(v.astype(int), len(anchors) - 2)
    f = (v - i)[:, None]
    return (anchors[i] * (1 - f) + anchors[i + 1] * f).astype(np.uint8)


def render_bev(frame: Frame, extent: float = 60.0, px_per_m: float = 6.0, pred_boxes: np.ndarray | None = None) -> Image.Image:
    """A 2x2 panel image; each panel covers [-extent, extent]^2 metres around the ego (x up)."""
    size = int(2 * extent * px_per_m)
    pts = frame.points
    u = ((extent - pts[:, 1]) * px_per_m).astype(int)  # image column: y to the left
    v = ((extent - pts[:, 0]) * px_per_m).astype(int)  # image row: x forward is up
    ok = (u >= 0) & (u < size) & (v >= 0) & (v < size)
    grey = np.array([90, 90, 90], np.uint8)
    panels = []
    for name in ("fg", "da", "gc", "gh"):
        img = np.zeros((size, size, 3), np.uint8)
        lab = frame.labels.get(name)
        if lab is None:
            col = np.tile(grey, (pts.shape[0], 1))
        elif name == "gh":
            lo, hi = np.nanpercentile(lab, 1), np.nanpercentile(lab, 99)
            col = _viridis((lab - lo) / max(hi - lo, 1e-6))
            col[~np.isfinite(lab)] = grey
        else:
            on = {"fg": (255, 80, 60), "da": (60, 200, 255), "gc": (120, 220, 80)}[name]
            col = np.tile(grey, (pts.shape[0], 1))
            col[lab == 1] = on
            col[lab < 0] = (160, 0, 160)
        img[v[ok], u[ok]] = col[ok]
        im = Image.fromarray(img)
        draw = ImageDraw.Draw(im)
        for boxes, colour in ((frame.boxes, (255, 255, 255)), (pred_boxes, (255, 220, 0))):
            if boxes is None or len(boxes) == 0:
                continue
            for poly in box_corners_bev(torch.as_tensor(np.asarray(boxes, np.float64))).numpy():
                xy = [((extent - py) * px_per_m, (extent - px) * px_per_m) for px, py in poly]
                draw.polygon(xy, outline=colour)
                draw.line([xy[0], xy[3]], fill=(255, 0, 0))  # front edge
        title = {"fg": "FG foreground", "da": "DA drivable area", "gc": "GC ground", "gh": "GH ground height"}[name]
        draw.text((6, 6), title, fill=(255, 255, 255))
        if name == "gh" and lab is not None:
            draw.text((6, 20), f"{lo:.2f} .. {hi:.2f} m", fill=(255, 255, 255))
        panels.append(im)
    out = Image.new("RGB", (2 * size + 4, 2 * size + 4), (40, 40, 40))
    for i, p in enumerate(panels):
        out.paste(p, ((i % 2) * (size + 4), (i // 2) * (size + 4)))
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description="BEV picture of a frame coloured by label")
    ap.add_argument("--source", choices=["synthetic", "av2"], default="synthetic")
    ap.add_argument("--seed", type=int, default=0, help="synthetic world seed")
    ap.add_argument("--beams", type=int, default=64)
    ap.add_argument("--root", type=Path, help="Argoverse 2 root (folder with sensor/) or a log folder")
    ap.add_argument("--index", type=int, default=0, help="sweep index for av2")
    ap.add_argument("--extent", type=float, default=60.0)
    ap.add_argument("--out", type=Path, default=Path("frame.png"))
    args = ap.parse_args(argv)
    if args.source == "synthetic":
        from mtlfw.data.synthetic import generate_frame

        frame = generate_frame(args.seed, beams=args.beams)
    else:
        from mtlfw.data.av2 import AV2Dataset

        if args.root is None:
            ap.error("--root is required for --source av2")
        frame = AV2Dataset(args.root)[args.index]
    render_bev(frame, extent=args.extent).save(args.out)
    print(f"wrote {args.out} ({frame.num_points} points, {len(frame.boxes)} boxes)")


if __name__ == "__main__":
    main()
