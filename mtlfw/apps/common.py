"""What every app shares: start-up (built-ins + plugins, plugin config folders), the data
module, and loading a checkpoint with its own data settings."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

import mtlfw.resolvers  # noqa: F401  (registers ${grid_shape:...})
from mtlfw.registry import load_plugins
from mtlfw.registry.builtins import register_builtin


def startup(plugins: Iterable[str] | None = ()) -> None:
    """The one start-up routine of every app: built-ins first, then the plugins (entry points
    of the ``mtlfw.plugins`` group, then the modules listed in the config)."""
    register_builtin()
    load_plugins(list(plugins or []))


#: set by a process in the environment of a child that must not outlive it (its PID)
PARENT_ENV = "MTLFW_DIE_WITH_PARENT"


def child_env() -> dict[str, str]:
    """The environment of a child process (the studies' multirun) that must die with this one."""
    import os

    return {**os.environ, PARENT_ENV: str(os.getpid())}


def die_with_parent() -> None:
    """In a child started with :func:`child_env`: ask the kernel to send this process SIGKILL
    when its parent dies (Linux ``PR_SET_PDEATHSIG``), so that a killed study (``kill -9``)
    leaves no job training on as an orphan; a rerun resumes that job from its last checkpoint.
    Where the parent is already gone, exit now. Elsewhere (not Linux) a rerun still waits for a
    job's live process (its lock). Called first thing in ``train``'s entry point."""
    import ctypes
    import os
    import signal

    parent = os.environ.pop(PARENT_ENV, None)
    if parent is None:
        return
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL), 0, 0, 0)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    if os.getppid() != int(parent):  # died before the request was in place
        os._exit(1)


def lightning_logs_through_root() -> None:
    """Where the root logger has handlers (Hydra's console and job-log file), Lightning's own
    console handlers are taken off its loggers, which then hand their records to the root's:
    each Lightning line is printed once, in the job's format, and lands in the job's log file
    (``lightning`` keeps a console handler of its own beside the root's, so that every line
    came out twice). Without root handlers (no Hydra) Lightning's stay. Called where a command
    builds its Trainer, after importing lightning (whose import adds those handlers)."""
    import logging

    if not logging.getLogger().hasHandlers():
        return
    for name in ("lightning", "lightning.pytorch", "lightning.fabric"):
        lg = logging.getLogger(name)
        for h in list(lg.handlers):
            if type(h) is logging.StreamHandler:
                lg.removeHandler(h)
        lg.propagate = True


def build_datamodule(cfg: DictConfig | dict, labels: Sequence[str] = ()):
    """The data module of a ``data`` config; ``labels``: the labels the model's heads read."""
    from mtlfw.registry import DATASETS

    data = OmegaConf.to_container(cfg.data, resolve=True) if isinstance(cfg, DictConfig) else dict(cfg)
    dm = DATASETS.build(data)
    if labels:
        dm.request_labels(labels)
    return dm


#: data settings that define a model (its voxel grid, its classes): evaluate and predict take
#: them from the checkpoint, whatever data source they read
MODEL_DATA_KEYS = ("voxel_size", "point_cloud_range", "max_points_per_voxel", "class_map")


#: inference precisions of evaluate / predict / the benchmarks, and Lightning's name for each
PRECISIONS = {"fp32": "32-true", "bf16": "bf16-mixed"}


def inference_precision(cfg: DictConfig | dict) -> str:
    """``cfg.precision``: fp32, bf16, or auto (default: bf16 where the bf16 sparse kernels run on
    AMX or AVX512-BF16, as training's ``${cpu_precision:}``, else fp32), checked."""
    p = str(cfg.get("precision") or "auto")
    if p == "auto":
        from mtlfw.resolvers import cpu_precision

        return "bf16" if cpu_precision() == "bf16-mixed" else "fp32"
    if p not in PRECISIONS:
        raise SystemExit(f"precision={p!r}: expected auto or one of {', '.join(PRECISIONS)} (bf16: autocast to "
                         "bfloat16; outputs, losses and metrics stay fp32)")
    return p


def autocast(precision: str, device: Any = "cpu"):
    """The autocast context of an inference precision (a no-op for fp32)."""
    import torch

    kind = device.type if hasattr(device, "type") else str(device)
    return torch.autocast(kind, dtype=torch.bfloat16, enabled=precision == "bf16")


def output_dir(explicit: str | Path | None, fallback: Path) -> Path:
    """``explicit`` if given, else this Hydra run's directory, else (not under Hydra) ``fallback``."""
    if explicit:
        return Path(explicit)
    try:
        from hydra.core.hydra_config import HydraConfig

        return Path(HydraConfig.get().runtime.output_dir)
    except ValueError:  # not under Hydra
        return fallback


def hydra_overrides() -> list[str]:
    try:
        from hydra.core.hydra_config import HydraConfig

        return list(HydraConfig.get().overrides.task)
    except ValueError:  # not under Hydra
        return []


def run_config_path(ckpt: Path) -> Path:
    """The config of the training run a checkpoint belongs to: ``<run>/.hydra/config.yaml``
    beside ``<run>/checkpoints/``."""
    return Path(ckpt).parent.parent / ".hydra" / "config.yaml"


def run_data(ckpt: Path) -> dict[str, Any] | None:
    """The data settings of the training run a checkpoint belongs to (:func:`run_config_path`),
    or None when that file is not there."""
    run_cfg = run_config_path(ckpt)
    return OmegaConf.to_container(OmegaConf.load(run_cfg).data, resolve=True) if run_cfg.exists() else None


def _data_config(cfg: DictConfig, ckpt: Path, spec: dict[str, Any], command: str) -> dict[str, Any]:
    """The data config to evaluate ``ckpt`` on: the command line's data when it names a data set
    (``data=...``), else the training run's (its .hydra/config.yaml) with the command line's
    ``data.<key>`` overrides on top (``data.test_frames=32`` evaluates more frames of the run's
    own world, beams and cache); the model-defining settings in either case from the checkpoint
    (``spec``). An explicit override that contradicts them is an error."""
    overrides = hydra_overrides()
    names = [o.lstrip("+~").partition("=")[0] for o in overrides]
    run = run_data(ckpt)
    cli_data = OmegaConf.to_container(cfg.data, resolve=True)
    if run is None or "data" in names:
        data = dict(cli_data)
    else:
        merged = OmegaConf.create(run)
        for o, name in zip(overrides, names, strict=True):
            if not name.startswith("data."):
                continue
            path = name[len("data."):]
            if o.startswith("~"):
                parent, _, leaf = path.rpartition(".")
                node = OmegaConf.select(merged, parent) if parent else merged
                if node is not None and leaf in node:
                    del node[leaf]
            else:
                OmegaConf.update(merged, path, OmegaConf.select(cfg.data, path), merge=False, force_add=True)
        data = OmegaConf.to_container(merged, resolve=True)
    if not spec and run is not None:  # a checkpoint from before format 2: its run's settings
        spec = {k: run[k] for k in MODEL_DATA_KEYS if k in run}
    for key, value in spec.items():
        for o, name in zip(overrides, names, strict=True):
            if name == f"data.{key}":
                mine = cli_data.get(key)
                if _norm(mine) != _norm(value):
                    raise SystemExit(f"{command}: {o} contradicts the checkpoint {ckpt}, whose model was trained with "
                                     f"data.{key}={value}; a checkpoint is evaluated with its own {key} (leave it out)")
        data[key] = value
    return data  # type: ignore[return-value]


def _norm(v: Any) -> Any:
    if isinstance(v, (list, tuple)):
        return [_norm(x) for x in v]
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else v


def load_module(ckpt: str | Path):
    """The LightningModule of an mtlfw checkpoint, in eval mode, read as data
    (:func:`mtlfw.checkpoint.read_mtlfw_checkpoint`).
    A checkpoint whose heads or backbone come from a plugin that is not loaded says so, naming
    the plugins its training run's config lists."""
    from mtlfw.checkpoint import read_mtlfw_checkpoint
    from mtlfw.lit import MultiTaskLitModule
    from mtlfw.registry import RegistryError

    checkpoint = read_mtlfw_checkpoint(ckpt)  # the file is read once
    try:
        return MultiTaskLitModule.from_checkpoint(checkpoint).eval()
    except RegistryError as e:
        run_cfg = run_config_path(Path(ckpt))
        listed = None
        if run_cfg.is_file():
            listed = OmegaConf.load(run_cfg).get("plugins")
        hint = (f"; its training run ({run_cfg}) loaded plugins={list(listed)}: add plugins=[{','.join(listed)}]"
                if listed else "; load the plugin that registers it (plugins=[<module>] or its entry point)")
        raise RegistryError(f"{ckpt}: {e}{hint}") from None


def load_checkpoint(cfg: DictConfig, command: str):
    """(module in eval mode, its data module, checkpoint path) for ``cfg.ckpt``, with plugins
    loaded; a missing, unreadable or unsafe file is an error naming it."""
    from mtlfw.checkpoint import CheckpointError
    from mtlfw.registry import RegistryError

    startup(cfg.get("plugins") or [])
    ckpt = Path(cfg.ckpt)
    try:
        module = load_module(ckpt)
    except (CheckpointError, RegistryError) as e:
        raise SystemExit(f"{command}: {e}") from None
    data = _data_config(cfg, ckpt, dict(module.data_spec), command)
    dm = build_datamodule(data, module.model.label_names())
    return module, dm, ckpt


def open_viewer(cfg: DictConfig, default_out: Path, command: str):
    """``cfg.viewer``: null (none) or rerun: a :class:`mtlfw.viewer.RerunRecording` into
    ``cfg.rerun.out`` (default ``default_out``) or streamed to ``cfg.rerun.connect`` (a running
    viewer's address). Shared by the commands that log frames (predict, show)."""
    kind = cfg.get("viewer")
    if kind in (None, "none", False):
        return None
    if kind != "rerun":
        raise SystemExit(f"{command}: viewer={kind!r}: expected rerun (a Rerun recording) or null")
    from mtlfw.viewer import RerunRecording

    rcfg = cfg.get("rerun") or {}
    connect = rcfg.get("connect")
    try:
        return RerunRecording(None if connect else Path(rcfg.get("out") or default_out), connect,
                              app_id=f"mtlfw-{command}")
    except ImportError as e:
        raise SystemExit(f"{command}: {e}") from None
