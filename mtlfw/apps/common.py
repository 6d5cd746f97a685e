"""What every app shares: start-up (built-ins + plugins, plugin config folders), the data
module, and loading a checkpoint with its own data settings."""

from __future__ import annotations

import importlib.util
import re
import sys
from collections.abc import Iterable, Sequence
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

import mtlfw.resolvers  # noqa: F401  (registers ${grid_shape:...})
from mtlfw.registry import ENTRY_POINT_GROUP, load_plugins


def register_builtin() -> None:
    """Import the built-in modules so that their registry entries exist."""
    import mtlfw.backbones
    import mtlfw.balancers
    import mtlfw.data.datamodule
    import mtlfw.data.labels
    import mtlfw.heads  # noqa: F401


def startup(plugins: Iterable[str] | None = ()) -> None:
    """The one start-up routine of every app: built-ins first, then the plugins (entry points
    of the ``mtlfw.plugins`` group, then the modules listed in the config)."""
    register_builtin()
    load_plugins(list(plugins or []))


def plugin_conf_dirs(modules: Iterable[str]) -> list[Path]:
    """The ``conf/`` folders of plugin packages (found without importing them): a plugin ships
    config groups (``conf/task/<name>.yaml``, ``conf/model/...``) there, and the apps add them
    to Hydra's search path."""
    dirs = []
    for mod in modules:
        try:
            spec = importlib.util.find_spec(mod)
        except (ImportError, ValueError):
            continue
        for loc in (spec.submodule_search_locations or []) if spec else []:
            conf = Path(loc) / "conf"
            if conf.is_dir() and conf not in dirs:
                dirs.append(conf)
    return dirs


def _listed_plugins(argv: Sequence[str]) -> list[str]:
    """Plugin modules named by a ``plugins=...`` override on the command line."""
    out = []
    for a in argv:
        m = re.fullmatch(r"\+*plugins=\[?([^\]]*)\]?", a)
        if m:
            out += [p.strip().strip("'\"") for p in m.group(1).split(",") if p.strip()]
    return out


def with_plugin_search_path(argv: list[str]) -> list[str]:
    """``argv`` with the plugins' config folders appended to ``hydra.searchpath`` (entry-point
    plugins and those of a ``plugins=[...]`` override), merged with one the user gave."""
    modules = [ep.value.split(":")[0] for ep in entry_points(group=ENTRY_POINT_GROUP)] + _listed_plugins(argv)
    dirs = [f"file://{d}" for d in plugin_conf_dirs(modules)]
    if not dirs:
        return argv
    argv = list(argv)
    for i, a in enumerate(argv):
        m = re.fullmatch(r"hydra\.searchpath=\[(.*)\]", a)
        if m:
            given = [p.strip() for p in m.group(1).split(",") if p.strip()]
            argv[i] = "hydra.searchpath=[" + ",".join(given + [f"'{d}'" for d in dirs]) + "]"
            return argv
    return argv + ["hydra.searchpath=[" + ",".join(f"'{d}'" for d in dirs) + "]"]


def run_hydra(main) -> Any:
    """Run a ``@hydra.main`` function with the plugins' config folders on the search path."""
    sys.argv = [sys.argv[0], *with_plugin_search_path(sys.argv[1:])]
    return main()


def build_datamodule(cfg: DictConfig | dict, labels: Sequence[str] = ()):
    """The data module of a ``data`` config; ``labels``: the labels the model's heads read."""
    from mtlfw.registry import DATASETS

    data = OmegaConf.to_container(cfg.data, resolve=True) if isinstance(cfg, DictConfig) else dict(cfg)
    dm = DATASETS.build(data)
    if labels:
        dm.request_labels(labels)
    return dm


def _data_config(cfg: DictConfig, ckpt: Path) -> dict[str, Any]:
    """The evaluation data config: the CLI's when data was overridden, else the training run's."""
    overridden = False
    try:
        from hydra.core.hydra_config import HydraConfig

        overridden = any(o.split("=")[0].lstrip("+~").startswith("data") for o in HydraConfig.get().overrides.task)
    except ValueError:
        pass
    run_cfg = ckpt.parent.parent / ".hydra" / "config.yaml"
    if not overridden and run_cfg.exists():
        return OmegaConf.to_container(OmegaConf.load(run_cfg).data, resolve=True)  # type: ignore[return-value]
    return OmegaConf.to_container(cfg.data, resolve=True)  # type: ignore[return-value]


def load_checkpoint(cfg: DictConfig, command: str):
    """(module in eval mode, its data module, checkpoint path) for ``cfg.ckpt``, with plugins loaded."""
    from mtlfw.lit import MultiTaskLitModule

    startup(cfg.get("plugins") or [])
    ckpt = Path(cfg.ckpt)
    if not ckpt.is_file():
        raise SystemExit(f"{command}: checkpoint {ckpt} not found")
    module = MultiTaskLitModule.load_from_checkpoint(str(ckpt), map_location="cpu").eval()
    dm = build_datamodule(_data_config(cfg, ckpt), module.model.label_names())
    return module, dm, ckpt
