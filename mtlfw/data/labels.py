"""Point-wise labels are registered, so that a plugin can add a task with a label of its own.

A :class:`LabelSpec` says what a label is (name, dtype, per-point shape, ignore value) and how
the frame transforms treat it; data sets produce labels (or a spec derives its label from a
frame's raw per-point ``attributes``), and validation, collate, augmentation and the range
crop carry every registered label without knowing it. The six LidarMTL labels are registered
here the same way a plugin registers its own::

    from mtlfw.data.labels import LabelSpec, register_label

    register_label(LabelSpec("mat", "int", doc="what the ray hit", derive=material_of_point))
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from mtlfw.registry import LABELS

if TYPE_CHECKING:
    from mtlfw.data.frame import Frame

#: how a transform treats a label
TRANSFORM_KINDS = ("class", "height", "vector", "box_fraction")


@dataclass(frozen=True)
class LabelSpec:
    """One point-wise label.

    ``dtype``: "int" (class ids; ``-1`` = unknown) or "float" (NaN = unknown).
    ``shape``: the per-point shape, ``()`` for a scalar, ``(3,)`` for a vector.
    ``transform``: how augmentation treats it —

    * ``"class"``: unchanged by every transform (a class or a flag);
    * ``"height"``: a height in metres, scaled with the scene by global scaling;
    * ``"vector"``: an ego-frame vector (x, y[, z]): rotates with the frame about z, flips its
      y with a mirror about x, scales with the scene;
    * ``"box_fraction"``: a position in an object's box normalised to [0, 1] per axis (the
      box frame turns with the object, so only a mirror changes it: y -> 1 - y).

    ``derive``: optional ``frame -> array | None``, to make the label from what a frame
    already holds (its points, boxes, ``attributes``) when the data set does not provide it;
    None (or a None result) leaves it absent for that frame, so its task is skipped there.
    A subclass may override :meth:`flip_y`, :meth:`rotate_z`, :meth:`scale` and
    :meth:`translate_z` instead.
    """

    name: str
    dtype: str
    shape: tuple[int, ...] = ()
    transform: str = "class"
    derive: Callable[[Frame], np.ndarray | None] | None = field(default=None, compare=False)
    doc: str = ""

    def __post_init__(self) -> None:
        if self.dtype not in ("int", "float"):
            raise ValueError(f"label {self.name!r}: dtype must be 'int' or 'float', got {self.dtype!r}")
        if self.transform not in TRANSFORM_KINDS:
            raise ValueError(f"label {self.name!r}: transform must be one of {TRANSFORM_KINDS}, got {self.transform!r}")
        object.__setattr__(self, "shape", tuple(int(s) for s in self.shape))
        if self.transform in ("vector", "box_fraction") and (len(self.shape) != 1 or self.shape[0] < 2 or self.dtype != "float"):
            raise ValueError(f"label {self.name!r}: a {self.transform!r} label is float with shape (2,) or (3,), "
                             f"got {self.dtype} {self.shape}")

    @property
    def ignore(self) -> float | int:
        """The value that marks a point whose label is unknown."""
        return -1 if self.dtype == "int" else float("nan")

    @property
    def numpy_dtype(self) -> np.dtype:
        """The dtype of the label in a batch (int64 / float32)."""
        return np.dtype(np.int64 if self.dtype == "int" else np.float32)

    def point_shape(self, n: int) -> tuple[int, ...]:
        return (n, *self.shape)

    def check(self, value: np.ndarray, n: int, source: str) -> None:
        """Raise a ValueError naming ``source`` and the label when ``value`` does not fit."""
        want = self.point_shape(n)
        if not isinstance(value, np.ndarray) or value.shape != want:
            raise ValueError(f"{source}: label {self.name!r} must have shape {want}, got {getattr(value, 'shape', type(value))}")
        if self.dtype == "int" and not np.issubdtype(value.dtype, np.integer) and value.dtype != np.bool_:
            raise ValueError(f"{source}: label {self.name!r} must be an integer array, got {value.dtype}")
        if self.dtype == "float" and not np.issubdtype(value.dtype, np.floating):
            raise ValueError(f"{source}: label {self.name!r} must be a float array, got {value.dtype}")

    def unknown(self, n: int) -> np.ndarray:
        """An all-unknown label for ``n`` points (for frames without it)."""
        return np.full(self.point_shape(n), self.ignore, dtype=self.numpy_dtype)

    # ----- how the frame transforms treat the label (identity unless the kind says otherwise)
    def flip_y(self, value: np.ndarray) -> np.ndarray:
        if self.transform == "vector":
            value = value.copy()
            value[:, 1] = -value[:, 1]
        elif self.transform == "box_fraction":
            value = value.copy()
            value[:, 1] = 1.0 - value[:, 1]
        return value

    def rotate_z(self, value: np.ndarray, angle: float) -> np.ndarray:
        if self.transform != "vector":
            return value
        c, s = np.cos(angle), np.sin(angle)
        out = value.copy()
        out[:, 0] = c * value[:, 0] - s * value[:, 1]
        out[:, 1] = s * value[:, 0] + c * value[:, 1]
        return out

    def translate_z(self, value: np.ndarray, dz: np.ndarray | float) -> np.ndarray:
        """The label of points moved up by ``dz`` metres (per point or one for all), the scene
        under them with them (ground-truth sampling): a height moves, all else is unchanged."""
        if self.transform == "height":
            return (value + np.asarray(dz, np.float32)).astype(value.dtype, copy=False)
        return value

    def scale(self, value: np.ndarray, factor: float) -> np.ndarray:
        if self.transform in ("height", "vector"):
            return (value * np.float32(factor)).astype(value.dtype, copy=False)
        return value


def register_label(spec: LabelSpec) -> LabelSpec:
    """Register ``spec`` under its name (a name that is taken is an error naming both)."""
    LABELS.register(spec.name, spec)
    return spec


def label_spec(name: str) -> LabelSpec:
    """The registered spec of ``name``; an unknown name lists the registered labels."""
    return LABELS.get(name)


def derive_labels(frame: Frame, names) -> Frame:
    """``frame`` with each label of ``names`` that it lacks derived by its spec, where it can be."""
    from dataclasses import replace

    added = {}
    for name in names:
        if name in frame.labels or name not in LABELS:
            continue
        spec = label_spec(name)
        if spec.derive is None:
            continue
        value = spec.derive(frame)
        if value is not None:
            added[name] = np.asarray(value)
    return replace(frame, labels={**frame.labels, **added}) if added else frame


FG = register_label(LabelSpec("fg", "int", doc="foreground: the point lies inside an object box (1) or not (0)"))
IP = register_label(LabelSpec("ip", "float", (3,), "box_fraction",
                              doc="intra-object part location: the point's position in its box, [0, 1]^3; NaN off foreground"))
DA = register_label(LabelSpec("da", "int", doc="drivable area: on the drivable surface and not an object"))
GC = register_label(LabelSpec("gc", "int", doc="ground: a return from the ground surface"))
GH = register_label(LabelSpec("gh", "float", (), "height", doc="ground height under the point, metres in the ego frame"))


def _semantic_from_material(frame: Frame) -> np.ndarray | None:
    from mtlfw.data.semantic import semantic_from_material

    return semantic_from_material(frame)


SEM = register_label(LabelSpec("sem", "int", doc="semantic class: an index into the data set's class list "
                               "(data.sem_classes, mtlfw.data.semantic); -1 unknown", derive=_semantic_from_material))
BUILTIN_LABELS = ("fg", "ip", "da", "gc", "gh", "sem")
