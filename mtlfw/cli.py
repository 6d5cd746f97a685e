"""The ``mtlfw`` command: every app as a subcommand, with the app's own Hydra overrides.

    mtlfw train +task=all
    mtlfw evaluate ckpt=outputs/<date>/<time>/checkpoints/best.ckpt
    mtlfw study stl_vs_mtl preset=cpu

``mtlfw APP ARGS`` is ``python -m mtlfw.APP ARGS``.
"""

from __future__ import annotations

import importlib
import sys

#: subcommand -> (the module whose ``main`` runs it, what it does)
APPS = {
    "train": ("mtlfw.apps.train", "train any subset of tasks (+task=all: all six)"),
    "evaluate": ("mtlfw.apps.evaluate", "a checkpoint's metrics, as the paper reports them"),
    "predict": ("mtlfw.apps.predict", "a checkpoint's predictions per frame or scan file: arrays, records, pictures"),
    "export": ("mtlfw.apps.export", "a checkpoint's network as one graph (voxels -> head outputs): ONNX or torch.export"),
    "study": ("mtlfw.apps.study", "the paper's experiments (stl_vs_mtl, task_count, loss_weights, density, efficiency) and gradients"),
    "localize": ("mtlfw.apps.localize", "map-based localization with FG / DA removed"),
    "gt_database": ("mtlfw.apps.gt_database", "build the ground-truth sampling database of a data set"),
    "show": ("mtlfw.apps.show", "a frame's labels in BEV"),
    "stats": ("mtlfw.apps.stats", "box statistics of a data set (the anchor sizes)"),
    "params": ("mtlfw.apps.params", "parameters and output shapes of a model config"),
    "native": ("mtlfw.apps.native", "build the native CPU kernels ahead of first use, and report them"),
}


def usage() -> str:
    width = max(map(len, APPS))
    lines = ["usage: mtlfw APP [overrides ...]   (as python -m mtlfw.APP; APP --help: its config)", "", "apps:"]
    lines += [f"  {name:<{width}}  {what}" for name, (_, what) in APPS.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(usage())
        raise SystemExit(0 if argv else 2)
    name, rest = argv[0], argv[1:]
    if name not in APPS:
        raise SystemExit(f"mtlfw: unknown app {name!r}\n\n{usage()}")
    module = importlib.import_module(APPS[name][0])
    sys.argv = [f"mtlfw {name}", *rest]
    module.main()


if __name__ == "__main__":
    main()
