"""The paper's experiments as commands:

    python -m mtlfw.study efficiency                 # model size and FPS against the number of tasks
    python -m mtlfw.study efficiency preset=paper    # the paper's networks (0.1 m voxels, its BEV head)

``NAME`` may also be given as ``name=NAME``. Each study writes ``report.md``, ``report.json``
and its plots into ``study_dir`` (default ``outputs/study/<name>/<preset>``).
"""

from __future__ import annotations

import sys
from pathlib import Path

import hydra
from omegaconf import DictConfig

from mtlfw.apps.common import hydra_overrides, output_dir, startup


def run(cfg: DictConfig, overrides: list[str] | None = None) -> dict:
    import mtlfw.studies  # noqa: F401  (registers the built-in studies)
    from mtlfw.registry import STUDIES

    startup(cfg.get("plugins") or [])
    if cfg.name not in STUDIES:
        raise SystemExit(f"study: unknown study {cfg.name!r}; known: {', '.join(STUDIES.names())}")
    out = output_dir(cfg.get("study_dir"), Path.cwd() / "outputs" / "study" / str(cfg.name) / str(cfg.preset.name))
    study = STUDIES.get(cfg.name)(cfg, out, hydra_overrides() if overrides is None else overrides)
    return study.run()


@hydra.main(version_base="1.3", config_path="../conf", config_name="study")
def _main(cfg: DictConfig) -> None:
    report = run(cfg)
    failed = report.get("failed") or []
    if failed:  # the report is written and counts the others; the command says it is not whole
        raise SystemExit(f"study {cfg.name}: {len(failed)} job(s) failed: {', '.join(f['job'] for f in failed)} "
                         "(each with its error in the report)")


def main() -> None:
    # `python -m mtlfw.study NAME ...`: the study's name may come first, bare
    if len(sys.argv) > 1 and "=" not in sys.argv[1] and not sys.argv[1].startswith("-"):
        sys.argv[1] = f"name={sys.argv[1]}"
    _main()


if __name__ == "__main__":
    main()
