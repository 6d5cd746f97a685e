"""A trained network as a function: checkpoint in, scans in, typed results out.

    from mtlfw import Predictor

    predictor = Predictor.from_checkpoint("outputs/.../checkpoints/best.ckpt")
    result = predictor(points)           # (N, 3+F) numpy array or tensor, ego frame
    result.detections["od"].boxes        # (M, 7) x, y, z, l, w, h, yaw
    result.points["fg"]                  # (N,) foreground probability, NaN off the grid

The voxel grid, the range, the features per point and the classes come from the checkpoint.
Nothing here imports Lightning: a process that only predicts starts in the time it takes to
import torch and the heads.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from mtlfw.data.batch import Batch
from mtlfw.data.frame import Frame
from mtlfw.ops import Voxelizer

#: what the first values of a point are, for messages (the data configs' ``point_features``)
FEATURE_NAMES = ("x", "y", "z", "intensity", "time lag")


@dataclass(frozen=True)
class Detections:
    """One detection head's boxes for one scan, ranked by score.

    boxes: (M, 7) float32 x, y, z_center, length, width, height, yaw (ego frame, metres,
        radians from x towards y); scores: (M,) float32 in [0, 1]; labels: (M,) int64 index
        into ``class_names``."""

    boxes: np.ndarray
    scores: np.ndarray
    labels: np.ndarray
    class_names: tuple[str, ...]

    def __len__(self) -> int:
        return int(self.boxes.shape[0])

    @property
    def names(self) -> list[str]:
        """The class name of each box."""
        return [self.class_names[int(c)] for c in self.labels]


@dataclass(frozen=True)
class Prediction:
    """Every head's result for one scan, aligned with the points it was given.

    points: per point-wise head, an array with one row per input point: probabilities for
        FG / DA / GC, metres for GH, [0, 1]^3 for IP, class indices for semantic heads (names
        in ``classes``). A point the network did not see (outside the range, a non-finite
        value, beyond ``max_points_per_voxel`` in its voxel) holds NaN (-1 for classes).
    detections: per detection head, its :class:`Detections`.
    seen: (N,) bool, the points whose voxel the network saw (where ``points`` is defined).
    in_range: (N,) bool, the points that were finite and inside the checkpoint's range.
    other: per head whose decoded output is neither of the above (a plugin's), the arrays its
        :meth:`~mtlfw.heads.base.Head.export` writes for this scan (over the points in range).
    """

    points: dict[str, np.ndarray]
    detections: dict[str, Detections]
    seen: np.ndarray
    in_range: np.ndarray
    classes: dict[str, tuple[str, ...]] = field(default_factory=dict)
    other: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)

    @property
    def num_points(self) -> int:
        return int(self.seen.shape[0])

    def __getitem__(self, task: str) -> np.ndarray | Detections | dict[str, np.ndarray]:
        for d in (self.points, self.detections, self.other):
            if task in d:
                return d[task]
        raise KeyError(f"no head {task!r} in this prediction; heads: {sorted([*self.points, *self.detections, *self.other])}")

    @property
    def tasks(self) -> list[str]:
        return [*self.detections, *self.points, *self.other]


class Predictor:
    """A network and the voxel grid it was trained on, ready to run on scans.

    ``model``: a :class:`~mtlfw.model.MultiTaskModel`; ``data_spec``: the data settings that
    define it (``voxel_size``, ``point_cloud_range``, ``max_points_per_voxel``), as a checkpoint
    keeps them; ``model_config``: the model's config (``{backbone: ..., heads: ...}``, as the
    checkpoint's hyper_parameters hold it): the values per point the backbone reads
    (``backbone.in_channels``; None or absent: not checked beyond x, y, z), and what
    :mod:`mtlfw.inference.export` rebuilds the network from; ``device``: where the network runs
    (inputs are moved there); ``precision``: ``fp32``, ``bf16`` (autocast; outputs stay fp32) or
    ``auto`` (bf16 on a CPU with bf16 units, as training's default, else fp32); ``compile``: a
    ``torch.compile`` backend (``"inductor"``, ...) to run the network through
    (:func:`mtlfw.ops.compile_module`: one graph, sparse convolutions included; the first scan
    waits for the compilation), or None (eager, the default).
    """

    def __init__(self, model, data_spec: Mapping[str, Any], model_config: Mapping[str, Any] | None = None,
                 device: str | torch.device = "cpu", precision: str = "auto", compile: str | None = None) -> None:
        from mtlfw.registry import config_dict

        missing = [k for k in ("voxel_size", "point_cloud_range") if data_spec.get(k) is None]
        if missing:
            raise ValueError(f"Predictor: the data settings lack {', '.join(missing)} (a checkpoint written since "
                             "format 2 keeps them in hyper_parameters.data_spec)")
        self.device = torch.device(device)
        #: the model's config (backbone and heads, as the checkpoint's hyper_parameters hold it),
        #: for the exporters
        self.model_config = dict(model_config) if model_config is not None else None
        self.precision = _precision(precision, self.device)
        self.model = model.eval().to(self.device)
        if compile is not None:
            from mtlfw.ops import compile_module

            self._network = compile_module(self.model, backend=compile)
        else:
            self._network = self.model
        self.data_spec = dict(data_spec)
        self.point_cloud_range = tuple(float(v) for v in data_spec["point_cloud_range"])
        self.voxelizer = Voxelizer(data_spec["voxel_size"], self.point_cloud_range, None,
                                   data_spec.get("max_points_per_voxel"))
        in_channels = config_dict(config_dict(model_config or {}).get("backbone") or {}).get("in_channels")
        self.in_channels = None if in_channels is None else int(in_channels)
        heads = model.heads
        self.detection_tasks = [t for t, h in heads.items() if getattr(h, "class_names", ())]
        classes = {t: tuple(h.class_names) for t, h in heads.items() if t in self.detection_tasks}
        self.class_names = next(iter(classes.values()), ())
        self._point_shapes: dict[str, tuple[tuple[int, ...], np.dtype]] | None = None
        self.classes = {t: tuple(h.classes) for t, h in heads.items() if isinstance(getattr(h, "classes", None), (list, tuple))}

    @classmethod
    def from_checkpoint(cls, path: str | Path, device: str | torch.device = "cpu", precision: str = "auto",
                        plugins: Sequence[str] = (), compile: str | None = None
                        ) -> Predictor:
        """The network of an mtlfw checkpoint (read as data, never code), with the built-in heads
        and ``plugins`` (modules that register a plugin's heads or backbone; entry-point plugins
        load by themselves) registered."""
        from mtlfw.checkpoint import check_format, read_mtlfw_checkpoint
        from mtlfw.model import MultiTaskModel
        from mtlfw.registry import RegistryError, config_dict, load_plugins

        _register_model_parts()
        load_plugins(list(plugins))
        ckpt = read_mtlfw_checkpoint(path)
        check_format(ckpt, path)
        hp = ckpt["hyper_parameters"]
        model_cfg = config_dict(hp["model"])
        try:
            model = MultiTaskModel(**model_cfg)
        except RegistryError as e:
            raise RegistryError(f"{path}: {e}; load the plugin that registers it (plugins=[<module>])") from None
        state = {k[len("model."):]: v for k, v in ckpt["state_dict"].items() if k.startswith("model.")}
        try:
            model.load_state_dict(state)
        except RuntimeError as e:
            raise ValueError(f"{path}: its weights do not fit the model its hyper_parameters describe: {e}") from None
        return cls(model, dict(hp.get("data_spec") or {}), model_cfg, device, precision, compile)

    # ------------------------------------------------------------------ inputs

    def as_points(self, scan: Any, name: str = "points") -> Tensor:
        """One scan as a float32 (N, C) tensor on the predictor's device, checked."""
        if isinstance(scan, Frame):
            scan = scan.points
        if isinstance(scan, np.ndarray):
            if not (np.issubdtype(scan.dtype, np.floating) or np.issubdtype(scan.dtype, np.integer)):
                raise TypeError(f"Predictor: {name} has dtype {scan.dtype}; expected a numeric (N, C) array of "
                                f"{self._features()} per point")
            t = torch.from_numpy(np.ascontiguousarray(scan, dtype=np.float32))
        elif isinstance(scan, Tensor):
            if scan.is_complex() or scan.dtype == torch.bool:
                raise TypeError(f"Predictor: {name} has dtype {scan.dtype}; expected real (N, C) values")
            t = scan.detach().float()
        else:
            raise TypeError(f"Predictor: {name} is a {type(scan).__name__}; expected an (N, C) numpy array or tensor of "
                            f"{self._features()} per point, or a Frame")
        if t.ndim != 2:
            raise ValueError(f"Predictor: {name} has shape {tuple(t.shape)}; expected (N, C) with C = "
                             f"{self.in_channels or '3+'} ({self._features()})")
        want = self.in_channels
        if (want is not None and t.shape[1] != want) or t.shape[1] < 3:
            raise ValueError(f"Predictor: {name} has {t.shape[1]} values per point; this model reads "
                             f"{want or '3 or more'} ({self._features()}); select or add columns to match")
        return t.to(self.device)

    def _features(self) -> str:
        n = self.in_channels or 3
        return ", ".join(FEATURE_NAMES[:n]) + (f" and {n - len(FEATURE_NAMES)} more" if n > len(FEATURE_NAMES) else "")

    def in_range(self, pts: Tensor) -> Tensor:
        """The points that are finite and inside the range (min <= p < max), as the evaluation's
        range crop keeps them."""
        r = self.point_cloud_range
        xyz = pts[:, :3]
        lo = torch.tensor(r[:3], device=pts.device)
        hi = torch.tensor(r[3:], device=pts.device)
        return torch.isfinite(pts).all(dim=1) & (xyz >= lo).all(dim=1) & (xyz < hi).all(dim=1)

    def crop(self, scan: Any) -> Tensor:
        """One scan's points that the network sees (checked, finite, in the range), as the
        evaluation's range crop keeps them."""
        pts = self.as_points(scan)
        return pts[self.in_range(pts)]

    # ------------------------------------------------------------------ running

    def batch(self, points: Sequence[Tensor]) -> Batch:
        """The network's input for scans already cropped to the range (float32 (N_i, C) on the
        device): voxelized, no labels, one frame each."""
        vox = self.voxelizer(list(points))
        empty_boxes = torch.zeros((0, 7), device=self.device)
        counts = torch.tensor([int(p.shape[0]) for p in points], device=self.device)
        return Batch(points=torch.cat(list(points)),
                     point_batch=torch.repeat_interleave(torch.arange(len(points), device=self.device), counts),
                     point2voxel=vox.point2voxel, voxels=vox.to_sparse(), labels={},
                     boxes=[empty_boxes] * len(points),
                     box_labels=[torch.zeros((0,), dtype=torch.long, device=self.device)] * len(points),
                     batch_size=len(points), class_names=self.class_names or ("VEHICLE", "PEDESTRIAN"),
                     meta=[{} for _ in points])

    @torch.no_grad()
    def run(self, points: Sequence[Tensor]) -> tuple[Batch, dict[str, Any]]:
        """(batch, every head's decoded output) for scans already cropped to the range (each with
        a point at least): what :meth:`__call__` and the predict command build on."""
        from mtlfw.apps.common import autocast

        batch = self.batch(points)
        with autocast(self.precision, self.device):
            return batch, self.model.decode(self._network(batch), batch)

    def __call__(self, scans: Any) -> Prediction | list[Prediction]:
        """Predict one scan (an (N, 3+F) array or tensor, or a :class:`Frame`) or a list of them
        (one batch: a list of results)."""
        if isinstance(scans, (list, tuple)):
            if not scans:
                return []
            return self._predict([self.as_points(s, f"scans[{i}]") for i, s in enumerate(scans)])
        return self._predict([self.as_points(scans, "points")])[0]

    def stream(self, scans: Iterable[Any]) -> Iterator[Prediction]:
        """One result per scan of a sequence (an iterator of arrays, tensors or Frames), computed
        as each arrives."""
        for i, s in enumerate(scans):
            yield self._predict([self.as_points(s, f"scan {i}")])[0]

    def _predict(self, pts: list[Tensor]) -> list[Prediction]:
        keeps = [self.in_range(p) for p in pts]
        cropped = [p[k] for p, k in zip(pts, keeps, strict=True)]
        live = [i for i, c in enumerate(cropped) if c.shape[0] > 0]
        results: list[Prediction | None] = [None] * len(pts)
        if live:
            batch, preds = self.run([cropped[i] for i in live])
            start = 0
            for j, i in enumerate(live):  # the batch's points are the live scans' in turn
                rows = slice(start, start + int(cropped[i].shape[0]))
                results[i] = self._result(batch, preds, j, rows, keeps[i])
                start = rows.stop
        for i, r in enumerate(results):
            if r is None:  # no point in range: nothing to run; every output undefined, no box
                results[i] = self._empty(keeps[i])
        return results  # type: ignore[return-value]

    # ------------------------------------------------------------------ outputs

    def _result(self, batch: Batch, preds: dict[str, Any], j: int, rows: slice, keep: Tensor) -> Prediction:
        """Scan ``j`` of a batch (its points: ``rows`` of the batch's) as a :class:`Prediction`
        over its input points (``keep``: those that were cropped in)."""
        keep_np = keep.cpu().numpy()
        idx = np.flatnonzero(keep_np)
        n = keep_np.shape[0]
        seen = np.zeros(n, dtype=bool)
        seen[idx] = (batch.point2voxel[rows] >= 0).cpu().numpy()
        points: dict[str, np.ndarray] = {}
        detections: dict[str, Detections] = {}
        other: dict[str, dict[str, np.ndarray]] = {}
        n_batch = batch.points.shape[0]
        for task, p in preds.items():
            head = self.model.heads[task]
            if task in self.detection_tasks and isinstance(p, list) and isinstance(p[j], dict) and "boxes" in p[j]:
                d = p[j]
                detections[task] = Detections(d["boxes"].float().cpu().numpy(), d["scores"].float().cpu().numpy(),
                                              d["labels"].long().cpu().numpy(), tuple(head.class_names))
            elif isinstance(p, Tensor) and p.ndim >= 1 and p.shape[0] == n_batch:
                v = p[rows].cpu().numpy()
                full = np.full((n, *v.shape[1:]), np.nan if v.dtype.kind == "f" else -1, dtype=v.dtype)
                full[idx] = v
                points[task] = full
            else:
                other[task] = head.export(p, batch, j, task).arrays
        return Prediction(points, detections, seen, keep_np, dict(self.classes), other)

    def _empty(self, keep: Tensor) -> Prediction:
        """The result of a scan with no point in range: no box, every per-point output undefined
        (shaped as the heads give it, learnt once from a probe of one point)."""
        n = int(keep.shape[0])
        if self._point_shapes is None:
            r = self.point_cloud_range
            probe = torch.tensor([[(r[i] + r[i + 3]) / 2 for i in range(3)] + [0.0] * ((self.in_channels or 3) - 3)],
                                 device=self.device)
            _, preds = self.run([probe])
            shapes = {}
            for task, p in preds.items():
                if task not in self.detection_tasks and isinstance(p, Tensor) and p.shape[0] == 1:
                    shapes[task] = (tuple(p.shape[1:]), p.cpu().numpy().dtype)
            self._point_shapes = shapes
        points = {t: np.full((n, *shape), np.nan if dt.kind == "f" else -1, dtype=dt)
                  for t, (shape, dt) in self._point_shapes.items()}
        detections = {t: Detections(np.zeros((0, 7), np.float32), np.zeros((0,), np.float32), np.zeros((0,), np.int64),
                                    tuple(self.model.heads[t].class_names)) for t in self.detection_tasks}
        return Prediction(points, detections, np.zeros(n, bool), keep.cpu().numpy(), dict(self.classes))


def _precision(precision: str, device: torch.device) -> str:
    from mtlfw.apps.common import PRECISIONS

    if precision == "auto":
        if device.type != "cpu":
            return "fp32"
        from mtlfw.resolvers import cpu_precision

        return "bf16" if cpu_precision() == "bf16-mixed" else "fp32"
    if precision not in PRECISIONS:
        raise ValueError(f"Predictor: precision={precision!r}; expected auto or one of {', '.join(PRECISIONS)}")
    return precision


def _register_model_parts() -> None:
    """The built-in backbones, heads and labels (what a model needs; not the data sets, whose
    module imports Lightning)."""
    import mtlfw.backbones
    import mtlfw.data.labels
    import mtlfw.heads  # noqa: F401
