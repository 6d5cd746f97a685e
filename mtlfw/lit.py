"""The LightningModule that trains any subset of tasks jointly."""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Mapping
from typing import Any

import lightning as L
import torch
from lightning.fabric.plugins.io.torch_io import TorchCheckpointIO
from lightning.pytorch.callbacks import ModelCheckpoint
from torch import nn

from mtlfw.balancers import Balancer
from mtlfw.balancers.gradient import aggregate, task_losses
from mtlfw.checkpoint import (
    CHECKPOINT_FORMAT,
    allowed_globals,
    atomic_torch_save,
    check_format,
    read_checkpoint,
)
from mtlfw.data.batch import Batch
from mtlfw.model import MultiTaskModel
from mtlfw.registry import BALANCERS, config_dict
from mtlfw.registry.builtins import register_builtin

log = logging.getLogger("mtlfw.train")
ckpt_log = logging.getLogger("mtlfw.checkpoint")  # the checkpoint classes' messages, as before they moved here


class NonFiniteLoss(FloatingPointError):
    """A training step's loss became NaN or infinite; the message names the step, the task and
    the loss part."""


class ResumableOneCycleLR(torch.optim.lr_scheduler.OneCycleLR):
    """One-cycle whose length is the run's: restored from a checkpoint of a run with another
    number of steps (``resume=last trainer.max_epochs=<more>``), it keeps this run's total and
    phases and continues from the step reached, instead of failing past the old total."""

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        own = {"total_steps": self.total_steps, "_schedule_phases": self._schedule_phases}
        super().load_state_dict(state_dict)
        self.__dict__.update(own)


class MultiTaskLitModule(L.LightningModule):
    """Trains ``MultiTaskModel`` with a balancer. Logs per-task losses (and their parts) and
    effective weights every step, per-task validation metrics every epoch, and ``val/score``
    = the mean of the heads' primary scores (weight-independent, so loss-weight sweeps can
    optimise it)."""

    def __init__(self, model: Mapping[str, Any], balancer: Mapping[str, Any], optim: Mapping[str, Any],
                 data_spec: Mapping[str, Any] | None = None, nonfinite_loss: str = "stop") -> None:
        """``data_spec``: the data settings the model is defined by (voxel size, range, ...),
        kept in the checkpoint so that evaluate and predict voxelize as training did.
        ``nonfinite_loss``: what a step whose loss is NaN or infinite does: ``stop`` the run
        (:class:`NonFiniteLoss`) or ``skip`` the step."""
        super().__init__()
        if nonfinite_loss not in ("stop", "skip"):
            raise ValueError(f"nonfinite_loss must be 'stop' or 'skip', got {nonfinite_loss!r}")
        self.nonfinite_loss = nonfinite_loss
        self.skipped_steps = 0
        register_builtin()
        self.save_hyperparameters()
        self.data_spec = dict(data_spec or {})
        self.model = MultiTaskModel(**config_dict(model))
        tasks = list(self.model.heads)
        self.balancer = BALANCERS.build(config_dict(balancer), tasks=tasks)
        if not isinstance(self.balancer, Balancer):
            raise TypeError(f"balancer {config_dict(balancer).get('name')!r} built a {type(self.balancer).__qualname__}; "
                            "a balancer must be a subclass of mtlfw.balancers.Balancer (its combine() and kind tell the "
                            "training step what to do)")
        self.optim_cfg = config_dict(optim)
        self.val_metrics = nn.ModuleDict({t: h.metrics() for t, h in self.model.heads.items()})
        self.exact_metrics = False
        self.final_metrics: dict[str, float] = {}
        #: per task, its metrics of the last validation epoch (unprefixed keys)
        self.task_metrics: dict[str, dict[str, float]] = {}
        #: wall-clock seconds spent in training epochs so far (validation excluded), carried
        #: through checkpoints; logged as ``time/train_s`` at every epoch end
        self.train_seconds = 0.0
        self._epoch_t0 = time.perf_counter()  # the running epoch's start
        self._voxels_seen = 0  # voxels of the running epoch's batches (on this rank)
        self._val_seen: set[tuple[str | None, str]] = set()  # (data set or None, task) whose labels validation met
        #: data=mix: per data set, its validation metrics per task (built at validation start)
        self.set_metrics = nn.ModuleDict()
        #: per data set (of a mix), per task, its metrics of the last validation epoch
        self.set_task_metrics: dict[str, dict[str, dict[str, float]]] = {}

    def use_exact_metrics(self, exact: bool = True) -> None:
        """Rebuild the validation metrics (``exact``: AP from every score, for evaluation)."""
        self.exact_metrics = exact
        self.val_metrics = nn.ModuleDict({t: h.metrics(exact=exact) for t, h in self.model.heads.items()})
        self.set_metrics = nn.ModuleDict()

    def _validation_sets(self) -> list[str]:
        """The data sets of the validation frames when they are a mix of several (else [])."""
        from mtlfw.data.datamodule import source_attr

        loaders = self.trainer.val_dataloaders
        loaders = loaders if isinstance(loaders, (list, tuple)) else [loaders]
        names: list[str] = []
        for loader in loaders:
            groups = source_attr(getattr(loader, "dataset", None), "groups")
            names += [n for n, _ in groups()] if groups is not None else []
        return names if len(names) > 1 else []

    def on_validation_epoch_start(self) -> None:
        names = self._validation_sets()
        if sorted(self.set_metrics) != sorted(names):  # metrics per data set of a mix
            self.set_metrics = nn.ModuleDict({n: nn.ModuleDict({t: h.metrics(exact=self.exact_metrics) for t, h in self.model.heads.items()})
                                              for n in names}).to(self.device)

    @classmethod
    def from_checkpoint(cls, checkpoint: dict[str, Any]) -> MultiTaskLitModule:
        """The module of a checkpoint dict already read (e.g. by
        :func:`mtlfw.checkpoint.read_checkpoint`), as ``load_from_checkpoint`` builds it from a file."""
        module = cls(**checkpoint["hyper_parameters"])
        module.on_load_checkpoint(checkpoint)
        module.load_state_dict(checkpoint["state_dict"])
        return module

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        checkpoint["mtlfw_format"] = CHECKPOINT_FORMAT
        checkpoint["mtlfw_train_seconds"] = self.train_seconds

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        check_format(checkpoint)
        self.train_seconds = float(checkpoint.get("mtlfw_train_seconds", 0.0))

    def forward(self, batch: Batch):
        return self.model(batch)

    def on_fit_start(self) -> None:
        err = self.model.backbone.training_error(self.device)  # every backbone is a Backbone (model.py)
        if err is not None:
            raise RuntimeError(err)
        if self.trainer.world_size > 1:  # a balancer's state moves with the mean over ranks
            self.balancer.reduce = self._mean_over_ranks

    def _mean_over_ranks(self, x: torch.Tensor) -> torch.Tensor:
        return self.trainer.strategy.reduce(x.to(self.device), reduce_op="mean")

    def on_train_epoch_start(self) -> None:
        self._epoch_t0 = time.perf_counter()
        self._voxels_seen = 0
        self.balancer.new_epoch(self.current_epoch)
        # frame order and augmentation are a function of the epoch: a resumed run repeats them
        dm = getattr(self.trainer, "datamodule", None)
        if dm is not None and hasattr(dm, "set_epoch"):
            dm.set_epoch(self.current_epoch)

    def on_train_epoch_end(self) -> None:
        self.train_seconds += time.perf_counter() - self._epoch_t0
        self.log("time/train_s", self.train_seconds, sync_dist=False)
        seen = torch.tensor(float(self._voxels_seen), device=self.device)
        if self.trainer.world_size > 1:
            seen = self.trainer.strategy.reduce(seen, reduce_op="sum")
        if float(seen) == 0 and self.trainer.num_training_batches > 0:
            dm = getattr(self.trainer, "datamodule", None)
            what = getattr(dm, "description", "the training data")
            raise RuntimeError(f"epoch {self.current_epoch}: no frame of {what} has a point inside the point cloud "
                               "range: nothing to train on (check the data's coordinates, data.point_cloud_range and "
                               "the sweeps themselves)")

    def transfer_batch_to_device(self, batch: Any, device: torch.device, dataloader_idx: int) -> Any:
        return batch.to(device) if isinstance(batch, Batch) else super().transfer_batch_to_device(batch, device, dataloader_idx)

    def training_step(self, batch: Batch, batch_idx: int):
        n = batch.voxels.features.shape[0]
        self._voxels_seen += n
        if n == 0:
            return None  # every frame of this batch is empty in range: nothing to learn from
        # a step that may be skipped must leave no trace: the forward pass moves BatchNorm's
        # running statistics, so they are kept to be put back (a few thousand numbers)
        kept = [(b, b.clone()) for b in self.model.buffers()] if self.nonfinite_loss == "skip" else None
        gradient = self.balancer.kind == "gradient"
        if gradient:  # per-task gradients on the shared part, weighed by the balancer
            parts, losses, ctx = task_losses(self.model, batch, self.balancer.level)
            if not losses:
                return None  # no task has labels in this batch: nothing to weigh
            total = sum(losses.values())
        else:
            outputs = self.model(batch)
            parts = self.model.loss_parts(outputs, batch)
            losses = {t: self.model.heads[t].total_loss(p) for t, p in parts.items()}
            total = self.balancer.combine(losses)
        if self._nonfinite(total, parts, losses):
            with torch.no_grad():
                for b, v in kept or ():
                    b.copy_(v)
            return None  # skipped: no backward, no optimizer step
        if gradient:
            objective = aggregate(self.model, self.balancer, losses, ctx)  # its gradient is the update
            total = self.balancer.combine(losses)  # the losses as their gradients were weighed (logged)
        bs = batch.batch_size
        for t, v in losses.items():
            self.log(f"train/loss_{t}", v.detach(), batch_size=bs)
            if len(parts[t]) > 1:  # e.g. od: cls, box, dir
                for part, pv in parts[t].items():
                    self.log(f"train/loss_{t}_{part}", pv.detach(), batch_size=bs)
        for t, w in self.balancer.weights().items():
            self.log(f"train/weight_{t}", w, batch_size=bs)
        if hasattr(self.balancer, "log_variances"):
            for t, s in self.balancer.log_variances().items():
                self.log(f"train/log_var_{t}", s, batch_size=bs)
        self.log("train/loss", total.detach(), prog_bar=True, batch_size=bs)
        return objective if gradient else total

    def _nonfinite(self, total: torch.Tensor, parts: dict, losses: dict) -> bool:
        """Whether this step's objective is NaN or infinite (on any rank); then stop, naming the
        step, task and loss part, or (``nonfinite_loss=skip``) say so and skip the step."""
        bad = not bool(torch.isfinite(total.detach()))
        if self.trainer.world_size > 1:  # every rank skips, or stops, together
            bad = self.trainer.strategy.reduce_boolean_decision(bad, all=False)
        if not bad:
            return False
        found = []
        for t, ps in parts.items():
            bad_parts = [f"task {t}, loss part {part} = {float(v):g}" for part, v in ps.items()
                         if not torch.isfinite(v.detach())]
            found += bad_parts or ([f"task {t}'s loss = {float(losses[t]):g}"] if not torch.isfinite(losses[t].detach())
                                   else [])
        what = ", ".join(found) or f"the balanced sum ({type(self.balancer).__name__}) = {float(total):g}"
        msg = f"training step {self.global_step} (epoch {self.current_epoch}): the loss is not finite: {what}"
        if self.nonfinite_loss == "stop":
            raise NonFiniteLoss(msg + " (nonfinite_loss=skip skips such steps instead; the last good checkpoint is kept)")
        self.skipped_steps += 1
        log.warning("%s: step skipped (%d so far)", msg, self.skipped_steps)
        return True

    def validation_step(self, batch: Batch, batch_idx: int) -> None:
        if batch.voxels.features.shape[0] == 0:
            return
        outputs = self.model(batch)
        losses = self.model.losses(outputs, batch)
        for t, v in losses.items():
            self.log(f"val/loss_{t}", v, batch_size=batch.batch_size, sync_dist=True)
        data_set = batch.meta[0].get("dataset") if batch.meta else None  # a mix's batches hold one set each
        per_set = dict(self.set_metrics.items()).get(data_set)
        for t, out in outputs.items():
            if self.model.heads[t].has_labels(batch):
                self.model.heads[t].update_metrics(self.val_metrics[t], out, batch)
                self._val_seen.add((None, t))
                if per_set is not None:
                    self.model.heads[t].update_metrics(per_set[t], out, batch)
                    self._val_seen.add((data_set, t))

    def _tasks_seen(self) -> set[tuple[str | None, str]]:
        """The (data set or None for all, task) pairs whose labels some validation batch had, on
        any rank (all ranks agree, so that they compute, and synchronise, the same metrics)."""
        keys = [(None, t) for t in self.val_metrics] + [(n, t) for n in self.set_metrics for t in self.set_metrics[n]]
        flags = torch.tensor([float(k in self._val_seen) for k in keys], device=self.device)
        if self.trainer.world_size > 1:
            flags = self.trainer.strategy.reduce(flags, reduce_op="sum")
        self._val_seen = set()
        return {k for k, f in zip(keys, flags.tolist(), strict=True) if f > 0}

    @staticmethod
    def _compute(coll, seen: bool) -> dict[str, float] | None:
        """A task's metrics of this epoch (None: no frame had its labels, or no labelled point), reset."""
        try:
            return {k: float(v) for k, v in coll.compute().items()} if seen else None
        except (RuntimeError, ValueError):  # no labelled point seen for this task
            return None
        finally:
            coll.reset()

    def on_validation_epoch_end(self) -> None:
        scores, flat, per_task = [], {}, {}
        seen = self._tasks_seen()
        for t, coll in self.val_metrics.items():
            vals = self._compute(coll, (None, t) in seen)  # no frame with its labels (KITTI has no GH): not scored
            if vals is None:
                continue
            per_task[t] = vals
            flat.update({f"val/{t}/{k}": v for k, v in vals.items()})
            scores.append(self.model.heads[t].primary_score(vals))
        if scores:
            flat["val/score"] = sum(scores) / len(scores)
        per_set: dict[str, dict[str, dict[str, float]]] = {}
        for n, colls in self.set_metrics.items():
            for t, coll in colls.items():
                vals = self._compute(coll, (n, t) in seen)
                if vals is not None:
                    per_set.setdefault(n, {})[t] = vals
                    flat.update({f"val/{n}/{t}/{k}": v for k, v in vals.items()})
        for k, v in flat.items():
            self.log(k, v, prog_bar=k == "val/score", sync_dist=False)
        self.final_metrics = flat
        self.task_metrics = per_task
        self.set_task_metrics = per_set

    def configure_optimizers(self):
        cfg = self.optim_cfg
        wd = float(cfg.get("weight_decay", 0.0))
        groups = [{"params": [p for p in self.model.parameters() if p.requires_grad], "weight_decay": wd}]
        bal = [p for p in self.balancer.parameters() if p.requires_grad]
        if bal:  # uncertainty weights: no weight decay
            groups.append({"params": bal, "weight_decay": 0.0})
        name = cfg.get("name", "adam")
        lr = float(cfg.get("lr", 1e-3))
        if name == "adam":
            opt = torch.optim.Adam(groups, lr=lr)
        elif name == "adamw":
            opt = torch.optim.AdamW(groups, lr=lr)
        else:
            raise ValueError(f"optim.name must be 'adam' or 'adamw', got {name!r}")
        sched = cfg.get("scheduler") or {"name": "none"}
        kind = sched.get("name", "none")
        if kind == "none":
            return opt
        if kind == "step":
            s = torch.optim.lr_scheduler.MultiStepLR(opt, milestones=list(sched["milestones"]), gamma=float(sched.get("gamma", 0.1)))
            return {"optimizer": opt, "lr_scheduler": {"scheduler": s, "interval": "epoch"}}
        if kind == "onecycle":
            total = int(self.trainer.estimated_stepping_batches)
            s = ResumableOneCycleLR(opt, max_lr=lr, total_steps=total, pct_start=float(sched.get("pct_start", 0.4)),
                                                    div_factor=float(sched.get("div_factor", 10.0)),
                                                    base_momentum=0.85, max_momentum=0.95)
            return {"optimizer": opt, "lr_scheduler": {"scheduler": s, "interval": "step"}}
        raise ValueError(f"optim.scheduler.name must be none, step or onecycle, got {kind!r}")


class SafeCheckpointIO(TorchCheckpointIO):
    """Lightning's checkpoint IO, writing local files through :func:`atomic_torch_save` (a
    temporary file in the same folder, fsynced, renamed over the old one) and reading them
    through :func:`read_checkpoint` (data, never code; a remote path with torch's weights-only
    load and the same allow-list). Lightning's own
    write stages the file in the system temp folder and, when that is another file system,
    copies it over the old checkpoint, so a kill or a full disk during the copy tears it."""

    def load_checkpoint(self, path, map_location=None, weights_only=None) -> dict[str, Any]:
        if "://" in str(path):
            with torch.serialization.safe_globals(allowed_globals()):
                return super().load_checkpoint(path, map_location=map_location, weights_only=True)
        return read_checkpoint(path)

    def save_checkpoint(self, checkpoint, path, storage_options=None) -> None:
        if "://" in str(path):
            return super().save_checkpoint(checkpoint, path, storage_options)
        if storage_options is not None:
            raise TypeError("SafeCheckpointIO.save_checkpoint takes no storage_options")
        atomic_torch_save(checkpoint, path)


class FiniteModelCheckpoint(ModelCheckpoint):
    """A ModelCheckpoint whose monitored value must be finite: a NaN or infinite objective (an
    epoch with nothing to score) never becomes "best" (Lightning ranks NaN as the worst value,
    but still saves it when no checkpoint exists yet)."""

    def _save_topk_checkpoint(self, trainer, monitor_candidates) -> None:
        if self.monitor is not None and self.monitor in monitor_candidates:
            v = float(monitor_candidates[self.monitor])
            if not math.isfinite(v):
                ckpt_log.warning("%s = %s at epoch %d: not saved as %s", self.monitor, v, trainer.current_epoch,
                                 self.filename or "best")
                return
        super()._save_topk_checkpoint(trainer, monitor_candidates)
