"""A trained network as one ONNX graph, from voxels to every head's outputs.

    python -m mtlfw.export ckpt=outputs/.../best.ckpt format=onnx      # best.onnx beside it

The graph takes one frame's voxels, ``features`` (N, C) float32 (the mean of the points in each
voxel, as :class:`mtlfw.ops.Voxelizer` gives them) and ``indices`` (N, 4) int64 (0, z, y, x)
in the checkpoint's grid, with N dynamic, and returns every head's raw outputs (before
decoding), named ``<task>/<key>`` (``fg``, ``od/heatmap``, ...). The kernel maps of the sparse
convolutions are computed inside the graph from ``indices`` (:mod:`mtlfw.ops.grid_ops`: standard
ONNX operators only), so any ONNX runtime runs it with no custom operator.

Before and after the graph, as :class:`~mtlfw.inference.Predictor` does: the range crop and the
voxelizer (:class:`mtlfw.ops.Voxelizer`: ``point2voxel`` hands each point its voxel's row) and
each head's ``decode`` (:class:`VoxelNetwork` names the outputs it reads).
"""

from __future__ import annotations

import copy
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from mtlfw.ops import grid_ops


class VoxelNetwork(nn.Module):
    """A :class:`~mtlfw.model.MultiTaskModel`'s network on :mod:`mtlfw.ops.grid_ops`, the same
    weights: ``forward(features, indices)`` of one frame -> a tuple of every head's output
    tensors in :attr:`output_names` order (a head's dict flattened by key)."""

    def __init__(self, model, backbone_cfg: Mapping[str, Any], point_cloud_range, spatial_shape) -> None:
        from mtlfw.model import build_backbone
        from mtlfw.registry import config_dict

        super().__init__()
        cfg = config_dict(backbone_cfg)
        if cfg.get("name") != "unet3d":
            raise ValueError(f"export: the backbone is {cfg.get('name')!r}; the ONNX export covers UNet3D backbones "
                             "(the paper's network and the default run's)")
        cfg["sparse_ops"] = grid_ops
        self.backbone = build_backbone(cfg, set(model.spec.provides))
        self.backbone.load_state_dict(model.backbone.state_dict())
        self.heads = copy.deepcopy(model.heads)
        r = [float(v) for v in point_cloud_range]
        for h in self.heads.values():
            if hasattr(h, "bev_extent"):  # the ground-height head's lowest returns on the range's fixed grid
                h.bev_extent = (r[0], r[1], r[3], r[4])
        self.spatial_shape = tuple(int(s) for s in spatial_shape)
        self.output_names: list[str] = []
        self.eval()

    def forward(self, features: Tensor, indices: Tensor) -> tuple[Tensor, ...]:
        x = grid_ops.SparseConvTensor(features, indices, self.spatial_shape, 1)
        feats = self.backbone(x)
        outs, names = [], []
        for task, head in self.heads.items():
            o = head(feats)
            if isinstance(o, Tensor):
                outs.append(o)
                names.append(task)
            elif isinstance(o, dict):
                for k, v in o.items():
                    if isinstance(v, Tensor):
                        outs.append(v)
                        names.append(f"{task}/{k}")
            else:
                raise TypeError(f"export: head {task!r} returns a {type(o).__name__}; expected a tensor or a dict of them")
        self.output_names = names
        return tuple(outs)


def voxel_inputs(predictor, points: np.ndarray | Tensor) -> tuple[Tensor, Tensor]:
    """(features, indices) of one scan, as the exported graph takes them: cropped to the range
    and voxelized as the Predictor does."""
    v = predictor.voxelizer([predictor.crop(points)]).to_sparse()
    return v.features.float(), v.indices.long()


def export_onnx(predictor, path: str | Path, example: np.ndarray | Tensor, opset: int = 18) -> list[str]:
    """Write the predictor's network as ONNX to ``path``, traced on the scan ``example``; the
    output names, in order. The file's metadata (``metadata_props``) holds, as JSON, what the
    steps around the graph need: ``voxel_size``, ``point_cloud_range``, ``max_points_per_voxel``,
    ``in_channels``, ``spatial_shape``, ``classes`` (per detection head), ``outputs``."""
    try:
        import onnx
    except ImportError:
        raise ImportError("the ONNX export needs onnx and onnxruntime: pip install 'mtlfw[export]'") from None
    net = _network(predictor)
    feats, idx = voxel_inputs(predictor, example)
    with torch.no_grad():
        net(feats, idx)  # fills output_names
    names = list(net.output_names)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    import warnings

    with warnings.catch_warnings(), torch.no_grad():
        warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)
        warnings.filterwarnings("ignore", category=DeprecationWarning)
        warnings.filterwarnings("ignore", category=FutureWarning)
        torch.onnx.export(net, (feats, idx), str(path), input_names=["features", "indices"], output_names=names,
                          dynamic_axes={"features": {0: "voxels"}, "indices": {0: "voxels"},
                                        **{n: {0: "rows"} for n in names}},
                          opset_version=opset, dynamo=False)
    m = onnx.load(str(path))
    meta = {"voxel_size": list(predictor.voxelizer.voxel_size), "point_cloud_range": list(predictor.point_cloud_range),
            "max_points_per_voxel": predictor.voxelizer.max_points_per_voxel, "in_channels": predictor.in_channels,
            "spatial_shape": list(predictor.voxelizer.spatial_shape), "outputs": names,
            "classes": {t: list(predictor.model.heads[t].class_names) for t in predictor.detection_tasks}}
    onnx.helper.set_model_props(m, {"mtlfw": json.dumps(meta)})
    onnx.save(m, str(path))
    return names


def check_onnx(predictor, path: str | Path, scans) -> dict[str, float]:
    """Per output, the largest absolute difference between onnxruntime (CPU) running the file
    at ``path`` and the predictor's network in PyTorch (fp32), over ``scans``."""
    import onnxruntime as ort

    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    names = [o.name for o in sess.get_outputs()]
    worst = dict.fromkeys(names, 0.0)
    for scan in scans:
        feats, idx = voxel_inputs(predictor, scan)
        got = sess.run(None, {"features": feats.cpu().numpy(), "indices": idx.cpu().numpy()})
        with torch.no_grad():
            ref = predictor.model(predictor.batch([predictor.crop(scan)]))
        for name, g in zip(names, got, strict=True):
            task, _, key = name.partition("/")
            r = (ref[task][key] if key else ref[task]).float().cpu().numpy()
            if r.shape != g.shape:
                raise ValueError(f"{path}: output {name} has shape {g.shape} on onnxruntime, {r.shape} in PyTorch")
            worst[name] = max(worst[name], float(np.abs(g - r).max()) if g.size else 0.0)
    return worst


def _network(predictor) -> VoxelNetwork:
    if predictor.model_config is None:
        raise ValueError("export: the predictor does not know its model's config (give Predictor its model_config, "
                         "or build it with Predictor.from_checkpoint)")
    net = VoxelNetwork(predictor.model, predictor.model_config["backbone"], predictor.point_cloud_range,
                       predictor.voxelizer.spatial_shape)
    return net.to(predictor.device)
