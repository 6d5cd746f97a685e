"""What every study shares: its config and directory, the networks' composition from the train
config, and its report (``report.md``, ``report.json``, PNG plots)."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

#: command-line overrides a study hands on to every network it composes
FORWARDED = ("data",)


def compose_train(overrides: Sequence[str], hydra_config: bool = False) -> DictConfig:
    """The train config with ``overrides``, as ``python -m mtlfw.train`` would compose it
    (``hydra_config``: with its ``hydra`` node, e.g. a search's sweeper params)."""
    from hydra import compose, initialize_config_module
    from hydra.core.global_hydra import GlobalHydra

    if GlobalHydra.instance().is_initialized():
        return compose("train", overrides=list(overrides), return_hydra_config=hydra_config)
    with initialize_config_module("mtlfw.conf", version_base="1.3"):
        return compose("train", overrides=list(overrides), return_hydra_config=hydra_config)


def time_inference(models: dict, batches: dict, precision: str, reps: int) -> dict[str, float]:
    """Seconds per frame of each model's eval-mode inference with decoding (``predict``) over its
    batches of one frame, every model timed in the same interleaved rounds (median of ``reps``)."""
    import torch

    from mtlfw.apps.common import autocast
    from mtlfw.timing import interleaved

    def infer(key):
        def fn():
            with torch.no_grad(), autocast(precision):
                for b in batches[key]:
                    models[key].predict(b)
        return fn

    secs = interleaved({k: infer(k) for k in models}, reps)
    return {k: secs[k] / max(len(batches[k]), 1) for k in models}


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    lines = ["| " + " | ".join(map(str, header)) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(map(str, r)) + " |" for r in rows]
    return "\n".join(lines)


def line_plot(path: Path, xs: Sequence[float], series: dict[str, Sequence[float]], xlabel: str, ylabel: str,
              title: str, reference: tuple[str, float] | None = None) -> None:
    """Lines of ``series`` against ``xs`` (None: a missing point), with an optional horizontal
    ``reference`` (label, value), e.g. the single-task network."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 4))
    for (label, ys), marker in zip(series.items(), "os^vDx*"):
        ax.plot(xs, [float("nan") if y is None else y for y in ys], marker=marker, label=label)
    if reference is not None:
        ax.axhline(reference[1], color="grey", linestyle="--", label=reference[0])
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.set_xticks(list(xs))
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def panel_plot(path: Path, xs: Sequence[float], panels: dict[str, tuple[str, Sequence[float | None]]], xlabel: str,
               title: str) -> None:
    """One panel per metric (title -> (y label, values against ``xs``)), side by side."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = max(len(panels), 1)
    fig, axes = plt.subplots(1, n, figsize=(3.2 * n, 3.4), squeeze=False)
    for ax, (name, (ylabel, ys)) in zip(axes[0], panels.items()):
        ax.plot(xs, [float("nan") if y is None else y for y in ys], marker="o")
        ax.set_title(name)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.set_xticks(list(xs))
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


class Study:
    """One of the paper's experiments as a command; ``run`` writes the report into ``out``."""

    name = "study"

    def __init__(self, cfg: DictConfig, out: Path, overrides: Sequence[str] = ()) -> None:
        self.cfg, self.out = cfg, Path(out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.forwarded = [o for o in overrides if o.lstrip("+~").split("=")[0].split(".")[0] in FORWARDED]

    @staticmethod
    def container(node) -> Any:
        return OmegaConf.to_container(node, resolve=True)

    def network_overrides(self) -> list[str]:
        """The preset's overrides, then the command line's data ones."""
        return [*self.cfg.preset.overrides, *self.forwarded]

    def write(self, report: dict, markdown: str) -> None:
        report = {"study": self.name, "preset": self.cfg.preset.name, **report}
        (self.out / "report.json").write_text(json.dumps(report, indent=1))
        (self.out / "report.md").write_text(markdown)
        print(markdown)
        print(f"wrote {self.out / 'report.md'} and report.json")

    def run(self) -> dict:  # pragma: no cover - every study defines it
        raise NotImplementedError
