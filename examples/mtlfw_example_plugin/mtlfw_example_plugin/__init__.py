"""An mtlfw plugin, as a user writes one in a package of their own: a new task with its own
label (``mat``, what each ray hit: :mod:`.material`), a backbone (``tiny_sparse``:
:mod:`.backbone`), a variant of a built-in head (``mlp_fg``), and config groups of its own
(``conf/task/mat.yaml``, ``conf/model/tiny_sparse.yaml``), which the apps find on Hydra's
search path.

mtlfw imports it through the ``mtlfw.plugins`` entry point its ``pyproject.toml`` declares
(``pip install -e examples/mtlfw_example_plugin``), or a ``plugins=[mtlfw_example_plugin]``
override.
"""

from torch import nn

from mtlfw.heads.point import ForegroundHead
from mtlfw.registry import HEADS
from mtlfw_example_plugin import backbone, material  # noqa: F401  (register mat and tiny_sparse)


@HEADS.register("mlp_fg")
class MLPForegroundHead(ForegroundHead):
    """Foreground from a two-layer MLP instead of a single linear layer."""

    def __init__(self, in_channels: int = 16, hidden: int = 32) -> None:
        super().__init__(in_channels)
        self.mlp = nn.Sequential(nn.Linear(in_channels, hidden), nn.ReLU(), nn.Linear(hidden, 1))

    def forward(self, features):
        return self.mlp(features.voxel.features)
