"""Puts mtlfw plugins' config folders on Hydra's search path, for mtlfw's own apps only.

A plugin package ships config groups in its ``conf/`` folder (``conf/task/mat.yaml``,
``conf/model/...``). Hydra finds them through this search-path plugin: the ``conf/`` folders of
the modules the ``mtlfw.plugins`` entry points name, and of those a ``plugins=[...]`` override
on the command line names, are appended after mtlfw's own configs. Other Hydra applications in
the same environment are left as they are.
"""

import sys

from hydra.core.config_search_path import ConfigSearchPath
from hydra.plugins.search_path_plugin import SearchPathPlugin

#: mtlfw's own config folder as the search path names it (``@hydra.main(config_path="../conf")``
#: in ``mtlfw/apps``, or the ``mtlfw.conf`` module of ``initialize_config_module``)
MTLFW_CONF = ("pkg://mtlfw/conf", "pkg://mtlfw.conf")


class MtlfwPluginSearchPath(SearchPathPlugin):
    def manipulate_search_path(self, search_path: ConfigSearchPath) -> None:
        if not any(e.path in MTLFW_CONF for e in search_path.get_path()):
            return  # not an mtlfw app
        try:
            from mtlfw.registry.plugins import entry_point_modules, listed_plugins, plugin_conf_dirs
        except ImportError:  # another mtlfw than this plugin's (a checkout ahead on sys.path): leave it be
            return

        modules = entry_point_modules() + listed_plugins(sys.argv[1:])
        for conf in plugin_conf_dirs(dict.fromkeys(modules)):
            search_path.append(provider="mtlfw-plugin", path=f"file://{conf}")
