"""A trained network as one graph, from voxels to every head's outputs: ONNX, or a
``torch.export`` program.

    python -m mtlfw.export ckpt=outputs/.../best.ckpt format=onnx          # best.onnx beside it
    python -m mtlfw.export ckpt=outputs/.../best.ckpt format=torch_export  # best.pt2 beside it

The graph takes one frame's voxels, ``features`` (N, C) float32 (the mean of the points in each
voxel, as :class:`mtlfw.ops.Voxelizer` gives them) and ``indices`` (N, 4) int64 (0, z, y, x)
in the checkpoint's grid, with N dynamic, and returns every head's raw outputs (before
decoding), named ``<task>/<key>`` (``fg``, ``od/heatmap``, ...). The kernel maps of the sparse
convolutions are computed inside the graph from ``indices`` (:mod:`mtlfw.ops.grid_ops`: standard
ONNX operators only), so any ONNX runtime runs it with no custom operator.

The ``torch.export`` program (``.pt2``) has the same inputs and outputs; its sparse convolutions,
kernel maps and plans are mtlfw's native kernels as PyTorch custom operators
(``torch.ops.mtlfw.*``, :mod:`mtlfw.ops.native.library`), so it computes exactly what the eager
network does (bit for bit) at the native kernels' speed; loading it needs ``import mtlfw.ops``
(:func:`load_program` does it).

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
from mtlfw.ops.sparse_tensor import SparseTensor


class VoxelNetwork(nn.Module):
    """A :class:`~mtlfw.model.MultiTaskModel`'s network, the same weights, on the sparse ops
    ``sparse_ops`` names: ``"grid"`` (:mod:`mtlfw.ops.grid_ops`, standard operators only: the
    ONNX export) or ``"native"`` (:mod:`mtlfw.ops`, the native kernels as custom operators:
    ``torch.export``). ``forward(features, indices)`` of one frame -> a tuple of every head's
    output tensors in :attr:`output_names` order (a head's dict flattened by key)."""

    def __init__(self, model, backbone_cfg: Mapping[str, Any], point_cloud_range, spatial_shape,
                 sparse_ops: str = "grid") -> None:
        from mtlfw.model import build_backbone
        from mtlfw.registry import config_dict

        super().__init__()
        if sparse_ops not in ("grid", "native"):
            raise ValueError(f"VoxelNetwork: sparse_ops={sparse_ops!r}: expected 'grid' or 'native'")
        cfg = config_dict(backbone_cfg)
        if cfg.get("name") != "unet3d":
            raise ValueError(f"export: the backbone is {cfg.get('name')!r}; the export covers UNet3D backbones "
                             "(the paper's network and the default run's)")
        self.sparse_ops = sparse_ops
        cfg["sparse_ops"] = grid_ops if sparse_ops == "grid" else "mtlfw"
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
        if self.sparse_ops == "grid":
            x = grid_ops.SparseConvTensor(features, indices, self.spatial_shape, 1)
        else:  # the inputs are checked before the graph (voxel_inputs); a traced check would be data-dependent
            x = SparseTensor(features, indices.int(), self.spatial_shape, 1, validate=False)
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
    onnx.helper.set_model_props(m, {"mtlfw": json.dumps(_metadata(predictor, names))})
    onnx.save(m, str(path))
    return names


def _metadata(predictor, names: list[str]) -> dict:
    """What the steps around an exported graph need: voxel size, range, features, grid, outputs, classes."""
    return {"voxel_size": list(predictor.voxelizer.voxel_size), "point_cloud_range": list(predictor.point_cloud_range),
            "max_points_per_voxel": predictor.voxelizer.max_points_per_voxel, "in_channels": predictor.in_channels,
            "spatial_shape": list(predictor.voxelizer.spatial_shape), "outputs": names,
            "classes": {t: list(predictor.model.heads[t].class_names) for t in predictor.detection_tasks}}


#: the metadata's name among a .pt2 file's extra files
PT2_METADATA = "mtlfw.json"


def export_program(predictor, path: str | Path, example: np.ndarray | Tensor) -> list[str]:
    """Write the predictor's network as a ``torch.export`` program (``.pt2``, fp32) to ``path``,
    traced on the scan ``example`` with the number of voxels dynamic; the output names, in order.
    The file's extra file :data:`PT2_METADATA` holds the metadata :func:`export_onnx` writes."""
    net = _network(predictor, "native")
    feats, idx = voxel_inputs(predictor, example)
    with torch.no_grad():
        net(feats, idx)  # fills output_names
        voxels = torch.export.Dim("voxels", min=2)
        program = torch.export.export(net, (feats, idx), dynamic_shapes=({0: voxels}, {0: voxels}), strict=False)
    names = list(net.output_names)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.export.save(program, str(path), extra_files={PT2_METADATA: json.dumps(_metadata(predictor, names))})
    return names


def load_program(path: str | Path) -> tuple[torch.export.ExportedProgram, dict]:
    """A ``.pt2`` file :func:`export_program` wrote, and its metadata. Registers mtlfw's custom
    operators first (the program calls them). The file is a program: load only one from a
    source you trust, as with any ``torch.export`` file."""
    import mtlfw.ops  # noqa: F401 - registers torch.ops.mtlfw.*

    extra = {PT2_METADATA: ""}
    program = torch.export.load(str(path), extra_files=extra)
    if not extra[PT2_METADATA]:
        raise ValueError(f"{path}: no {PT2_METADATA} among its extra files: not a program mtlfw exported")
    return program, json.loads(extra[PT2_METADATA])


def check_program(predictor, path: str | Path, scans) -> dict[str, float]:
    """Per output, the largest absolute difference between the ``.pt2`` program at ``path`` and
    the predictor's network in PyTorch (fp32), over ``scans`` (0 where the kernels agree bit for bit)."""
    program, meta = load_program(path)
    run = program.module()
    return _compare(predictor, meta["outputs"], scans, lambda f, i: [t.detach() for t in run(f, i)])


def check_onnx(predictor, path: str | Path, scans) -> dict[str, float]:
    """Per output, the largest absolute difference between onnxruntime (CPU) running the file
    at ``path`` and the predictor's network in PyTorch (fp32), over ``scans``."""
    import onnxruntime as ort

    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    names = [o.name for o in sess.get_outputs()]
    return _compare(predictor, names, scans, lambda f, i: [torch.from_numpy(o) for o in sess.run(
        None, {"features": f.cpu().numpy(), "indices": i.cpu().numpy()})])


def openvino_session(path: str | Path):
    """The ONNX file at ``path`` compiled by OpenVINO's runtime for the CPU in fp32 (its default
    on a CPU with bf16 units would be bf16): a callable ``(features, indices) -> outputs`` as
    numpy arrays in the file's output order. Needs ``pip install openvino``."""
    try:
        import openvino as ov
    except ImportError:
        raise ImportError("running the ONNX file on OpenVINO needs its runtime: pip install 'mtlfw[openvino]'") from None
    compiled = ov.Core().compile_model(str(path), "CPU", {"INFERENCE_PRECISION_HINT": "f32"})
    outputs = list(compiled.outputs)

    def run(features: np.ndarray, indices: np.ndarray) -> list[np.ndarray]:
        res = compiled({"features": features, "indices": indices})
        return [np.asarray(res[o]) for o in outputs]

    return run


def check_openvino(predictor, path: str | Path, scans) -> dict[str, float]:
    """As :func:`check_onnx`, with OpenVINO's runtime (CPU, fp32) running the file."""
    import onnx

    names = [o.name for o in onnx.load(str(path), load_external_data=False).graph.output]
    run = openvino_session(path)
    return _compare(predictor, names, scans, lambda f, i: [torch.from_numpy(o) for o in run(f.cpu().numpy(),
                                                                                         i.cpu().numpy())])


def _compare(predictor, names: list[str], scans, run) -> dict[str, float]:
    """The largest absolute difference per output between ``run(features, indices)`` and the
    predictor's network on each scan."""
    worst = dict.fromkeys(names, 0.0)
    for scan in scans:
        feats, idx = voxel_inputs(predictor, scan)
        got = [g.float().cpu().numpy() for g in run(feats, idx)]
        with torch.no_grad():
            ref = predictor.model(predictor.batch([predictor.crop(scan)]))
        for name, g in zip(names, got, strict=True):
            task, _, key = name.partition("/")
            r = (ref[task][key] if key else ref[task]).float().cpu().numpy()
            if r.shape != g.shape:
                raise ValueError(f"output {name} has shape {g.shape} in the exported graph, {r.shape} in PyTorch")
            worst[name] = max(worst[name], float(np.abs(g - r).max()) if g.size else 0.0)
    return worst


def _network(predictor, sparse_ops: str = "grid") -> VoxelNetwork:
    if predictor.model_config is None:
        raise ValueError("export: the predictor does not know its model's config (give Predictor its model_config, "
                         "or build it with Predictor.from_checkpoint)")
    net = VoxelNetwork(predictor.model, predictor.model_config["backbone"], predictor.point_cloud_range,
                       predictor.voxelizer.spatial_shape, sparse_ops)
    return net.to(predictor.device)
