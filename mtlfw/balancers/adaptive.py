"""Loss-combining balancers whose weights move with the losses: balanced (1 / initial loss),
DWA and FAMO. Each keeps its state in buffers (checkpointed, resumed bitwise) and updates it
from losses averaged over the training processes (:attr:`Balancer.reduce`)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import torch
from torch import Tensor

from mtlfw.balancers import Balancer, _check_tasks, mean_where_present, stack_losses
from mtlfw.registry import BALANCERS


def adam_step(p: Tensor, grad: Tensor, m: Tensor, v: Tensor, t: int, lr: float, betas: tuple[float, float] = (0.9, 0.999),
              eps: float = 1e-8, weight_decay: float = 0.0) -> None:
    """One step of ``torch.optim.Adam``'s arithmetic (L2 weight decay) on buffers, in place;
    ``t`` is the step's number counted from 1. For weights a balancer learns by its own rule (not
    by the network's loss), whose optimiser state must be in the balancer's checkpointed buffers."""
    b1, b2 = betas
    g = grad + weight_decay * p if weight_decay else grad
    m.mul_(b1).add_(g, alpha=1 - b1)
    v.mul_(b2).addcmul_(g, g, value=1 - b2)
    denom = (v / (1 - b2 ** t)).sqrt().add_(eps)
    p.sub_(lr / (1 - b1 ** t) * m / denom)


class _Stacked(Balancer):
    """Per-task weights ``w`` (the config's, a prior the method multiplies) and the stacking of a
    step's losses in task order, with the mask of the tasks this batch has labels for."""

    def __init__(self, tasks: Sequence[str], weights: Mapping[str, float] | None, kind: str) -> None:
        super().__init__()
        self.tasks = list(tasks)
        self.w = _check_tasks(weights or dict.fromkeys(tasks, 1.0), self.tasks, kind)
        self.register_buffer("prior", torch.tensor([self.w[t] for t in self.tasks], dtype=torch.float64))
        #: the effective weight of each task at the last step (for logging)
        self.register_buffer("last", self.prior.clone())

    def stack(self, losses: Mapping[str, Tensor]) -> tuple[Tensor, Tensor]:
        """(m,) detached float64 losses (0 where absent) and the (m,) mask of the present ones."""
        return stack_losses(self.tasks, losses, type(self).__name__)

    def synced(self, vals: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
        """The losses' and mask's mean over the training processes (a task absent on one rank
        is averaged over the ranks that have it)."""
        return mean_where_present(self.reduce, vals, mask, self.prior.device)

    def weigh(self, losses: Mapping[str, Tensor], w: Tensor) -> Tensor:
        self.last.copy_(w)
        return sum(float(w[self.tasks.index(t)]) * l for t, l in losses.items())  # type: ignore[return-value]

    def weights(self) -> dict[str, float]:
        return {t: float(self.last[i]) for i, t in enumerate(self.tasks)}


@BALANCERS.register("balanced")
class Balanced(_Stacked):
    """The paper's "balanced" weights, online: ``w_t / L_t(0)``, with ``L_t(0)`` the task's loss
    averaged over the first ``warmup`` training steps that have its labels (until then, over the
    steps so far), fixed from there on. ``weights``: priors ``w_t`` (1 for the paper's setting)."""

    def __init__(self, tasks: Sequence[str], weights: Mapping[str, float] | None = None, warmup: int = 4) -> None:
        super().__init__(tasks, weights, "balanced")
        if int(warmup) < 1:
            raise ValueError(f"balanced balancer: warmup must be >= 1 training step, got {warmup}")
        self.warmup = int(warmup)
        self.register_buffer("loss_sum", torch.zeros(len(self.tasks), dtype=torch.float64))
        self.register_buffer("steps", torch.zeros(len(self.tasks), dtype=torch.long))

    def combine(self, losses: Mapping[str, Tensor]) -> Tensor:
        if self.updating():
            vals, mask = self.synced(*self.stack(losses))
            take = mask & (self.steps < self.warmup) & torch.isfinite(vals) & (vals > 0)
            self.loss_sum += torch.where(take, vals, torch.zeros_like(vals))
            self.steps += take.long()
        seen = self.steps > 0
        initial = torch.where(seen, self.loss_sum / self.steps.clamp_min(1), torch.ones_like(self.loss_sum))
        return self.weigh(losses, self.prior / initial)

    def initial_losses(self) -> dict[str, float]:
        """Each task's initial loss as measured so far (absent: not seen yet)."""
        return {t: float(self.loss_sum[i] / self.steps[i]) for i, t in enumerate(self.tasks) if self.steps[i] > 0}


@BALANCERS.register("dwa")
class DWA(_Stacked):
    """Dynamic Weight Average (Liu, Johns, Davison, "End-to-End Multi-Task Learning with
    Attention", CVPR 2019): ``w_t(e) = K softmax_t(r_t(e-1) / T)``, ``r_t(e-1) = L_t(e-1) / L_t(e-2)``
    with ``L_t(e)`` task t's training loss averaged over epoch e and K the number of tasks; the
    first two epochs train with weight 1. Times the prior ``weights``."""

    def __init__(self, tasks: Sequence[str], weights: Mapping[str, float] | None = None, temperature: float = 2.0) -> None:
        super().__init__(tasks, weights, "dwa")
        if not (math.isfinite(float(temperature)) and float(temperature) > 0):
            raise ValueError(f"dwa balancer: temperature must be a positive number, got {temperature}")
        self.temperature = float(temperature)
        m = len(self.tasks)
        self.register_buffer("epoch", torch.tensor(-1, dtype=torch.long))  # the epoch being summed
        self.register_buffer("epoch_sum", torch.zeros(m, dtype=torch.float64))
        self.register_buffer("epoch_steps", torch.zeros(m, dtype=torch.long))
        #: the mean losses of the last two finished epochs (row 1 the latest), and how many finished
        self.register_buffer("history", torch.zeros(2, m, dtype=torch.float64))
        self.register_buffer("finished", torch.zeros(m, dtype=torch.long))
        self.register_buffer("current", torch.ones(m, dtype=torch.float64))  # this epoch's method weights

    def new_epoch(self, epoch: int) -> None:
        if int(self.epoch) == int(epoch):
            return  # resumed inside this epoch: its sums so far are in the checkpoint
        done = self.epoch_steps > 0
        if int(self.epoch) >= 0:
            mean = self.epoch_sum / self.epoch_steps.clamp_min(1)
            self.history[0] = torch.where(done, self.history[1], self.history[0])
            self.history[1] = torch.where(done, mean, self.history[1])
            self.finished += done.long()
        self.epoch.fill_(int(epoch))
        self.epoch_sum.zero_()
        self.epoch_steps.zero_()
        ready = (self.finished >= 2) & (self.history[0] > 0)
        if bool(ready.all()):
            r = self.history[1] / self.history[0]
            self.current.copy_(len(self.tasks) * torch.softmax(r / self.temperature, 0))
        else:
            self.current.fill_(1.0)

    def combine(self, losses: Mapping[str, Tensor]) -> Tensor:
        if self.updating():
            vals, mask = self.synced(*self.stack(losses))
            ok = mask & torch.isfinite(vals)
            self.epoch_sum += torch.where(ok, vals, torch.zeros_like(vals))
            self.epoch_steps += ok.long()
        return self.weigh(losses, self.prior * self.current)


@BALANCERS.register("famo")
class FAMO(_Stacked):
    """Fast Adaptive Multitask Optimization (Liu, Liu, Stone, Liu, NeurIPS 2023; its
    reference implementation's arithmetic): the loss ``sum_t z_t log(L_t + eps) / c`` with
    ``z = softmax(xi)`` and ``c = sum_t z_t / (L_t + eps)`` (held constant), so that the update
    decreases every task's log-loss at a rate set by ``z``; the logits ``xi`` follow
    ``delta_t = log L_t(before) - log L_t(after)`` by Adam (``lr``, decay ``gamma``).

    ``L_t(after)`` is the task's loss at the next training step, on its batch (the reference
    implementation spends a second forward pass on the same batch for it): one forward per step.
    Invariant to the prior ``weights`` (a log-loss does not see a task's scale)."""

    def __init__(self, tasks: Sequence[str], weights: Mapping[str, float] | None = None, lr: float = 0.025,
                 gamma: float = 0.001, eps: float = 1e-8) -> None:
        super().__init__(tasks, weights, "famo")
        self.lr, self.gamma, self.eps = float(lr), float(gamma), float(eps)
        m = len(self.tasks)
        self.register_buffer("logits", torch.zeros(m, dtype=torch.float64))
        self.register_buffer("adam_m", torch.zeros(m, dtype=torch.float64))
        self.register_buffer("adam_v", torch.zeros(m, dtype=torch.float64))
        self.register_buffer("adam_t", torch.tensor(0, dtype=torch.long))
        self.register_buffer("prev", torch.zeros(m, dtype=torch.float64))  # last step's losses
        self.register_buffer("prev_mask", torch.zeros(m, dtype=torch.bool))

    def _update(self, vals: Tensor, mask: Tensor) -> None:
        both = mask & self.prev_mask & (vals > -self.eps) & (self.prev > -self.eps)
        if bool(both.any()):
            delta = torch.where(both, (self.prev + self.eps).log() - (vals + self.eps).log(), torch.zeros_like(vals))
            z = torch.softmax(self.logits, 0)
            grad = z * (delta - (z * delta).sum())  # (d softmax / d xi)^T delta
            self.adam_t += 1
            adam_step(self.logits, grad, self.adam_m, self.adam_v, int(self.adam_t), self.lr, weight_decay=self.gamma)
        self.prev.copy_(torch.where(mask, vals, self.prev))
        self.prev_mask |= mask

    def combine(self, losses: Mapping[str, Tensor]) -> Tensor:
        if self.updating():
            vals, mask = self.synced(*self.stack(losses))
            self._update(vals, mask)
        present = [i for i, t in enumerate(self.tasks) if t in losses]
        z = torch.softmax(self.logits[present], 0)
        d = [losses[self.tasks[i]] + self.eps for i in present]
        c = sum(float(z[k]) / float(d[k].detach()) for k in range(len(present)))
        w = torch.zeros(len(self.tasks), dtype=torch.float64)
        for k, i in enumerate(present):
            w[i] = float(z[k]) / (c * float(d[k].detach()))  # the weight each loss's gradient gets
        self.last.copy_(w)
        return sum((float(z[k]) / c) * torch.log(d[k]) for k in range(len(present)))  # type: ignore[return-value]


__all__ = ["DWA", "FAMO", "Balanced", "adam_step"]
