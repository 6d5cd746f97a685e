"""Reading and writing checkpoints safely: a clear error for a file that is not one, and
writes that never leave a torn file behind."""

from __future__ import annotations

import logging
import math
import os
import pickle
import zipfile
from pathlib import Path
from typing import Any

import torch
from lightning.fabric.plugins.io.torch_io import TorchCheckpointIO
from lightning.pytorch.callbacks import ModelCheckpoint

log = logging.getLogger("mtlfw.checkpoint")


class CheckpointError(ValueError):
    """A file that is not a readable mtlfw checkpoint; the message names it."""


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """The checkpoint dict at ``path``; a missing, empty, truncated or foreign file raises a
    :class:`CheckpointError` naming it."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} not found")
    if path.stat().st_size == 0:
        raise CheckpointError(f"{path} is empty (0 bytes): not a readable checkpoint")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except (RuntimeError, EOFError, pickle.UnpicklingError, zipfile.BadZipFile, IndexError, ValueError, OSError,
            AttributeError, ImportError) as e:
        raise CheckpointError(f"{path} is not a readable checkpoint (truncated or not written by torch.save?): "
                              f"{type(e).__name__}: {e}") from e
    if not isinstance(ckpt, dict) or "state_dict" not in ckpt:
        raise CheckpointError(f"{path} is not a Lightning checkpoint (no state_dict; keys: "
                              f"{sorted(ckpt) if isinstance(ckpt, dict) else type(ckpt).__name__})")
    return ckpt


def atomic_torch_save(obj: Any, path: str | Path) -> None:
    """``torch.save`` to a temporary file beside ``path``, flushed to disk, then renamed over it:
    an interrupted or failed write (disk full, killed process) leaves the previous file intact."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


class AtomicCheckpointIO(TorchCheckpointIO):
    """Lightning's checkpoint IO, writing local files through :func:`atomic_torch_save` (a
    temporary file in the same folder, fsynced, renamed over the old one). Lightning's own
    write stages the file in the system temp folder and, when that is another file system,
    copies it over the old checkpoint, so a kill or a full disk during the copy tears it."""

    def save_checkpoint(self, checkpoint, path, storage_options=None) -> None:
        if "://" in str(path):
            return super().save_checkpoint(checkpoint, path, storage_options)
        if storage_options is not None:
            raise TypeError("AtomicCheckpointIO.save_checkpoint takes no storage_options")
        atomic_torch_save(checkpoint, path)


class FiniteModelCheckpoint(ModelCheckpoint):
    """A ModelCheckpoint whose monitored value must be finite: a NaN or infinite objective (an
    epoch with nothing to score) never becomes "best" (Lightning ranks NaN as the worst value,
    but still saves it when no checkpoint exists yet)."""

    def _save_topk_checkpoint(self, trainer, monitor_candidates) -> None:
        if self.monitor is not None and self.monitor in monitor_candidates:
            v = float(monitor_candidates[self.monitor])
            if not math.isfinite(v):
                log.warning("%s = %s at epoch %d: not saved as %s", self.monitor, v, trainer.current_epoch,
                            self.filename or "best")
                return
        super()._save_topk_checkpoint(trainer, monitor_candidates)
