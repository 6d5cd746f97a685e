"""The BEV anchor head: shapes, loss, decoding, composition errors."""

import math

import numpy as np
import pytest
import torch

from mtlfw.data.batch import collate_frames
from mtlfw.data.synthetic import generate_frame
from mtlfw.data.transforms import RangeCrop
from mtlfw.heads.anchors import direction_target
from mtlfw.model import MultiTaskModel
from mtlfw.ops import Voxelizer
from mtlfw.resolvers import grid_shape
from mtlfw.train import register_builtin

PCR = (0.0, -40.0, -1.5, 70.4, 40.0, 4.0)
VOX = (0.2, 0.2, 0.2)


@pytest.fixture(scope="module")
def batch():
    f = RangeCrop(PCR)(generate_frame(4, beams=32))
    return collate_frames([f], Voxelizer(VOX, PCR))


def _model(backbone="unet3d"):
    register_builtin()
    bb = {"name": backbone, "grid_shape": grid_shape(PCR, VOX)}
    if backbone == "unet3d":
        bb["bev"] = True
    return MultiTaskModel(bb, {"od": {"name": "od", "point_cloud_range": PCR,
                                      "bev_backbone": {"filters": [32, 64], "upsample_filters": [32, 32]}}})


def test_forward_loss_and_backward(batch):
    model = _model()
    out = model(batch)["od"]
    h, w = (int(v) for v in out["shape"])
    assert (h, w) == (50, 44)  # 80 m x 70.4 m at 0.2 m voxels, BEV stride 8
    assert out["cls"].shape == (1, h * w * 4, 2) and out["box"].shape == (1, h * w * 4, 7)
    loss = model.losses({"od": out}, batch)["od"]
    assert torch.isfinite(loss) and loss > 0
    loss.backward()
    assert model.heads["od"].conv_box.weight.grad.abs().sum() > 0


def test_decode_returns_the_anchor_box_for_a_confident_zero_residual(batch):
    model = _model().eval()
    head = model.heads["od"]
    with torch.no_grad():
        out = model(batch)["od"]
    h, w = (int(v) for v in out["shape"])
    anchors, _ = head.anchors_for((h, w), "cpu")
    out = {k: v.clone() for k, v in out.items()}
    out["cls"][:] = -10.0
    out["box"][:] = 0.0
    i = (10 * w + 20) * 4 + 1  # the 90-degree vehicle anchor of cell (10, 20)
    out["cls"][0, i, 0] = 5.0
    out["cls"][0, i + 4 * w, 0] = 4.0  # its neighbour in y overlaps it (IoU 0.48): suppressed by NMS
    out["dir"][:] = 0.0
    out["dir"][0, i] = torch.tensor([0.0, 3.0])  # direction bin 1: heading flipped by pi
    det = head.decode(out, batch)[0]
    assert det["boxes"].shape[0] == 1 and det["labels"].tolist() == [0]
    assert det["scores"][0] == pytest.approx(1 / (1 + math.exp(-5)))
    box = det["boxes"][0]
    assert torch.allclose(box[:6], anchors[i, :6], atol=1e-5)
    assert direction_target(box[6:7]).item() == 1
    assert math.isclose(abs(math.remainder(box[6].item() - anchors[i, 6].item(), math.pi)), 0.0, abs_tol=1e-5)


def test_empty_frame_has_labels_and_gives_a_finite_loss():
    from mtlfw.data.frame import Frame

    register_builtin()
    empty = Frame(points=np.random.default_rng(0).uniform([1, -5, 0, 0], [20, 5, 1, 1], (500, 4)).astype(np.float32))
    b = collate_frames([empty], Voxelizer(VOX, PCR))
    model = _model()
    assert model.heads["od"].has_labels(b)
    loss = model.losses(model(b), b)["od"]
    assert torch.isfinite(loss)


def test_composition_errors():
    register_builtin()
    with pytest.raises(ValueError, match="needs 'bev' features, but backbone 'unet3d' provides only \\['voxel'\\]"):
        MultiTaskModel({"name": "unet3d", "bev": False, "grid_shape": [28, 400, 352]}, {"od": {"name": "od", "point_cloud_range": PCR}})
    with pytest.raises(ValueError, match="needs 'voxel' features, but backbone 'lidarbev'"):
        MultiTaskModel({"name": "lidarbev", "grid_shape": [28, 400, 352]}, {"fg": {"name": "fg"}})
    with pytest.raises(ValueError, match="no anchor for class"):
        _m = MultiTaskModel({"name": "lidarbev", "grid_shape": [28, 400, 352]},
                            {"od": {"name": "od", "point_cloud_range": PCR, "class_names": ["CYCLIST"]}})
    with pytest.raises(ValueError, match="too small for the BEV branch"):
        MultiTaskModel({"name": "lidarbev", "grid_shape": [8, 400, 352]}, {"od": {"name": "od", "point_cloud_range": PCR}})


def _fit_and_decode(model, batch, steps, converged: float | None = None):
    """Adam steps on one batch; returns the losses and the eval-mode detections of frame 0.
    ``converged``: stop early, once the loss is below that fraction of the first step's (then
    ``steps`` is the most that are taken), so that a test reads a fitted model, not the state
    at a step count where a CPU's float order decides which side of a bound it lands on."""
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(steps):
        loss = model.losses(model(batch), batch)["od"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
        if converged is not None and losses[-1] < converged * losses[0]:
            break
    model.eval()
    with torch.no_grad():
        det = model.heads["od"].decode(model(batch)["od"], batch)[0]
    return losses, det


def _od_head_preset(name: str) -> dict:
    """The shipped conf/od_head/<name>.yaml, as the CLI hands it to the head."""
    from importlib.resources import files

    from omegaconf import OmegaConf

    return OmegaConf.to_container(OmegaConf.load(files("mtlfw") / "conf" / "od_head" / f"{name}.yaml"))


@pytest.mark.slow
@pytest.mark.parametrize("preset", ["paper", "small"])
def test_head_overfits_one_frame(batch, preset):
    """The whole detection path learns: 40 Adam steps on one frame bring the loss down and
    put decoded boxes on the ground truth (measured, paper head: loss 3.9 -> 0.6, best BEV IoU
    up to 0.8), with the paper's stride-8 head and the CPU preset's stride-4 one."""
    from mtlfw.geometry import box_iou_bev

    torch.manual_seed(0)
    register_builtin()
    model = MultiTaskModel({"name": "lidarbev", "grid_shape": grid_shape(PCR, VOX)},
                           {"od": {"name": "od", "point_cloud_range": PCR, "bev_backbone": _od_head_preset(preset)}})
    losses, det = _fit_and_decode(model, batch, 40)
    assert losses[-1] < 0.3 * losses[0], losses
    assert det["boxes"].shape[0] > 0
    best = box_iou_bev(det["boxes"], batch.boxes[0]).max(dim=0).values
    assert (best >= 0.5).sum() >= 2, best


@pytest.mark.slow
def test_pointpillars_and_voxel_head_train_and_decode(batch):
    """PointPillars (pillar PointNet + scatter + 2D backbone) with the anchor head, and the
    anchor-free per-voxel UNet3D-OD head: both run, learn on one frame and decode boxes."""
    register_builtin()
    torch.manual_seed(0)
    pp = MultiTaskModel({"name": "pointpillars", "point_cloud_range": PCR, "pillar_size": [0.4, 0.4],
                         "filters": [16, 32, 64], "upsample_filters": [16, 16, 16]},
                        {"od": {"name": "od", "point_cloud_range": PCR}})
    assert isinstance(pp.heads["od"].bev, torch.nn.Identity)  # the backbone's BEV map is final
    vox = MultiTaskModel({"name": "unet3d", "grid_shape": grid_shape(PCR, VOX)}, {"od": {"name": "od_voxel"}})
    assert vox.backbone.has_bev is False  # no head needs the BEV branch
    for model in (pp, vox):
        losses, det = _fit_and_decode(model, batch, 25)
        assert losses[-1] < 0.6 * losses[0], losses
        assert det["boxes"].ndim == 2 and det["boxes"].shape[1] == 7 and torch.all(det["scores"][:-1] >= det["scores"][1:])
    with pytest.raises(ValueError, match="must be divisible by the 2D backbone's stride 8"):
        MultiTaskModel({"name": "pointpillars", "point_cloud_range": PCR, "pillar_size": [0.16, 0.16]},
                       {"od": {"name": "od", "point_cloud_range": PCR}})


def _frames_for_plausibility():
    frames = [("synthetic", RangeCrop(PCR)(generate_frame(6, beams=32)))]
    from tests.conftest import AV2_LOG

    if AV2_LOG.is_dir():
        from mtlfw.data.av2 import AV2Dataset

        frames.append(("av2", RangeCrop(PCR)(AV2Dataset(AV2_LOG)[0])))
    return frames


@pytest.mark.parametrize("head", ["od", "od_center", "pointpillars", "od_voxel"])
@pytest.mark.parametrize("scale", [1.0, 300.0])
def test_untrained_detection_heads_decode_only_plausible_boxes(head, scale):
    """Random weights, and random weights blown up x300 (wild residuals): every decoded box is
    finite, centred within the range + margin, and sized within 3x of its class's prior."""
    register_builtin()
    sizes = {"VEHICLE": {"size": [5.49, 1.99, 1.96], "z": 1.04}, "PEDESTRIAN": {"size": [0.65, 0.62, 1.70], "z": 1.03}}
    if head in ("od", "od_center"):
        bb = {"name": "unet3d", "grid_shape": grid_shape(PCR, VOX)}
        hc = {"name": head, "point_cloud_range": PCR, "anchors": sizes, "bev_backbone": {"filters": [16, 16], "upsample_filters": [16, 16]}}
    elif head == "pointpillars":
        bb = {"name": "pointpillars", "point_cloud_range": PCR, "pillar_size": [0.4, 0.4], "filters": [16, 16, 16],
              "upsample_filters": [16, 16, 16]}
        hc = {"name": "od", "point_cloud_range": PCR, "anchors": sizes}
    else:
        bb = {"name": "unet3d"}
        hc = {"name": "od_voxel", "point_cloud_range": PCR, "anchors": sizes, "score_threshold": 0.0}
    torch.manual_seed(0)
    top_k = {"max_peaks": 300} if head == "od_center" else {"pre_nms": 300}
    model = MultiTaskModel(bb, {"od": {**hc, "score_threshold": 0.0, **top_k}}).eval()
    h = model.heads["od"]
    with torch.no_grad():
        for name, p in h.named_parameters():
            if name.startswith(("conv_box", "conv_cls", "reg", "cls", "heatmap.3", "regression.3")):
                p.mul_(scale)
    lo = torch.tensor([PCR[0] - 10, PCR[1] - 10, PCR[2] - 5])
    hi = torch.tensor([PCR[3] + 10, PCR[4] + 10, PCR[5] + 5])
    prior = torch.tensor([sizes["VEHICLE"]["size"], sizes["PEDESTRIAN"]["size"]])
    for src, frame in _frames_for_plausibility():
        batch = collate_frames([frame], Voxelizer(VOX, PCR))
        with torch.no_grad():
            det = model.predict(batch)["od"][0]
        b, lab = det["boxes"], det["labels"]
        if scale == 1.0:  # score threshold 0: boxes are decoded, so the limits are exercised
            assert b.shape[0] > 0, (src, head)
        assert torch.isfinite(b).all() and torch.isfinite(det["scores"]).all(), (src, head)
        assert ((b[:, :3] >= lo) & (b[:, :3] <= hi)).all(), (src, head, b[:, :3].min(0), b[:, :3].max(0))
        ratio = b[:, 3:6] / prior[lab]
        assert (ratio >= 1 / 3 - 1e-4).all() and (ratio <= 3 + 1e-4).all(), (src, head, ratio.min(), ratio.max())


def test_per_class_score_thresholds_and_nms_come_from_the_config():
    from hydra import compose, initialize_config_module
    from omegaconf import OmegaConf

    register_builtin()
    with initialize_config_module("mtlfw.conf", version_base="1.3"):
        cfg = compose("train", overrides=["+task=od", "heads.od.score_threshold.PEDESTRIAN=0.3", "heads.od.nms_iou=0.2"])
    model = MultiTaskModel(OmegaConf.to_container(cfg.model.backbone, resolve=True), OmegaConf.to_container(cfg.heads, resolve=True))
    h = model.heads["od"]
    assert h.score_thresholds.tolist() == pytest.approx([0.1, 0.3]) and h.nms_iou == 0.2
    assert (h.pre_nms, h.max_boxes, h.center_range) == (4096, 500, (-10.0, -50.0, -6.5, 80.4, 50.0, 9.0))
    boxes = torch.tensor([[10.0, 0, 1, 4.6, 2, 1.8, 0], [20.0, 0, 1, 0.6, 0.6, 1.7, 0], [30.0, 0, 30.0, 4.6, 2, 1.8, 0],
                          [40.0, 0, 1, 40.0, 2, 1.8, 0], [50.0, 0, float("nan"), 4.6, 2, 1.8, 0]])
    scores = torch.tensor([0.2, 0.2, 0.9, 0.9, 0.9])
    labels = torch.tensor([0, 1, 0, 0, 0])
    out = h.postprocess(boxes, scores, labels)
    # the pedestrian is under its 0.3 threshold; z = 30 m is outside the range + margin; a 40 m vehicle
    # is over 3x its anchor; a NaN box is dropped: only the first box stays
    assert out["boxes"].shape[0] == 1 and out["boxes"][0, 0] == 10.0


@pytest.mark.parametrize("map_scale", [1, 2])
def test_center_head_targets_decode_back_to_their_boxes(batch, map_scale):
    """The centre head's targets, handed to its decoder as outputs (heatmap logits, regression
    at the centre cells), give back every ground-truth box exactly (BEV IoU 1), on the maps of
    the BEV backbone's resolution and on twice as fine ones (``map_scale``)."""
    from mtlfw.geometry import box_iou_bev

    register_builtin()
    model = MultiTaskModel({"name": "lidarbev", "grid_shape": grid_shape(PCR, VOX)},
                           {"od": {"name": "od_center", "point_cloud_range": PCR, "bev_backbone": _od_head_preset("small"),
                                   "map_scale": map_scale}})
    head = model.heads["od"]
    with torch.no_grad():
        out = model(batch)["od"]
    k, h, w = out["heatmap"].shape[1:]
    assert (k, h, w) == (2, 100 * map_scale, 88 * map_scale)  # stride 4: 0.8 m cells; map_scale 2: 0.4 m
    if map_scale == 2:  # the upsampling widths halved
        assert [d[0].out_channels for d in head.bev.deblocks] == [u // 2 for u in _od_head_preset("small")["upsample_filters"]]
    heat, cells, target, _labels, objects = head.targets(batch.boxes[0], batch.box_labels[0], h, w)
    assert cells.numel() == batch.boxes[0].shape[0] == objects.shape[0] > 5  # every box of the cropped frame is on the map
    assert float(heat.max()) == 1.0 and int(heat.eq(1).sum()) == cells.unique().numel()
    reg = torch.zeros(8, h * w)
    reg[:, cells] = target.T
    # the facing MLP reads channel 0 of the shared features, which marks the cell at each
    # vehicle's front end: the decoder has to turn every box whose regressed axis points
    # backwards (a pedestrian's ends, 0.3 m apart, share their cells)
    shared = torch.zeros(1, head.facing[0].in_features // head.facing_samples, h, w)
    cx, cy = 70.4 / w, 80.0 / h
    vehicle = batch.box_labels[0] == 0
    n = head.facing_samples
    # a vehicle whose front end lies beyond the map (its centre in range) cannot show its front:
    # its heading is left out of the check below
    shown = torch.zeros_like(vehicle)
    for i in torch.nonzero(vehicle)[:, 0].tolist():
        b = objects[i]
        front = b[:2] + (0.5 - 0.5 / n) * b[3] * torch.stack([torch.cos(b[6]), torch.sin(b[6])])
        row, col = int(torch.round((front[1] + 40.0) / cy)), int(torch.round(front[0] / cx))
        if 0 <= row < h and 0 <= col < w:
            shared[0, 0, row, col] = 1.0
            shown[i] = True
    assert shown.sum() >= vehicle.sum() - 1 > 5
    with torch.no_grad():
        for layer in (head.facing[0], head.facing[2]):
            layer.weight.zero_()
            layer.bias.zero_()
        head.facing[0].weight[0, (n - 1) * head.facing[0].in_features // n] = 1.0  # channel 0 of the frontmost sample
        head.facing[2].weight[0, 0] = 1.0
    outputs = {"heatmap": torch.logit(heat.clamp(1e-6, 1 - 1e-6))[None], "reg": reg.reshape(1, 8, h, w), "shared": shared}
    flipped = torch.remainder(objects[vehicle, 6] - torch.atan2(target[vehicle, 6], target[vehicle, 7]) / 2, 2 * math.pi)
    assert ((flipped - math.pi).abs() < 1e-3).sum() > 2  # some axes do point backwards
    det = head.decode(outputs, batch)[0]
    assert det["boxes"].shape[0] == cells.numel()
    iou = box_iou_bev(det["boxes"], batch.boxes[0])
    assert torch.allclose(iou.max(dim=0).values, torch.ones(cells.numel()), atol=1e-4)
    assert torch.equal(det["labels"][iou.argmax(dim=0)], batch.box_labels[0])
    dyaw = torch.remainder(det["boxes"][iou.argmax(dim=0), 6] - batch.boxes[0][:, 6] + math.pi, 2 * math.pi) - math.pi
    assert dyaw[shown].abs().max() < 1e-4  # the heading too, not only the axis
    assert (dyaw[~vehicle].abs() - math.pi / 2).abs().min() > math.pi / 2 - 1e-4  # the pedestrians' axis


@pytest.mark.slow
def test_center_head_overfits_one_frame(batch):
    """Adam steps on one frame until the heatmap + regression loss is under a twelfth of its
    start (55-70 steps): decoded boxes land on the ground truth and face its way (measured on an
    AMD EPYC at 1 and 2 threads: 13-16 of the 16 boxes found at BEV IoU >= 0.7, every one
    within 90 degrees of its heading; after a fixed 40 steps the fit was still moving and 3 to 7
    boxes passed 0.7, the fourth at 0.6998 on one host)."""
    from mtlfw.geometry import box_iou_bev

    torch.manual_seed(0)
    register_builtin()
    model = MultiTaskModel({"name": "lidarbev", "grid_shape": grid_shape(PCR, VOX)},
                           {"od": {"name": "od_center", "point_cloud_range": PCR, "bev_backbone": _od_head_preset("small")}})
    losses, det = _fit_and_decode(model, batch, 100, converged=1 / 12)
    assert losses[-1] < losses[0] / 12, losses
    best, j = box_iou_bev(det["boxes"], batch.boxes[0]).max(dim=0)
    found = best >= 0.7
    assert found.sum() >= 11, best
    dyaw = torch.remainder(det["boxes"][j, 6] - batch.boxes[0][:, 6] + math.pi, 2 * math.pi) - math.pi
    assert (dyaw[found].abs() < math.pi / 2).all(), dyaw[found]
