"""What the training studies share: their networks trained as one Hydra multirun into a pool of
jobs that a rerun reuses, evaluated on held-out frames, aggregated over seeds.

A *job* is one training run of ``python -m mtlfw.train``: a label (its task set, e.g.
``fg-gh``) and its overrides; its folder under the pool is ``<label>-<hash of the overrides>``,
so the same network asked for by two studies (or twice by one) is trained once, and a network
whose overrides change is a new job. A job counts as trained only while the config it was
trained with (its ``.hydra/config.yaml``) is the one its overrides compose to now: one trained
before a default changed (a head's layer, a schedule) is trained again, saying what changed.
:meth:`JobPool.run` launches every job that has not finished, in one multirun through
:mod:`hydra_plugins.mtlfw_job_list` and the configured launcher; a job interrupted part-way
resumes from its ``last.ckpt``; a failed job is kept with its error for the report and the
other jobs still count.
"""

from __future__ import annotations

import hashlib
import json
import math
import shutil
import subprocess
import sys
import uuid
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from mtlfw.apps.common import child_env
from mtlfw.heads.base import Headline
from mtlfw.studies.base import Study

EVAL_VERSION = 1  # bump when the cached evaluations must be recomputed


@dataclass(frozen=True)
class Job:
    label: str
    overrides: tuple[str, ...]

    @property
    def name(self) -> str:
        digest = hashlib.sha1(json.dumps(list(self.overrides)).encode()).hexdigest()[:8]
        return f"{self.label}-{digest}"


class JobPool:
    """Training jobs under ``root`` (one folder each), run as Hydra multiruns with ``launcher``
    overrides (e.g. ``hydra/launcher=joblib``)."""

    #: settings of a job's config that do not change the network it trains (the pool resumes an
    #: interrupted job with resume=last)
    RUN_ONLY = ("resume",)

    def __init__(self, root: Path, launcher: Sequence[str] = ()) -> None:
        self.root, self.launcher = Path(root), list(launcher)
        self.last_failure: str | None = None  # why the last multirun stopped early, if it did
        self._changes: dict[Job, list[str]] = {}

    def folder(self, job: Job) -> Path:
        return self.root / job.name

    def record(self, job: Job) -> dict | None:
        """The job's ``metrics.json`` (status ok or failed), or None if it never finished."""
        try:
            return json.loads((self.folder(job) / "metrics.json").read_text())
        except (OSError, ValueError):
            return None

    def finished(self, job: Job) -> bool:
        """The job trained to the end, with the config its overrides compose to now."""
        rec = self.record(job)
        return (rec is not None and rec.get("status") == "ok" and (self.folder(job) / "checkpoints" / "best.ckpt").is_file()
                and not self.changes(job))

    def changes(self, job: Job) -> list[str]:
        """How the config ``job`` was trained with differs from the one its overrides (and the
        launcher's non-Hydra ones) compose to now, one ``key: then -> now`` per setting (unresolved,
        as Hydra stores it, so ``${cpu_precision:}`` is the same setting on every machine); [] when
        they agree or the job has not started."""
        if job not in self._changes:
            stored = self.folder(job) / ".hydra" / "config.yaml"
            if not self.folder(job).exists():
                return []
            if not stored.is_file():
                self._changes[job] = [f"its config {stored} is missing"]
            else:
                from omegaconf import OmegaConf

                from mtlfw.studies.base import compose_train

                extra = [o for o in self.launcher if not o.startswith("hydra")]
                now = OmegaConf.to_container(compose_train([*job.overrides, *extra]), resolve=False)
                then = OmegaConf.to_container(OmegaConf.load(stored), resolve=False)
                self._changes[job] = [f"{k}: {then_v} -> {now_v}" for k, then_v, now_v in _differences(then, now)
                                      if k not in self.RUN_ONLY]
        return self._changes[job]

    def error(self, job: Job) -> str:
        """Why a job has no result: its recorded error, or that it did not finish."""
        rec = self.record(job)
        if rec is not None and rec.get("status") != "ok":
            return str(rec.get("error", "failed"))
        if self.last_failure:
            return f"did not finish: {self.last_failure}"
        return "did not finish (killed, or the multirun stopped before it; see its train.log)"

    def held(self, job: Job) -> dict | None:
        """The lock record of the live process that trains ``job`` now (another study, or an
        earlier one's multirun), or None (:mod:`mtlfw.run_lock`)."""
        from mtlfw.run_lock import holder_alive, read_holder

        rec = read_holder(self.folder(job))
        return rec if rec and holder_alive(rec) else None

    def wait_for(self, jobs: Sequence[Job], poll_s: float = 2.0) -> None:
        """Wait until no live process holds any of ``jobs``' folders, saying which and by whom."""
        import time

        from mtlfw.run_lock import describe

        busy = {j: rec for j in jobs if (rec := self.held(j))}
        for j, rec in busy.items():
            print(f"study: job {j.name} is being trained by {describe(rec)}: waiting for it", flush=True)
        while busy:
            time.sleep(poll_s)
            busy = {j: rec for j, rec in busy.items() if self.held(j)}

    def run(self, jobs: Sequence[Job]) -> list[Job]:
        """Train the jobs that have not finished, as one multirun; return those launched. A job
        another live process trains (its folder locked) is waited for first, then counted as
        that process left it."""
        jobs = list(dict.fromkeys(jobs))
        self.wait_for(jobs)
        todo = [j for j in jobs if not self.finished(j)]
        if not todo:
            return []
        self.root.mkdir(parents=True, exist_ok=True)
        entries = []
        for j in todo:
            folder = self.folder(j)
            extra = []
            if changed := self.changes(j):
                shown = "; ".join(changed[:6]) + (f"; and {len(changed) - 6} more" if len(changed) > 6 else "")
                print(f"study: job {j.name} was trained with other settings than its overrides give now ({shown}): "
                      "training it afresh", flush=True)
                shutil.rmtree(folder)
            elif (folder / "checkpoints" / "last.ckpt").is_file():
                extra = ["resume=last"]  # an interrupted (or failed) run goes on from its last epoch
            elif folder.exists():
                shutil.rmtree(folder)  # a run that left no checkpoint starts afresh
            entries.append({"name": j.name, "overrides": [*j.overrides, *extra]})
        jobs_file = self.root / f".jobs-{uuid.uuid4().hex[:8]}.json"
        jobs_file.write_text(json.dumps(entries, indent=1))
        cmd = [sys.executable, "-m", "mtlfw.train", "-m", "hydra/sweeper=mtlfw_jobs", f"hydra.sweeper.jobs_file={jobs_file}",
               f"hydra.sweep.dir={self.root}", *self.launcher]
        log_path = jobs_file.with_name(f"multirun-{jobs_file.stem.split('-')[-1]}.log")
        print(f"study: training {len(todo)} job(s) in {self.root}: {', '.join(j.name for j in todo)} (log: {log_path.name})",
              flush=True)
        tail: list[str] = []
        try:  # the multirun's output goes to the console and to its log; failed jobs are recorded per job
            with log_path.open("w") as log, subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                                             text=True, bufsize=1, env=child_env()) as proc:
                for line in proc.stdout:
                    sys.stdout.write(line)
                    log.write(line)
                    tail = [*tail[-40:], line.rstrip()]
            rc = proc.returncode
        finally:
            jobs_file.unlink(missing_ok=True)
            self._changes.clear()  # the relaunched jobs were trained with the config of now
        self.last_failure = None
        if rc != 0 and not all(self.record(j) for j in todo):  # the multirun itself stopped (not a job's own failure)
            said = [t for t in tail if t and not t.startswith(("Set the environment variable", "[", " "))]
            self.last_failure = f"the multirun exited with code {rc} ({said[-1] if said else 'no message'}; {log_path})"
        return todo


def _differences(then: Any, now: Any, key: str = "") -> list[tuple[str, Any, Any]]:
    """(dotted key, value then, value now) of every setting in which two config trees differ
    (``<unset>`` where one lacks it)."""
    if isinstance(then, dict) and isinstance(now, dict):
        return [d for k in sorted(set(then) | set(now), key=str)
                for d in _differences(then.get(k, "<unset>"), now.get(k, "<unset>"), f"{key}.{k}" if key else str(k))]
    return [] if then == now else [(key, then, now)]


def aggregate(per_seed: Sequence[Mapping[str, Mapping[str, float]]]) -> dict[str, dict[str, dict[str, float]]]:
    """Per task and metric, mean, std (sample, 0 for one seed) and n over the seeds' results."""
    out: dict[str, dict[str, dict[str, float]]] = {}
    for res in per_seed:
        for t, m in res.items():
            for k, v in m.items():
                out.setdefault(t, {}).setdefault(k, []).append(float(v))  # type: ignore[arg-type]
    for t, m in out.items():
        for k, vals in list(m.items()):
            vals = [v for v in vals if not math.isnan(v)]  # type: ignore[union-attr]
            n = len(vals)
            mean = sum(vals) / n if n else float("nan")
            std = math.sqrt(sum((v - mean) ** 2 for v in vals) / (n - 1)) if n > 1 else 0.0
            m[k] = {"mean": mean, "std": std, "n": n}
    return out


def fmt_stat(s: Mapping[str, float] | None, scale: float = 1.0, digits: int = 3) -> str:
    """``mean`` (one seed) or ``mean ± std`` (several)."""
    if s is None or s.get("n", 0) == 0 or math.isnan(s["mean"]):
        return "-"
    if s["n"] > 1:
        return f"{s['mean'] * scale:.{digits}f} ± {s['std'] * scale:.{digits}f}"
    return f"{s['mean'] * scale:.{digits}f}"


class TrainingStudy(Study):
    """A study whose networks are trained: networks are named sets of jobs (one per seed),
    trained together by :meth:`train`, evaluated on ``cfg.split`` by :meth:`results`."""

    def __init__(self, cfg, out: Path, overrides: Sequence[str] = ()) -> None:
        super().__init__(cfg, out, overrides)
        self.tasks = [str(t) for t in cfg.tasks]
        self._task_configs = self.task_configs()
        unknown = [t for t in self.tasks if t not in self._task_configs]
        if unknown:
            raise SystemExit(f"study {self.name}: tasks {unknown} have no task config; known tasks: {sorted(self._task_configs)} "
                             "(a plugin's task: add it to task_configs)")
        root = Path(cfg.jobs_dir) if cfg.get("jobs_dir") else Path.cwd() / "outputs" / "study" / "jobs"
        self.pool = JobPool(root, list(map(str, cfg.launcher)))
        self.seeds = int(cfg.seeds)
        if self.seeds < 1:
            raise SystemExit(f"study {self.name}: seeds={self.seeds}; expected 1 or more")
        self.split = str(cfg.split)
        if self.split not in ("val", "test"):
            raise SystemExit(f"study {self.name}: split={self.split!r}; expected test (held out) or val")
        if self.split == "test" and not (cfg.data.get("test_frames") or cfg.data.get("test_split")):
            raise SystemExit(f"study {self.name}: the data ({cfg.data.get('name')}) has no test split to report on: set "
                             "data.test_frames (synthetic) or data.test_split (Argoverse 2), or report on split=val")
        self.launched: list[Job] = []
        self._columns: dict[str, list[Headline]] = {}  # per task, as its head gives them (from the evaluations)

    # --- networks and their jobs ---

    def task_configs(self) -> dict[str, str]:
        """Each task's ``+task`` config: ``task_configs`` where given (a plugin's task, whose config
        lives on its own search path, is named there), else the built-in task config of its name."""
        from mtlfw.conf import __path__ as conf_path

        names = {p.stem: p.stem for d in conf_path for p in (Path(d) / "task").glob("*.yaml")}
        names.update({str(k): str(v) for k, v in self.cfg.task_configs.items()})
        return names

    def label(self, tasks: Sequence[str]) -> str:
        return "-".join(t for t in self.tasks if t in tasks)

    def task_overrides(self, tasks: Sequence[str]) -> list[str]:
        """The overrides of the network for ``tasks``: its ``+task`` configs, and for a single
        task its ``single`` overrides (e.g. LidarBEV for OD)."""
        names = [self._task_configs[t] for t in self.tasks if t in tasks]
        if len(names) == 1:
            return [f"+task={names[0]}", *[str(o) for o in self.cfg.single.get(tasks[0], [])]]
        return [f"+task=[{','.join(names)}]"]

    def network(self, tasks: Sequence[str], extra: Sequence[str] = (), label: str | None = None) -> list[Job]:
        """The jobs (one per seed) of the network for ``tasks`` with ``extra`` overrides."""
        base = [*self.task_overrides(tasks), *map(str, extra), *self.network_overrides(), *map(str, self.cfg.preset.get("train", []))]
        if self.cfg.get("plugins"):
            base.append(f"plugins=[{','.join(map(str, self.cfg.plugins))}]")
        name = label or self.label(tasks)
        return [Job(name, tuple(base + ([f"seed={s}"] if s else []))) for s in range(self.seeds)]

    def train(self, networks: Mapping[str, Sequence[Job]]) -> None:
        """Train every job of these networks not finished yet, in one multirun."""
        self.launched += self.pool.run([j for jobs in networks.values() for j in jobs])

    # --- their results ---

    def evaluate(self, job: Job, data: Mapping[str, Any] | None = None, split: str | None = None) -> dict | None:
        """The job's best checkpoint evaluated on ``split`` (default ``cfg.split``) with the data
        updates ``data``; cached in the job's folder, so a rerun reads it. None if the job has
        no result."""
        from mtlfw.apps.common import inference_precision
        from mtlfw.apps.evaluate import evaluate_run

        if not self.pool.finished(job):
            return None
        split = split or self.split
        precision = inference_precision(self.cfg)
        data = dict(data or {})
        key = json.dumps({"v": EVAL_VERSION, "split": split, "data": data, "precision": precision}, sort_keys=True)
        cache = self.pool.folder(job) / "eval" / f"{hashlib.sha1(key.encode()).hexdigest()[:12]}.json"
        if cache.is_file():
            rec = json.loads(cache.read_text())
            if rec.get("key") == key:
                self._remember_columns(rec)
                return rec["results"]
        results, heads = evaluate_run(self.pool.folder(job) / "checkpoints" / "best.ckpt", split, data, precision,
                                      plugins=list(self.cfg.get("plugins") or []))
        rec = {"key": key, "results": results,
               "columns": {t: [vars(replace(c, label=c.label or c.key)) for c in h.columns(results[t])]
                           for t, h in heads.items() if t in results}}
        cache.parent.mkdir(parents=True, exist_ok=True)
        cache.write_text(json.dumps(rec, indent=1))
        self._remember_columns(rec)
        return results

    def _remember_columns(self, rec: dict) -> None:
        for t, cols in rec.get("columns", {}).items():
            if len(cols) >= len(self._columns.get(t, [])):
                self._columns[t] = [Headline(**c) for c in cols]

    def columns(self, task: str) -> list[Headline]:
        """The task's report columns (as its head gives them), known once a network with it is evaluated."""
        return self._columns.get(task, [])

    def results(self, jobs: Sequence[Job], data: Mapping[str, Any] | None = None) -> dict | None:
        """The network's results over its seeds (:func:`aggregate`), None if no seed has one."""
        per_seed = [r for r in (self.evaluate(j, data) for j in jobs) if r is not None]
        return aggregate(per_seed) if per_seed else None

    def val_score(self, jobs: Sequence[Job]) -> float | None:
        """The mean ``val/score`` of the network's seeds (what a grid search chooses by)."""
        vals = [float(r["metrics"]["val/score"]) for r in (self.pool.record(j) for j in jobs)
                if r and r.get("status") == "ok" and "val/score" in r.get("metrics", {})]
        return sum(vals) / len(vals) if vals else None

    def failures(self, networks: Mapping[str, Sequence[Job]]) -> list[dict[str, str]]:
        """Every job of these networks without a result: network, job folder and why."""
        return [{"network": n, "job": j.name, "error": self.pool.error(j)} for n, jobs in networks.items() for j in jobs
                if not self.pool.finished(j)]

    def job_info(self, networks: Mapping[str, Sequence[Job]]) -> dict[str, Any]:
        return {n: {"jobs": [j.name for j in jobs], "overrides": list(jobs[0].overrides)} for n, jobs in networks.items()}

    def write_training_report(self, report: dict, markdown: str, networks: Mapping[str, Sequence[Job]]) -> None:
        """Add the jobs, the failed ones by name and what this run launched, then write."""
        failed = list({f["job"]: f for f in self.failures(networks)}.values())
        # in place: the study returns the report it wrote, failed jobs included
        report.update({"seeds": self.seeds, "split": self.split, "jobs_dir": str(self.pool.root),
                       "networks_jobs": self.job_info(networks), "failed": failed,
                       "launched": [j.name for j in self.launched]})
        unique = {j.name for jobs in networks.values() for j in jobs}
        spread = "" if self.seeds == 1 else ", mean ± std"
        tail = [(f"\nJobs: {len(unique)} in {self.pool.root} ({self.seeds} seed(s) per network{spread}); trained by this "
                 f"run: {len(self.launched)}.")]
        if failed:
            tail.append(f"\n**{len(failed)} job(s) failed** (their rows are left out; the rest count):\n")
            tail += [f"- {f['network']}: `{f['job']}`: {f['error']}" for f in failed]
        self.write(report, markdown + "\n".join(tail) + "\n")


def stat_cell(results: Mapping | None, task: str, col: Headline) -> str:
    if results is None:
        return "-"
    return fmt_stat(results.get(task, {}).get(col.key), col.scale)


def mean_of(results: Mapping | None, task: str, key: str) -> float | None:
    if results is None:
        return None
    s = results.get(task, {}).get(key)
    return None if s is None or s["n"] == 0 or math.isnan(s["mean"]) else float(s["mean"])


def verdict(a: dict | None, b: dict | None, task: str, col) -> str:
    """Whether network ``a`` is better than ``b`` on ``col`` beyond their seeds' spread: "better",
    "worse" or "within noise" (the difference no larger than the two stds added); "one seed" when
    either has no spread to compare with."""
    sa, sb = (r.get(task, {}).get(col.key) if r else None for r in (a, b))
    if not sa or not sb or sa["n"] == 0 or sb["n"] == 0 or math.isnan(sa["mean"]) or math.isnan(sb["mean"]):
        return "-"
    d = sa["mean"] - sb["mean"]
    if sa["n"] < 2 or sb["n"] < 2:
        return "one seed"
    if abs(d) <= (sa["std"] + sb["std"]) * (1 + 1e-9):  # equal up to float rounding counts as within
        return "within noise"
    return "better" if (d > 0) == col.higher else "worse"


def relative_change(value: float | None, reference: float | None, higher: bool) -> float | None:
    """How much better ``value`` is than ``reference``, in % of it (positive: better)."""
    if value is None or reference is None or reference == 0:
        return None
    return (value - reference) / abs(reference) * 100.0 * (1 if higher else -1)


#: how much worse than its reference a network may be and still count as competitive, in % (the
#: paper's "within 1 %": ``stl_vs_mtl``, ``task_count`` at every number of tasks, ``loss_weights``)
WITHIN_PERCENT = 1.0


def agrees(rel: float | None, noise: str) -> bool:
    """Whether a change of ``rel`` % against the reference (positive: better; None: undefined;
    ``noise`` its :func:`verdict`) is competitive: at most :data:`WITHIN_PERCENT` % worse, or
    better, or within the seeds' spread."""
    return (rel is not None and rel >= -WITHIN_PERCENT) or noise in ("better", "within noise")


def against(results: Mapping, method: str, reference: str, cols: Mapping) -> list[tuple[str, float, str]]:
    """Per task with a result in both: (TASK, the change of ``method`` against ``reference`` in %,
    positive better, and its :func:`verdict`)."""
    out = []
    for t, c in cols.items():
        rel = relative_change(mean_of(results.get(method), t, c.key), mean_of(results.get(reference), t, c.key), c.higher)
        if rel is not None:
            out.append((t.upper(), rel, verdict(results[method], results[reference], t, c)))
    return out
