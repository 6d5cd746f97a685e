"""Kept for configs that name ``mtlfw.hydra_callbacks.SweepSummary``; see :mod:`mtlfw.apps.sweep`."""

from mtlfw.apps.sweep import SweepSummary

__all__ = ["SweepSummary"]
