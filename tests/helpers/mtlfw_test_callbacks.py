"""Lightning callbacks the tests hand to real runs (``+callbacks=[{_target_: mtlfw_test_callbacks.X, ...}]``)
to make things go wrong the way they do: a full disk, a corrupt batch; and to read each DDP
rank's state. Importable through the tests' PYTHONPATH (``tests/helpers``)."""

import json
import os
from pathlib import Path

import torch
from lightning.pytorch.callbacks import Callback


class RankDump(Callback):
    """Writes each rank's balancer parameters and final validation metrics to ``out_dir``."""

    def __init__(self, out_dir: str) -> None:
        self.out_dir = Path(out_dir)

    def on_train_end(self, trainer, pl_module) -> None:
        self.out_dir.mkdir(parents=True, exist_ok=True)
        state = {k: v.detach().cpu().tolist() for k, v in pl_module.balancer.state_dict().items()}
        first = next(pl_module.model.parameters()).detach().flatten()[:8].tolist()
        rec = {"rank": trainer.global_rank, "world_size": trainer.world_size, "balancer": state,
               "metrics": pl_module.final_metrics, "weights_head": first, "pid": os.getpid()}
        (self.out_dir / f"rank{trainer.global_rank}.json").write_text(json.dumps(rec))
        torch.distributed.barrier() if torch.distributed.is_initialized() else None


class FillDisk(Callback):
    """After the first epoch's checkpoints, fills the file system of ``path`` until ``leave_mb``
    MB are free (for the full-disk test)."""

    def __init__(self, path: str, leave_mb: float = 4.0) -> None:
        self.path, self.leave = Path(path), int(leave_mb * 2**20)

    def on_train_epoch_start(self, trainer, pl_module) -> None:
        if trainer.current_epoch != 1:  # the first epoch's checkpoints are on disk by now
            return
        free = os.statvfs(self.path).f_bavail * os.statvfs(self.path).f_frsize
        with open(self.path / "filler.bin", "wb") as f:
            f.write(b"\0" * max(free - self.leave, 0))


class CorruptInputAt(Callback):
    """Makes the voxel features of the given training batches (counted from 0 over the run) NaN,
    as a corrupt sweep would (for the tests of non-finite losses)."""

    def __init__(self, batches: list[int]) -> None:
        self.batches = {int(b) for b in batches}
        self.seen = 0

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        if self.seen in self.batches:
            batch.voxels.features.fill_(float("nan"))
        self.seen += 1
