"""Draw a frame's labels in bird's-eye view, to check them by eye:

    python -m mtlfw.show --source synthetic --seed 3 --out frame.png
    python -m mtlfw.show --source av2 --root /data/av2 --index 0 --out av2.png
    python -m mtlfw.show --source kitti --root /data/kitti --split val --index 0 --out kitti.png
    python -m mtlfw.show --source semantickitti --root /data/semantickitti --split val --out sk.png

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
    ap.add_argument("--source", choices=["synthetic", "av2", "kitti", "semantickitti"], default="synthetic")
    ap.add_argument("--seed", type=int, default=0, help="synthetic world seed")
    ap.add_argument("--beams", type=int, default=64)
    ap.add_argument("--root", type=Path, help="the data set's root (Argoverse 2: the folder with sensor/ or a log folder)")
    ap.add_argument("--split", default=None, help="the split to read (kitti: train / val / testing; semantickitti: "
                                                  "train / val / test)")
    ap.add_argument("--index", type=int, default=0, help="frame index within the split")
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
        if args.root is None:
            ap.error(f"--root is required for --source {args.source}")
        frame = _reader(args.source, args.root, args.split)[args.index]
    from mtlfw.data.labels import derive_labels

    frame = derive_labels(frame, args.labels)
    e = args.extent
    render_bev(frame.points, label_layers(frame), [BoxLayer(frame.boxes, (255, 255, 255))], bounds=(-e, -e, e, e)).save(args.out)
    print(f"wrote {args.out} ({frame.num_points} points, {len(frame.boxes)} boxes, labels {sorted(frame.labels)})")


def _reader(source: str, root: Path, split: str | None):
    if source == "av2":
        from mtlfw.data.av2 import AV2Dataset

        return AV2Dataset(root, split)
    if source == "kitti":
        from mtlfw.data.kitti import KITTIDataset

        return KITTIDataset(root, split or "train")
    from mtlfw.data.semantickitti import SemanticKITTIDataset

    return SemanticKITTIDataset(root, split or "train")


if __name__ == "__main__":
    main()
