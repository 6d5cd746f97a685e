"""Registries for every pluggable part of mtlfw, and plugin discovery."""

from mtlfw.registry.plugins import ENTRY_POINT_GROUP, PluginError, load_plugins
from mtlfw.registry.registry import Registry, RegistryError, config_dict

BACKBONES = Registry("backbone")
HEADS = Registry("head")
BALANCERS = Registry("balancer")
DATASETS = Registry("dataset")
LABELS = Registry("label")
STUDIES = Registry("study")

__all__ = [
    "BACKBONES",
    "BALANCERS",
    "DATASETS",
    "ENTRY_POINT_GROUP",
    "HEADS",
    "LABELS",
    "STUDIES",
    "PluginError",
    "Registry",
    "RegistryError",
    "config_dict",
    "load_plugins",
]
