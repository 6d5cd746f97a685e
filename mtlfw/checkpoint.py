"""Reading and writing checkpoints safely: a checkpoint is data, never code (read with
``torch.load(weights_only=True)`` and an allow-list of the few globals mtlfw, Lightning and
numpy store), a clear error for a file that is not one, and writes that never leave a torn
file behind. Nothing here imports Lightning: an inference process reads checkpoints without it
(the Lightning side, :class:`mtlfw.lit.SafeCheckpointIO`, builds on these functions)."""

from __future__ import annotations

import pickle
import zipfile
from pathlib import Path
from typing import Any

import torch

#: the layout of what mtlfw writes into a checkpoint (1: before ``data_spec``; 2: with it)
CHECKPOINT_FORMAT = 2


class CheckpointError(ValueError):
    """A file that is not a readable mtlfw checkpoint; the message names it."""


class UnsafeCheckpointError(CheckpointError):
    """A checkpoint whose pickle names a global outside the allow-list: loading it could run
    code. The message names the file and the globals."""


def _numpy_globals() -> list[Any]:
    """numpy arrays and scalars (a plugin's ``on_save_checkpoint`` may store them): their
    reconstruction builds an array from bytes and a dtype, nothing else."""
    import numpy as np

    core = getattr(np, "_core", None) or np.core
    out: list[Any] = [np.ndarray, np.dtype, core.multiarray._reconstruct, core.multiarray.scalar]
    # pickles written under numpy 1 name numpy.core, those under numpy 2 numpy._core
    out += [(core.multiarray._reconstruct, "numpy.core.multiarray._reconstruct"),
            (core.multiarray.scalar, "numpy.core.multiarray.scalar")]
    dtypes = getattr(np, "dtypes", None)
    if dtypes is not None:  # numpy >= 1.25: one class per dtype
        out += [c for c in vars(dtypes).values() if isinstance(c, type) and issubclass(c, np.dtype)]
    return out


_EXTRA_GLOBALS: list[Any] = []


def allow_checkpoint_globals(*objects: Any) -> None:
    """Let mtlfw's checkpoint reader accept these classes or functions in a checkpoint's pickle
    (for a plugin that stores its own types in a checkpoint; call it where the plugin registers
    its heads, which every app imports before it reads a checkpoint). Each one must rebuild data,
    never run anything: a class whose ``__reduce__`` or ``__setstate__`` only sets fields."""
    _EXTRA_GLOBALS.extend(objects)


def allowed_globals() -> list[Any]:
    """The globals mtlfw adds to torch's weights-only allow-list (numpy, and what plugins added)."""
    return _numpy_globals() + _EXTRA_GLOBALS


def _unsafe_globals(path: Path) -> list[str]:
    """The globals of the pickle at ``path`` that neither torch's nor mtlfw's allow-list holds."""
    from torch.serialization import get_unsafe_globals_in_checkpoint

    allowed = set()
    for g in allowed_globals():
        allowed.add(g[1] if isinstance(g, tuple) else f"{g.__module__}.{g.__qualname__}")
    return [g for g in get_unsafe_globals_in_checkpoint(path) if g not in allowed]


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """The checkpoint dict at ``path``, read as data: a pickle that names a global outside
    torch's weights-only allow-list and mtlfw's (numpy arrays and scalars, and what plugins add
    with :func:`allow_checkpoint_globals`) raises an :class:`UnsafeCheckpointError` naming the
    file and the globals, before anything of it runs; there is no switch that reads a file with
    plain pickle. A missing, empty, truncated or foreign file raises a :class:`CheckpointError`
    naming it."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} not found")
    if path.stat().st_size == 0:
        raise CheckpointError(f"{path} is empty (0 bytes): not a readable checkpoint")
    try:
        with torch.serialization.safe_globals(allowed_globals()):
            ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        try:
            unsafe = _unsafe_globals(path)
        except Exception:  # noqa: BLE001 - a file torch cannot even list the globals of: the error below says so
            unsafe = []
        if unsafe:
            raise UnsafeCheckpointError(
                f"{path} refused: its pickle names {', '.join(unsafe)}, outside the allow-list of what a checkpoint "
                "may hold (tensors, containers, numbers, strings, numpy arrays); loading it could run code from the "
                "file. A plugin that stores its own types in checkpoints allows them with "
                "mtlfw.checkpoint.allow_checkpoint_globals, in the module that registers it (plugins=[<module>])"
                ) from None
        raise CheckpointError(f"{path} is not a readable checkpoint (truncated or not written by torch.save?): "
                              f"{type(e).__name__}: {e}") from e
    except (RuntimeError, EOFError, zipfile.BadZipFile, IndexError, ValueError, OSError, AttributeError,
            ImportError, TypeError) as e:
        raise CheckpointError(f"{path} is not a readable checkpoint (truncated or not written by torch.save?): "
                              f"{type(e).__name__}: {e}") from e
    if not isinstance(ckpt, dict) or "state_dict" not in ckpt:
        raise CheckpointError(f"{path} is not a Lightning checkpoint (no state_dict; keys: "
                              f"{sorted(ckpt) if isinstance(ckpt, dict) else type(ckpt).__name__})")
    return ckpt


def read_mtlfw_checkpoint(path: str | Path) -> dict[str, Any]:
    """:func:`read_checkpoint`, and the file must be one that mtlfw wrote: a Lightning checkpoint
    of a ``MultiTaskLitModule`` (its ``hyper_parameters`` name the model, balancer and optimiser
    the weights belong to); another one raises a :class:`CheckpointError` saying what it lacks."""
    ckpt = read_checkpoint(path)
    hp = ckpt.get("hyper_parameters")
    missing = [k for k in ("model", "balancer", "optim") if not isinstance(hp, dict) or k not in hp]
    if missing:
        what = "no hyper_parameters" if not isinstance(hp, dict) else f"hyper_parameters without {', '.join(missing)}"
        raise CheckpointError(f"{path} is not an mtlfw checkpoint: it has a state_dict but {what} (mtlfw writes the "
                              "model, balancer and optimiser settings there; a bare state_dict or another program's "
                              "checkpoint cannot be rebuilt into a model)")
    return ckpt


def atomic_torch_save(obj: Any, path: str | Path) -> None:
    """``torch.save`` to a temporary file beside ``path``, flushed to disk, then renamed over it:
    an interrupted or failed write (disk full, killed process) leaves the previous file intact."""
    from mtlfw.files import atomic_path

    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        torch.save(obj, f)


def check_format(checkpoint: dict[str, Any], path: str | Path | None = None) -> None:
    """A checkpoint written by a newer mtlfw (its ``mtlfw_format`` above :data:`CHECKPOINT_FORMAT`)
    raises a ValueError saying so (and naming ``path`` when given)."""
    fmt = checkpoint.get("mtlfw_format", 1)
    if fmt > CHECKPOINT_FORMAT:
        where = f"{path}: " if path is not None else ""
        raise ValueError(f"{where}checkpoint format {fmt} was written by a newer mtlfw; this version reads formats "
                         f"1..{CHECKPOINT_FORMAT}: upgrade mtlfw")
