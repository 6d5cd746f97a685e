"""A Hydra sweeper that runs a given list of jobs (``hydra/sweeper=mtlfw_jobs``).

Hydra's basic sweeper runs the cartesian product of swept values; a study's jobs are a list
of networks that differ in more than one way (``+task=fg`` alone, ``+task=od model=lidarbev``,
``+task=[od,fg,...]``). This sweeper reads them from a JSON file,
``[{"name": ..., "overrides": [...]}, ...]``, and hands them to the configured launcher in one
batch, so ``hydra/launcher=joblib`` runs them in parallel and ``hydra/launcher=submitit_slurm``
sends them to a cluster, as for any multirun. Job ``name`` becomes its folder under
``hydra.sweep.dir``; overrides on the command line are added to every job.
"""

import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hydra.core.config_store import ConfigStore
from hydra.core.plugins import Plugins
from hydra.plugins.sweeper import Sweeper
from omegaconf import OmegaConf

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")


@dataclass
class JobListSweeperConf:
    _target_: str = "hydra_plugins.mtlfw_job_list.JobListSweeper"
    jobs_file: str = "???"


# Hydra imports this module from a file, outside sys.modules: no postponed annotations here
ConfigStore.instance().store(group="hydra/sweeper", name="mtlfw_jobs", node=JobListSweeperConf, provider="mtlfw")


def read_jobs(path: str | Path) -> list[dict[str, Any]]:
    """The jobs of a jobs file, checked: each a unique folder-safe ``name`` and a list of ``overrides``."""
    path = Path(path)
    try:
        jobs = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ValueError(f"hydra.sweeper.jobs_file={path}: cannot read a JSON list of jobs ({e})") from None
    if not isinstance(jobs, list) or not all(isinstance(j, dict) and {"name", "overrides"} <= set(j) for j in jobs):
        raise ValueError(f"hydra.sweeper.jobs_file={path}: expected [{{\"name\": ..., \"overrides\": [...]}}, ...]")
    names = [str(j["name"]) for j in jobs]
    bad = [n for n in names if not _NAME.match(n)]
    if bad:
        raise ValueError(f"hydra.sweeper.jobs_file={path}: job name(s) {bad} are not folder names (letters, digits, _ . -)")
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"hydra.sweeper.jobs_file={path}: job name(s) {dup} appear more than once")
    return jobs


class JobListSweeper(Sweeper):
    def __init__(self, jobs_file: str) -> None:
        self.jobs_file = jobs_file
        self.config = self.launcher = self.hydra_context = None

    def setup(self, *, hydra_context, task_function, config) -> None:
        self.config, self.hydra_context = config, hydra_context
        self.launcher = Plugins.instance().instantiate_launcher(hydra_context=hydra_context, task_function=task_function,
                                                                config=config)

    def sweep(self, arguments: list[str]) -> Any:
        jobs = read_jobs(self.jobs_file)
        sweep_dir = Path(self.config.hydra.sweep.dir)
        sweep_dir.mkdir(parents=True, exist_ok=True)
        OmegaConf.save(self.config, sweep_dir / "multirun.yaml")
        if not jobs:
            return []
        batch = [[*arguments, *map(str, j["overrides"]), f"hydra.sweep.subdir={j['name']}"] for j in jobs]
        results = self.launcher.launch(batch, initial_job_idx=0)
        for r in results:
            _ = r.return_value  # a job that raised re-raises here, as with the basic sweeper
        return [results]
