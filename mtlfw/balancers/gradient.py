"""Gradient-aggregating balancers: the training step takes each task's gradient on the shared
part of the network and the balancer weighs them.

The weights come from the Gramian ``G = J J^T`` of the task gradients (``J``: one row per task,
the gradient of its prior-weighted loss), through torchjd's weightings (UPGrad, PCGrad, CAGrad,
IMTL-G, Aligned-MTL, MGDA, Nash-MTL: ``pip install mtlfw[balancers]``) or our GradNorm; the update
is ``J^T w``. Every one of these methods is a function of the Gramian, so under DDP the ranks
average their (m x m) Gramians and all compute the same weights and keep the same state.

Two levels (``level``):

- ``features`` (default, the cheap way; Sener & Koltun's MGDA-UB bound, torchjd's
  ``mtl_backward`` without the Jacobian through the backbone): ``J`` is the gradient of each
  task's loss with respect to the features the backbone hands the heads (the decoder's per-voxel
  features, the BEV map). Each task costs a backward pass through its head only; the backbone
  is backpropagated once, with the aggregated feature gradient.
- ``parameters``: ``J`` is the gradient with respect to the backbone's parameters, as the
  methods' papers define it; one backward pass through the backbone per task.

Either way the training step hands Lightning one scalar whose gradient is the aggregated one
(:func:`aggregate`), so gradient clipping, accumulation, bf16 autocast and DDP's gradient
synchronisation work as for a loss-combining balancer.
"""

from __future__ import annotations

import warnings
from abc import abstractmethod
from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import Tensor, nn

from mtlfw.balancers import Balancer, _check_tasks, mean_where_present, stack_losses
from mtlfw.balancers.adaptive import adam_step
from mtlfw.registry import BALANCERS

LEVELS = ("features", "parameters")


class GradientBalancer(Balancer):
    """A balancer that weighs per-task gradients. A subclass writes :meth:`weigh`: the weights
    of the present tasks' gradient rows from their Gramian (and their losses).

    ``weights``: priors ``w_t``; the rows of ``J`` are the gradients of ``w_t L_t`` (the config's
    tuned weights reach the method as the tasks' scales). The effective weight of task t (logged)
    is ``w_t`` times the method's weight at the last step.
    """

    kind = "gradient"

    def __init__(self, tasks: Sequence[str], weights: Mapping[str, float] | None = None, level: str = "features",
                 name: str = "gradient") -> None:
        super().__init__()
        if level not in LEVELS:
            raise ValueError(f"{name} balancer: level must be one of {LEVELS}, got {level!r}")
        self.level = level
        self.tasks = list(tasks)
        self.w = _check_tasks(weights or dict.fromkeys(tasks, 1.0), self.tasks, name)
        self.register_buffer("prior", torch.tensor([self.w[t] for t in self.tasks], dtype=torch.float64))
        self.register_buffer("last", torch.ones(len(self.tasks), dtype=torch.float64))  # the method's weights
        self.register_buffer("steps", torch.tensor(0, dtype=torch.long))  # weighings done (seeds, schedules)

    @abstractmethod
    def weigh(self, gramian: Tensor, present: list[int], losses: Tensor) -> Tensor:
        """(k,) weights of the k present tasks' rows (indices ``present`` into :attr:`tasks`),
        from their (k, k) float64 Gramian and their (k,) losses."""

    def task_weights(self, gramian: Tensor, losses: Mapping[str, Tensor]) -> Tensor:
        """The weights of the rows of ``J`` (tasks in :attr:`tasks` order, those in ``losses``),
        from the (k, k) Gramian of this rank; state moves (training only)."""
        vals, mask = stack_losses(self.tasks, losses, type(self).__name__)
        m = len(self.tasks)
        present = [i for i in range(m) if mask[i]]
        full = torch.zeros(m, m, dtype=torch.float64)
        idx = torch.tensor(present, dtype=torch.long)
        full[idx[:, None], idx[None, :]] = gramian.detach().double().cpu()
        pair = mask[:, None] & mask[None, :]
        # one collective: the Gramian's entries over the ranks that have both tasks, the losses over
        # the ranks that have each
        mean, _ = mean_where_present(self.reduce, torch.cat([full.flatten(), vals]), torch.cat([pair.flatten(), mask]),
                                     self.prior.device)
        g = mean[:m * m].view(m, m)[idx[:, None], idx[None, :]]
        v_all = mean[m * m:]
        if not bool(torch.isfinite(g).all()):
            raise FloatingPointError(f"{type(self).__name__}: the task gradients' Gramian is not finite ({g.tolist()})")
        w = self.weigh(g, present, v_all[idx]).detach().double().cpu()
        if w.shape != (len(present),) or not bool(torch.isfinite(w).all()):
            raise FloatingPointError(f"{type(self).__name__}: weights {w.tolist()} for tasks "
                                     f"{[self.tasks[i] for i in present]}: expected {len(present)} finite numbers")
        if self.updating():
            self.steps += 1
        self.last.copy_(torch.zeros_like(self.last).index_copy_(0, idx, w))
        return w

    def combine(self, losses: Mapping[str, Tensor]) -> Tensor:
        """The losses weighted as the last step weighed their gradients (logged; not backpropagated)."""
        return sum(float(self.prior[self.tasks.index(t)] * self.last[self.tasks.index(t)]) * l
                   for t, l in losses.items())  # type: ignore[return-value]

    def weights(self) -> dict[str, float]:
        return {t: float(self.prior[i] * self.last[i]) for i, t in enumerate(self.tasks)}


def _torchjd():
    try:
        import torchjd.aggregation as agg
    except ImportError as e:
        raise ImportError(f"this balancer uses torchjd ({e}): pip install 'mtlfw[balancers]'") from None
    return agg


class TorchJDBalancer(GradientBalancer):
    """A torchjd weighting of the Gramian (``method``: the name of the torchjd Weighting class;
    ``options``: its arguments). Random weightings (PCGrad's task order) draw from a generator
    seeded by the step number, so runs repeat and resume bitwise."""

    method: str = ""
    reference: str = ""
    registry_name: str = ""

    def __init__(self, tasks: Sequence[str], weights: Mapping[str, float] | None = None, level: str = "features",
                 **options: Any) -> None:
        name = type(self).__name__
        super().__init__(tasks, weights, level, name=self.registry_name or name)
        agg = _torchjd()
        try:
            self.weighting = getattr(agg, self.method)(**options)
        except ImportError as e:  # a solver torchjd needs (quadprog, cvxpy)
            raise ImportError(f"{self.registry_name} balancer: {e} (pip install 'mtlfw[balancers]')") from None
        except TypeError as e:
            raise TypeError(f"{self.registry_name} balancer: bad options {options}: {e}") from None

    def weigh(self, gramian: Tensor, present: list[int], losses: Tensor) -> Tensor:
        if len(present) == 1:
            return torch.ones(1, dtype=torch.float64)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(1_000_003 * int(self.steps) + 17)
            return self.weighting(gramian.float()).double()


def _gramian_method(key: str, cls_name: str, ref: str, doc: str, **defaults: Any) -> type[TorchJDBalancer]:
    def __init__(self, tasks: Sequence[str], weights: Mapping[str, float] | None = None, level: str = "features",
                 **options: Any) -> None:
        TorchJDBalancer.__init__(self, tasks, weights, level, **{**defaults, **options})

    cls = type(key.title().replace("_", ""), (TorchJDBalancer,),
               {"method": cls_name, "reference": ref, "registry_name": key, "__init__": __init__,
                "__doc__": f"{doc}\n\n    {ref}; torchjd's ``{cls_name}``.", "__module__": __name__})
    BALANCERS.register(key)(cls)
    return cls


UPGrad = _gramian_method("upgrad", "UPGradWeighting", "Quinton & Rey, 'Jacobian Descent for Multi-Objective Optimization', 2024",
                         "UPGrad: the mean of each task gradient projected onto the dual cone of all of them (no task's loss "
                         "increases to first order)")
PCGrad = _gramian_method("pcgrad", "PCGradWeighting", "Yu et al., 'Gradient Surgery for Multi-Task Learning', NeurIPS 2020",
                         "PCGrad: each task gradient with its conflicting components (against the others, in random order) "
                         "projected away, summed")
CAGrad = _gramian_method("cagrad", "CAGradWeighting", "Liu et al., 'Conflict-Averse Gradient Descent for Multi-task Learning', "
                         "NeurIPS 2021", "CAGrad: the update within a ball (radius c times the mean gradient's norm) "
                         "around the mean gradient that raises the worst task's loss decrease", c=0.4)
IMTLG = _gramian_method("imtl", "IMTLGWeighting", "Liu et al., 'Towards Impartial Multi-task Learning', ICLR 2021",
                        "IMTL-G: the update whose projections onto every task gradient's direction are equal")
AlignedMTL = _gramian_method("aligned_mtl", "AlignedMTLWeighting", "Senushkin et al., 'Independent Component Alignment for "
                             "Multi-Task Learning', CVPR 2023", "Aligned-MTL: the task gradients made orthogonal with equal "
                             "norms (the Gramian's condition number 1), then summed")
MGDA = _gramian_method("mgda", "MGDAWeighting", "Désidéri 2012; Sener & Koltun, 'Multi-Task Learning as Multi-Objective "
                       "Optimization', NeurIPS 2018", "MGDA: the minimum-norm point of the task gradients' convex hull")


@BALANCERS.register("nash_mtl")
class NashMTL(GradientBalancer):
    """Nash-MTL (Navon et al., "Multi-Task Learning as a Bargaining Game", ICML 2022): the
    weights of the Nash bargaining solution, ``G alpha = 1 / alpha``, by torchjd's solver
    (cvxpy + ECOS), warm-started from the last step's ``alpha`` (a buffer: resumed runs continue
    from it); the update's norm is clipped to ``max_norm`` (0: not clipped) as in the paper.
    ``update_weights_every``: solve every n-th step, reuse the weights between."""

    def __init__(self, tasks: Sequence[str], weights: Mapping[str, float] | None = None, level: str = "features",
                 max_norm: float = 1.0, update_weights_every: int = 1, optim_niter: int = 20) -> None:
        super().__init__(tasks, weights, level, name="nash_mtl")
        agg = _torchjd()
        self.max_norm = float(max_norm)
        self.every = int(update_weights_every)
        self.optim_niter = int(optim_niter)
        if self.every < 1:
            raise ValueError(f"nash_mtl balancer: update_weights_every must be >= 1, got {update_weights_every}")
        self._agg = agg
        self._solvers: dict[tuple[int, ...], Any] = {}  # per set of present tasks (its problem is sized by it)
        self.register_buffer("alpha", torch.ones(len(self.tasks), dtype=torch.float64))
        try:
            self._solver(tuple(range(len(self.tasks))))
        except ImportError as e:
            raise ImportError(f"nash_mtl balancer: {e} (pip install 'mtlfw[balancers]')") from None

    def _solver(self, key: tuple[int, ...]):
        if key not in self._solvers:
            self._solvers[key] = self._agg.NashMTL(n_tasks=len(key), max_norm=0.0, update_weights_every=1,
                                                   optim_niter=self.optim_niter).weighting
        return self._solvers[key]

    def weigh(self, gramian: Tensor, present: list[int], losses: Tensor) -> Tensor:
        import numpy as np

        if len(present) == 1:
            return torch.ones(1, dtype=torch.float64)
        idx = torch.tensor(present)
        if int(self.steps) % self.every == 0 or not self.updating():
            solver = self._solver(tuple(present))
            solver.prvs_alpha = self.alpha[idx].numpy().astype(np.float32)
            evals, evecs = torch.linalg.eigh(gramian)  # a matrix whose Gramian is G (all the solver reads)
            root = evecs @ torch.diag(evals.clamp_min(0).sqrt()) @ evecs.T
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # cvxpy: "not DPP" on every solve
                a = solver(root.float()).double()
            if self.updating():
                self.alpha[idx] = a
        else:
            a = self.alpha[idx].clone()
        if self.max_norm > 0:
            norm = float(torch.sqrt(torch.clamp(a @ gramian @ a, min=0)))
            if norm > self.max_norm:
                a = a * (self.max_norm / norm)
        return a


@BALANCERS.register("gradnorm")
class GradNorm(GradientBalancer):
    """GradNorm (Chen et al., "GradNorm: Gradient Normalization for Adaptive Loss Balancing in
    Deep Multitask Networks", ICML 2018): learnt task weights ``a_t`` that bring each weighted
    gradient's norm ``G_t = a_t ||grad (w_t L_t)||`` to ``mean(G) * r_t^alpha`` (``r_t``: the task's
    loss relative to its first, over the mean of those), by Adam on
    ``sum_t |G_t - target_t|`` (the target held constant), renormalised to sum to the number of
    tasks. The norms are those of the level's gradients (the shared features by default, the
    paper's "last shared layer"). The weights, first losses and Adam state are buffers."""

    def __init__(self, tasks: Sequence[str], weights: Mapping[str, float] | None = None, level: str = "features",
                 alpha: float = 1.5, lr: float = 0.025) -> None:
        super().__init__(tasks, weights, level, name="gradnorm")
        self.alpha, self.lr = float(alpha), float(lr)
        m = len(self.tasks)
        self.register_buffer("a", torch.ones(m, dtype=torch.float64))
        self.register_buffer("first", torch.zeros(m, dtype=torch.float64))  # L_t(0), 0 = not seen
        self.register_buffer("adam_m", torch.zeros(m, dtype=torch.float64))
        self.register_buffer("adam_v", torch.zeros(m, dtype=torch.float64))
        self.register_buffer("adam_t", torch.tensor(0, dtype=torch.long))

    def weigh(self, gramian: Tensor, present: list[int], losses: Tensor) -> Tensor:
        idx = torch.tensor(present)
        a = self.a[idx].clone()
        if not self.updating():
            return a
        new = (self.first[idx] <= 0) & (losses > 0)
        self.first[idx] = torch.where(new, losses, self.first[idx])
        norms = torch.diagonal(gramian).clamp_min(0).sqrt()
        g = a * norms
        ratio = torch.where(self.first[idx] > 0, losses / self.first[idx].clamp_min(1e-30), torch.ones_like(losses))
        r = ratio / ratio.mean().clamp_min(1e-30)
        target = g.mean() * r.pow(self.alpha)
        grad = torch.zeros_like(self.a)
        grad[idx] = torch.sign(g - target) * norms
        self.adam_t += 1
        adam_step(self.a, grad, self.adam_m, self.adam_v, int(self.adam_t), self.lr)
        self.a.clamp_(min=1e-3)
        self.a[idx] *= len(present) / float(self.a[idx].sum())
        return a


# --- the training step's side: task gradients, their aggregation, one scalar for Lightning ---


def _substitute_features(feats: Any) -> tuple[Any, list[Tensor], list[Tensor]]:
    """``feats`` (a backbone's Features) with every tensor that carries a gradient replaced by a
    detached leaf: (the new Features, the originals, the leaves)."""
    import dataclasses

    from mtlfw.ops import SparseTensor

    originals, leaves, changes = [], [], {}
    for f in dataclasses.fields(feats):
        v = getattr(feats, f.name)
        t = v.features if isinstance(v, SparseTensor) else v
        if isinstance(t, Tensor) and t.requires_grad:
            leaf = t.detach().requires_grad_(True)
            originals.append(t)
            leaves.append(leaf)
            changes[f.name] = v.replace_feature(leaf) if isinstance(v, SparseTensor) else leaf
    if not leaves:
        raise RuntimeError("gradient balancer (level=features): the backbone's outputs carry no gradient")
    return dataclasses.replace(feats, **changes), originals, leaves


def task_losses(model: nn.Module, batch: Any, level: str) -> tuple[dict, dict[str, Tensor], dict[str, Any]]:
    """The forward pass of a gradient-aggregating step: (loss parts, losses, what
    :func:`aggregate` needs). ``features``: the heads run on detached copies of the features."""
    feats = model.backbone(batch)
    ctx: dict[str, Any] = {"level": level}
    if level == "features":
        feats, ctx["shared"], ctx["leaves"] = _substitute_features(feats)
    outputs = model.heads_forward(feats)
    parts = model.loss_parts(outputs, batch)
    losses = {t: model.heads[t].total_loss(p) for t, p in parts.items()}
    return parts, losses, ctx


def _task_gradient(model: nn.Module, balancer: GradientBalancer, losses: Mapping[str, Tensor], t: str, wrt: list[Tensor],
                   retain: bool, rows: list[Tensor], head_grads: dict) -> None:
    """Task ``t``'s gradient: its row of ``J`` (on ``wrt``) appended, its head's added up."""
    hp = [p for p in model.heads[t].parameters() if p.requires_grad]
    scaled = float(balancer.prior[balancer.tasks.index(t)]) * losses[t]
    gs = torch.autograd.grad(scaled, wrt + hp, retain_graph=retain, allow_unused=True)
    rows.append(torch.cat([(torch.zeros_like(x) if g is None else g).reshape(-1).float()
                           for g, x in zip(gs[:len(wrt)], wrt, strict=True)]))
    for p, g in zip(hp, gs[len(wrt):], strict=True):
        if g is not None:
            head_grads[p] = g if p not in head_grads else head_grads[p] + g


def aggregate(model: nn.Module, balancer: GradientBalancer, losses: Mapping[str, Tensor], ctx: Mapping[str, Any]) -> Tensor:
    """Each task's gradient of its prior-weighted loss on the shared part, their weights from the
    balancer, and one scalar whose gradient is the aggregated update: ``<features, J^T w>`` (the
    backbone backpropagated once) or ``<parameters, J^T w>``, plus ``<head parameters, their
    task's gradient>``. Runs outside autocast (backward passes and the Gramian in full precision)."""
    device = next(iter(losses.values())).device.type
    with torch.autocast(device_type=device, enabled=False):
        return _aggregate(model, balancer, losses, ctx)


def _aggregate(model: nn.Module, balancer: GradientBalancer, losses: Mapping[str, Tensor], ctx: Mapping[str, Any]) -> Tensor:
    order = [t for t in balancer.tasks if t in losses]
    wrt = list(ctx["leaves"]) if ctx["level"] == "features" else [p for p in model.backbone.parameters() if p.requires_grad]
    rows: list[Tensor] = []
    head_grads: dict[Tensor, Tensor] = {}
    for k, t in enumerate(order):
        _task_gradient(model, balancer, losses, t, wrt, k < len(order) - 1, rows, head_grads)
    jac = torch.stack(rows)
    gramian = jac @ jac.T
    w = balancer.task_weights(gramian, losses).to(jac)
    g = w @ jac
    targets = list(ctx["shared"]) if ctx["level"] == "features" else wrt
    pieces = torch.split(g, [x.numel() for x in targets])
    obj = sum((x.float() * piece.view(x.shape)).sum() for x, piece in zip(targets, pieces, strict=True))
    for p, gp in head_grads.items():
        obj = obj + (p * gp).sum()
    return obj  # type: ignore[return-value]


__all__ = [
    "IMTLG",
    "LEVELS",
    "MGDA",
    "AlignedMTL",
    "CAGrad",
    "GradNorm",
    "GradientBalancer",
    "NashMTL",
    "PCGrad",
    "TorchJDBalancer",
    "UPGrad",
    "aggregate",
    "task_losses",
]
