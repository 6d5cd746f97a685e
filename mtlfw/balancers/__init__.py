"""Loss balancers: how per-task losses become one update.

Two kinds behind one contract (:class:`Balancer`):

- loss-combining (``kind = "loss"``): :meth:`Balancer.combine` makes one loss of the per-task
  ones and that loss is backpropagated (fixed, Kendall, balanced, DWA, FAMO);
- gradient-aggregating (``kind = "gradient"``, :class:`mtlfw.balancers.gradient.GradientBalancer`):
  the training step takes each task's gradient on the shared part of the network (the features
  the backbone hands the heads, or the backbone's parameters) and the balancer weighs them from
  their Gramian (PCGrad, CAGrad, IMTL-G, Nash-MTL, Aligned-MTL, UPGrad, MGDA, GradNorm).
"""

from __future__ import annotations

import logging
import math
from abc import ABCMeta, abstractmethod
from collections.abc import Mapping, Sequence

import torch
from torch import Tensor, nn

from mtlfw.registry import BALANCERS

log = logging.getLogger("mtlfw.balancers")


def _same(x: Tensor) -> Tensor:
    return x


class Balancer(nn.Module, metaclass=ABCMeta):
    """How per-task losses become one. A subclass must write (abstract) :meth:`combine` and
    :meth:`weights`; learnable weights are parameters of the module, so they reach the optimizer
    and DDP. Optional: ``log_variances()`` (logged as ``train/log_var_<task>`` where present).

    State a balancer keeps between steps (a loss history, learnt logits, an initial loss) lives
    in buffers, so that checkpoints hold it and a resumed run continues bitwise. Where that
    state is updated from this rank's losses, the update goes through :attr:`reduce` (the mean
    over DDP ranks, set by the training module; the identity on one process), so that every
    rank keeps the same state.
    """

    #: "loss": :meth:`combine` is the loss to backpropagate; "gradient": see ``GradientBalancer``
    kind: str = "loss"

    def __init__(self) -> None:
        super().__init__()
        #: the mean of a tensor over the training processes (the identity on one)
        self.reduce = _same

    def new_epoch(self, epoch: int) -> None:
        """Called as training epoch ``epoch`` starts (again for the same epoch on a resume)."""

    def updating(self) -> bool:
        """Whether :meth:`combine` is called by a training step (its state may move)."""
        return self.training and torch.is_grad_enabled()

    @abstractmethod
    def combine(self, losses: Mapping[str, Tensor]) -> Tensor:
        """One loss from the per-task ones."""

    @abstractmethod
    def weights(self) -> dict[str, float]:
        """The effective weight of each task now (for logging)."""


def _check_tasks(weights: Mapping[str, float], tasks: Sequence[str], kind: str) -> dict[str, float]:
    """The weight of each task: every task needs one, none may be negative (gradient ascent) or
    non-finite, and not all may be zero; a zero weight is allowed and said once."""
    missing = [t for t in tasks if t not in weights]
    if missing:
        raise ValueError(f"{kind} balancer: no weight for task(s) {missing}; weights given for {sorted(weights)} "
                         f"(add one with +balancer.weights.{missing[0]}=1, or in the task's config)")
    w = {}
    for t in tasks:
        try:
            w[t] = float(weights[t])
        except (TypeError, ValueError):
            raise ValueError(f"{kind} balancer: the weight of task {t!r} must be a number, got {weights[t]!r}") from None
        if not math.isfinite(w[t]) or w[t] < 0:
            raise ValueError(f"{kind} balancer: the weight of task {t!r} is {w[t]}; weights must be finite and >= 0 "
                             "(a negative weight trains that task by gradient ascent)")
    if tasks and all(v == 0 for v in w.values()):
        raise ValueError(f"{kind} balancer: every task's weight is 0 ({', '.join(tasks)}): nothing would be trained")
    for t, v in w.items():
        if v == 0:
            log.warning("%s: weight 0, its head trains nothing (its metrics are still reported)", t)
    return w


def stack_losses(tasks: Sequence[str], losses: Mapping[str, Tensor], who: str) -> tuple[Tensor, Tensor]:
    """A step's losses in ``tasks`` order: (m,) detached float64 values (0 where absent) and the
    (m,) mask of the tasks this batch has labels for."""
    unknown = sorted(set(losses) - set(tasks))
    if unknown:
        raise KeyError(f"{who}: losses for unknown task(s) {unknown}; the balancer was built for {list(tasks)}")
    vals = torch.zeros(len(tasks), dtype=torch.float64)
    mask = torch.zeros(len(tasks), dtype=torch.bool)
    for i, t in enumerate(tasks):
        if t in losses:
            vals[i] = float(losses[t].detach())
            mask[i] = True
    return vals, mask


def mean_where_present(reduce, values: Tensor, present: Tensor, device: torch.device) -> tuple[Tensor, Tensor]:
    """``values`` averaged over the training processes, each entry over the ranks where
    ``present`` holds it (one collective through ``reduce``, the sum's mean and the count's
    mean); 0 where no rank has it. Returns (means, present on some rank), float64 on the CPU."""
    v = (values.double() * present).flatten()
    both = reduce(torch.cat([v, present.double().flatten()]).to(device)).cpu().double()
    total, count = both[:v.numel()], both[v.numel():]
    some = count > 0
    mean = torch.where(some, total / count.clamp_min(1e-12), torch.zeros_like(count))
    return mean.view(values.shape), some.view(values.shape)


@BALANCERS.register("fixed")
class FixedWeights(Balancer):
    """L = sum_i w_i L_i. The paper's "equal", "balanced" and grid-searched settings are configs of this."""

    def __init__(self, tasks: Sequence[str], weights: Mapping[str, float] | None = None) -> None:
        super().__init__()
        self.tasks = list(tasks)
        self.w = _check_tasks(weights or dict.fromkeys(tasks, 1.0), self.tasks, "fixed")

    def combine(self, losses: Mapping[str, Tensor]) -> Tensor:
        return sum(self.w[t] * l for t, l in losses.items())  # type: ignore[return-value]

    def weights(self) -> dict[str, float]:
        return dict(self.w)


@BALANCERS.register("kendall")
class KendallUncertainty(Balancer):
    """Uncertainty weighting (Kendall et al. 2018) on top of fixed weights:

        L = sum_i 0.5 * exp(-s_i) * w_i * L_i + 0.5 * s_i,   s_i = log sigma_i^2 (learnable)

    ``weights`` are the fixed (e.g. grid-searched) w_i; ``init_log_var`` the initial s_i.
    The s_i are parameters of this module, so they reach the optimizer (with no weight decay)
    and are synchronised by DDP.
    """

    def __init__(self, tasks: Sequence[str], weights: Mapping[str, float] | None = None, init_log_var: float = 0.0) -> None:
        super().__init__()
        self.tasks = list(tasks)
        self.w = _check_tasks(weights or {t: 1.0 for t in tasks}, self.tasks, "kendall")
        self.log_vars = nn.ParameterDict({t: nn.Parameter(torch.tensor(float(init_log_var))) for t in self.tasks})

    def combine(self, losses: Mapping[str, Tensor]) -> Tensor:
        total = 0.0
        for t, l in losses.items():
            s = self.log_vars[t]
            total = total + 0.5 * torch.exp(-s) * self.w[t] * l + 0.5 * s
        return total  # type: ignore[return-value]

    def weights(self) -> dict[str, float]:
        return {t: float(0.5 * torch.exp(-self.log_vars[t].detach()) * self.w[t]) for t in self.tasks}

    def log_variances(self) -> dict[str, float]:
        return {t: float(v.detach()) for t, v in self.log_vars.items()}


from mtlfw.balancers.adaptive import DWA, FAMO, Balanced
from mtlfw.balancers.gradient import GradientBalancer, GradNorm, TorchJDBalancer

__all__ = ["DWA", "FAMO", "Balanced", "Balancer", "FixedWeights", "GradNorm", "GradientBalancer",
           "KendallUncertainty", "TorchJDBalancer"]
