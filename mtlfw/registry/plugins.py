"""Discovery of third-party plugins.

A plugin is any importable module that registers things into mtlfw's registries at import
time. Two ways to have one imported:

* the entry-point group ``mtlfw.plugins`` in the plugin package's ``pyproject.toml``::

      [project.entry-points."mtlfw.plugins"]
      my_heads = "my_pkg.heads"

* a ``plugins: [my_pkg.heads]`` list in the Hydra config.
"""

from __future__ import annotations

import importlib
import importlib.util
import logging
import re
from collections.abc import Iterable, Sequence
from importlib.metadata import entry_points
from pathlib import Path

log = logging.getLogger(__name__)

ENTRY_POINT_GROUP = "mtlfw.plugins"
_loaded: set[str] = set()


class PluginError(ImportError):
    pass


def import_plugin(module: str, source: str = "config") -> None:
    """Import one plugin module; a failure names the module and where it was declared."""
    if module in _loaded:
        return
    try:
        importlib.import_module(module)
    except Exception as e:
        raise PluginError(f"could not import mtlfw plugin module {module!r} (declared in {source}): {e}") from e
    _loaded.add(module)
    log.info("loaded mtlfw plugin %s (%s)", module, source)


def load_entry_point_plugins() -> list[str]:
    """Import every module named in the ``mtlfw.plugins`` entry-point group."""
    names = []
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        import_plugin(ep.value.split(":")[0], source=f"entry point {ep.name!r} of {ep.dist.name if ep.dist else '?'}")
        names.append(ep.value)
    return names


def load_plugins(modules: Iterable[str] | None = None) -> None:
    """Load the entry-point plugins, then the explicitly listed modules."""
    load_entry_point_plugins()
    for m in modules or ():
        import_plugin(str(m))


def entry_point_modules() -> list[str]:
    """The modules the ``mtlfw.plugins`` entry-point group names (none imported)."""
    return [ep.value.split(":")[0] for ep in entry_points(group=ENTRY_POINT_GROUP)]


def listed_plugins(overrides: Sequence[str]) -> list[str]:
    """The modules a ``plugins=[...]`` override names, among a command's overrides."""
    out = []
    for a in overrides:
        m = re.fullmatch(r"\+*plugins=\[?([^\]]*)\]?", a)
        if m:
            out += [p.strip().strip("'\"") for p in m.group(1).split(",") if p.strip()]
    return out


def plugin_conf_dirs(modules: Iterable[str]) -> list[Path]:
    """The ``conf/`` folders of plugin packages (found without importing them): a plugin ships
    config groups (``conf/task/<name>.yaml``, ``conf/model/...``) there, and Hydra finds them
    through ``hydra_plugins.mtlfw_searchpath``."""
    dirs: list[Path] = []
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
