"""The ``gradients`` study: why a task loses in the shared network. The jointly trained network
(``stl_vs_mtl``'s, from the job pool) at its best checkpoint, on ``gradients.batches`` training
batches: each task's gradient of its weighted loss with respect to the shared backbone's
parameters, per batch; the cosine between every two tasks' gradients, each task's cosine with the
sum of the others' (negative: the rest of the network pulls the shared layers the other way),
and each task's share of the summed gradient's norm (a task with a small share barely moves the
shared layers), over all shared parameters and per backbone stage.

Gradient conflict is the explanation the multi-task literature offers first (PCGrad, CAGrad,
Nash-MTL measure and remove it); this measures how much of it there is, here.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import torch
from torch import Tensor

from mtlfw.studies.base import markdown_table
from mtlfw.studies.training import TrainingStudy


def task_gradients(losses: Mapping[str, Tensor], params: Sequence[Tensor]) -> dict[str, list[Tensor]]:
    """Each loss's gradient with respect to ``params`` (zeros where a loss does not reach one)."""
    out = {}
    for t, loss in losses.items():
        gs = torch.autograd.grad(loss, params, retain_graph=True, allow_unused=True)
        out[t] = [torch.zeros_like(p) if g is None else g.detach().float() for g, p in zip(gs, params, strict=True)]
    return out


def cosine(a: Sequence[Tensor], b: Sequence[Tensor]) -> float:
    """Cosine between two gradients given as lists of tensors (nan where either is zero)."""
    dot = sum(float((x * y).sum()) for x, y in zip(a, b, strict=True))
    na = math.sqrt(sum(float((x * x).sum()) for x in a))
    nb = math.sqrt(sum(float((y * y).sum()) for y in b))
    return dot / (na * nb) if na > 0 and nb > 0 else float("nan")


def conflict_stats(grads: Mapping[str, Sequence[Tensor]]) -> dict:
    """For one batch: the pairwise cosines, each task's cosine with the sum of the others', and
    each task's gradient norm over the summed gradient's norm."""
    tasks = list(grads)
    total = [sum(gs) for gs in zip(*grads.values(), strict=True)]
    norm_total = math.sqrt(sum(float((x * x).sum()) for x in total))
    pair = {f"{a}-{b}": cosine(grads[a], grads[b]) for i, a in enumerate(tasks) for b in tasks[i + 1:]}
    rest = {t: cosine(grads[t], [s - g for s, g in zip(total, grads[t], strict=True)]) for t in tasks}
    share = {t: math.sqrt(sum(float((x * x).sum()) for x in grads[t])) / norm_total if norm_total > 0 else float("nan")
             for t in tasks}
    return {"pairs": pair, "vs_rest": rest, "norm_share": share}


def _cell(v: float | None, fmt: str = "+.3f") -> str:
    """A table cell: "-" where the task does not reach these parameters (nan)."""
    return "-" if v is None or math.isnan(v) else format(v, fmt)


def _no_nan(v):
    """``v`` with every nan replaced by None (JSON has no nan)."""
    if isinstance(v, dict):
        return {k: _no_nan(x) for k, x in v.items()}
    return None if isinstance(v, float) and math.isnan(v) else v


def _mean(xs: Sequence[float]) -> float:
    xs = [x for x in xs if not math.isnan(x)]
    return sum(xs) / len(xs) if xs else float("nan")


def _stages(backbone: torch.nn.Module) -> dict[str, list[Tensor]]:
    """The backbone's trainable parameters by top-level child (its stages), and all of them."""
    stages: dict[str, list[Tensor]] = {}
    for name, p in backbone.named_parameters():
        if p.requires_grad:
            stages.setdefault(name.split(".")[0], []).append(p)
    return {"all shared": [p for ps in stages.values() for p in ps], **stages}


def measure(module, batches, stages: Mapping[str, Sequence[Tensor]]) -> dict[str, list[dict]]:
    """Per stage, :func:`conflict_stats` of every batch (training mode: BatchNorm on the batch, as in
    a training step; no parameter changes)."""
    weights = module.balancer.weights()
    out: dict[str, list[dict]] = {s: [] for s in stages}
    index = {id(p): i for i, p in enumerate(stages["all shared"])}
    module.train()
    for batch in batches:
        outputs = module.model(batch)
        losses = {t: weights.get(t, 1.0) * v for t, v in module.model.losses(outputs, batch).items()}
        grads = task_gradients(losses, stages["all shared"])
        for s, ps in stages.items():
            out[s].append(conflict_stats({t: [g[index[id(p)]] for p in ps] for t, g in grads.items()}))
    return out


class Gradients(TrainingStudy):
    name = "gradients"

    def run(self) -> dict:
        from mtlfw.apps.evaluate import load_run

        net = "MTL (all tasks)"
        networks = {net: self.network(self.tasks)}
        self.train(networks)
        n_batches = int(self.cfg.gradients.batches)
        per_stage: dict[str, list[dict]] = {}
        for job in networks[net]:
            if not self.pool.finished(job):
                continue
            module, dm = load_run(self.pool.folder(job) / "checkpoints" / "best.ckpt",
                                  plugins=list(self.cfg.get("plugins") or []))
            torch.manual_seed(0)
            batches = []
            for b in dm.train_dataloader():
                if b.voxels.features.shape[0]:
                    batches.append(b)
                if len(batches) >= n_batches:
                    break
            for s, stats in measure(module, batches, _stages(module.model.backbone)).items():
                per_stage.setdefault(s, []).extend(stats)
        tasks = list(self.tasks)
        summary = {}
        for s, stats in per_stage.items():
            summary[s] = {
                "vs_rest": {t: _mean([b["vs_rest"].get(t, float("nan")) for b in stats]) for t in tasks},
                "negative_share": {t: _mean([float(b["vs_rest"][t] < 0) for b in stats
                                             if not math.isnan(b["vs_rest"].get(t, math.nan))]) for t in tasks},
                "norm_share": {t: _mean([b["norm_share"].get(t, float("nan")) for b in stats]) for t in tasks},
                "pairs": {p: _mean([b["pairs"][p] for b in stats]) for p in stats[0]["pairs"]} if stats else {},
                "batches": len(stats)}
        md = [(f"# Task gradients on the shared backbone\n\nThe {len(tasks)}-task network at its best checkpoint "
              f"({self.seeds} seed(s)), {n_batches} training batches each: every task's gradient of its weighted loss "
              "on the backbone's parameters. Cosine with the rest: with the sum of the other tasks' gradients "
              "(negative: pulled the other way); norm share: the task's gradient norm over the summed gradient's.\n")]
        if "all shared" in summary:
            a = summary["all shared"]
            md.append("## All shared parameters\n\n" + markdown_table(
                ["task", "cosine with the rest", "batches where negative", "norm share"],
                [[t.upper(), _cell(a['vs_rest'][t]), f"{100 * a['negative_share'][t]:.0f} %", _cell(a['norm_share'][t], ".3f")]
                 for t in tasks]) + "\n")
            md.append("## Pairwise cosines (all shared parameters)\n\n" + markdown_table(
                ["", *(t.upper() for t in tasks)],
                [[a_.upper(), *("" if a_ == b_ else _cell(a['pairs'].get(f'{a_}-{b_}', a['pairs'].get(f'{b_}-{a_}')))
                                for b_ in tasks)] for a_ in tasks]) + "\n")
            md.append("## Cosine with the rest, per backbone stage\n\n" + markdown_table(
                ["stage", *(t.upper() for t in tasks)],
                [[s, *(_cell(v['vs_rest'][t]) for t in tasks)] for s, v in summary.items() if s != "all shared"])
                + "\n")
        report = {"summary": _no_nan(summary)}
        self.write_training_report(report, "\n".join(md), networks)
        return report
