"""A plugin module listed in the config (``plugins: [mtlfw_demo_plugin_cfg]``)."""

from mtlfw.heads.point import GroundHeightHead
from mtlfw.registry import HEADS


@HEADS.register("gh_from_config_plugin")
class ConfigPluginGroundHeight(GroundHeightHead):
    pass
