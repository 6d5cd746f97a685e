"""Draw a frame's labels in bird's-eye view, to check them by eye:

    python -m mtlfw.show --source synthetic --seed 3 --out frame.png
    python -m mtlfw.show --source av2 --root ../shared/data/av2 --index 0 --out av2.png

Writes one PNG with a panel per label of the frame (every registered label it carries:
FG, DA, GC, GH as a colour map, IP as RGB, ...), ground-truth boxes drawn in every panel.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from mtlfw.apps.common import startup
from mtlfw.viz import BoxLayer, label_layers, render_bev


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description="BEV picture of a frame coloured by label")
    ap.add_argument("--source", choices=["synthetic", "av2"], default="synthetic")
    ap.add_argument("--seed", type=int, default=0, help="synthetic world seed")
    ap.add_argument("--beams", type=int, default=64)
    ap.add_argument("--root", type=Path, help="Argoverse 2 root (folder with sensor/) or a log folder")
    ap.add_argument("--index", type=int, default=0, help="sweep index for av2")
    ap.add_argument("--extent", type=float, default=60.0, help="half-width of the picture in metres, around the ego")
    ap.add_argument("--labels", nargs="*", default=[], help="also derive these registered labels (e.g. a plugin's)")
    ap.add_argument("--plugins", nargs="*", default=[], help="plugin modules to import first")
    ap.add_argument("--out", type=Path, default=Path("frame.png"))
    args = ap.parse_args(argv)
    startup(args.plugins)
    if args.source == "synthetic":
        from mtlfw.data.synthetic import generate_frame

        frame = generate_frame(args.seed, beams=args.beams)
    else:
        from mtlfw.data.av2 import AV2Dataset

        if args.root is None:
            ap.error("--root is required for --source av2")
        frame = AV2Dataset(args.root)[args.index]
    from mtlfw.data.labels import derive_labels

    frame = derive_labels(frame, args.labels)
    e = args.extent
    render_bev(frame.points, label_layers(frame), [BoxLayer(frame.boxes, (255, 255, 255))], bounds=(-e, -e, e, e)).save(args.out)
    print(f"wrote {args.out} ({frame.num_points} points, {len(frame.boxes)} boxes, labels {sorted(frame.labels)})")


if __name__ == "__main__":
    main()
