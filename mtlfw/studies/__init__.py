"""The paper's experiments as commands (``python -m mtlfw.study NAME``), registered by name in
:data:`mtlfw.registry.STUDIES` (a plugin registers its own the same way)."""

from mtlfw.registry import STUDIES
from mtlfw.studies.base import Study
from mtlfw.studies.density import Density
from mtlfw.studies.efficiency import Efficiency
from mtlfw.studies.gradients import Gradients
from mtlfw.studies.loss_weights import LossWeights
from mtlfw.studies.stl_vs_mtl import STLvsMTL
from mtlfw.studies.task_count import TaskCount
from mtlfw.studies.training import TrainingStudy

STUDIES.register("efficiency")(Efficiency)
STUDIES.register("stl_vs_mtl")(STLvsMTL)
STUDIES.register("task_count")(TaskCount)
STUDIES.register("loss_weights")(LossWeights)
STUDIES.register("density")(Density)
STUDIES.register("gradients")(Gradients)

__all__ = ["Density", "Efficiency", "Gradients", "LossWeights", "STLvsMTL", "Study", "TaskCount", "TrainingStudy"]
