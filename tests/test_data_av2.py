"""The Argoverse 2 reader on the shipped log."""

import json
import shutil

import numpy as np
import pytest
import torch

from mtlfw.data.av2 import AV2Dataset, read_flow_ground
from mtlfw.data.geometry import points_in_polygons
from mtlfw.geometry.boxes import points_in_boxes

pytestmark = pytest.mark.av2


@pytest.fixture(scope="module")
def ds(av2_log):
    return AV2Dataset(av2_log.parents[2])


def test_reads_both_sweeps_with_all_labels(ds):
    assert len(ds) == 2
    f = ds[0]
    assert f.points.shape == (99229, 4)
    assert set(f.labels) == {"fg", "ip", "da", "gc", "gh"}
    assert f.boxes.shape[0] > 20 and set(np.unique(f.box_labels)) <= {0, 1}
    assert f.pose.shape == (4, 4) and np.allclose(f.pose[:3, :3] @ f.pose[:3, :3].T, np.eye(3), atol=1e-6)


def test_drivable_area_grid_equals_the_plain_polygon_test(ds):
    """The map's drivable-area grid answers every point of both sweeps as the plain even-odd test."""
    for i, (log, _) in enumerate(ds.items):
        f = ds[i]
        lmap = ds._log(log)[0]
        xy = (f.points[:, :3].astype(np.float64) @ f.pose[:3, :3].T + f.pose[:3, 3])[:, :2]
        want = points_in_polygons(xy, lmap.drivable)
        assert 0.05 < want.mean() < 0.95
        assert np.array_equal(lmap.on_drivable(xy), want)


def test_fg_agrees_with_num_interior_pts(ds):
    for i in range(len(ds)):
        f = ds[i]
        idx = points_in_boxes(torch.from_numpy(f.points[:, :3]), torch.from_numpy(f.boxes)).numpy()
        ours = np.bincount(idx[idx >= 0], minlength=len(f.boxes)).sum()
        theirs = int(np.sum(f.meta["num_interior_pts"]))
        assert abs(ours - theirs) / theirs < 0.05, (ours, theirs)  # measured: 0.969 and 0.972 of theirs
        fg = f.labels["fg"] == 1
        ip = f.labels["ip"][fg]
        assert np.isfinite(ip).all() and ip.min() >= 0 and ip.max() <= 1


def test_ground_rule_agrees_with_flow_labels(ds, av2_log):
    f = ds[0]
    flow = read_flow_ground(av2_log)
    known = f.labels["gc"] >= 0
    assert known.mean() > 0.95
    agree = ((f.labels["gc"][known] == 1) == flow[known]).mean()
    assert agree >= 0.99  # measured 0.9999


def test_unknown_raster_is_ignored_not_guessed(ds):
    f = ds[0]
    unknown = ~np.isfinite(f.labels["gh"])
    assert unknown.any()
    assert np.all(f.labels["gc"][unknown] == -1) and np.all(f.labels["da"][unknown] == -1)
    gc = f.labels["gc"] == 1
    assert np.abs(f.points[gc, 2] - f.labels["gh"][gc]).max() < 0.35
    assert not np.any((f.labels["da"] == 1) & (f.labels["fg"] == 1))
    assert 0.05 < (f.labels["da"] == 1).mean() < 0.5


def test_class_map_is_configurable(av2_log):
    only_peds = AV2Dataset(av2_log, class_map={"PEDESTRIAN": ["PEDESTRIAN"]})
    f = only_peds[0]
    assert f.class_names == ("PEDESTRIAN",)
    assert np.all(f.box_labels == 0)
    assert (f.labels["fg"] == -1).any()  # vehicles' points are now "unknown", not background


def test_missing_and_malformed_files_are_named(av2_log, tmp_path):
    log = tmp_path / av2_log.name
    shutil.copytree(av2_log, log)
    sim2 = next((log / "map").glob("*Sim2_city.json"))
    good = sim2.read_text()
    sim2.write_text(json.dumps({"R": [1, 0, 0, 1]}))
    with pytest.raises(ValueError, match=r"Sim2_city.json must be JSON with R"):
        AV2Dataset(log)[0]
    sim2.write_text(good)
    (log / "annotations.feather").unlink()
    with pytest.raises(FileNotFoundError, match="annotations.feather"):
        AV2Dataset(log)[0]
    with pytest.raises(FileNotFoundError, match="does not exist"):
        AV2Dataset(tmp_path / "nope")


def test_derived_sweeps_are_cached_and_read_back_equal(av2_log, tmp_path, monkeypatch):
    import numpy as np

    ds = AV2Dataset(av2_log, cache_dir=tmp_path)
    first = ds[1]
    assert len(list(tmp_path.glob("*.frame"))) == 1
    monkeypatch.setattr(AV2Dataset, "_derive", lambda *a: (_ for _ in ()).throw(AssertionError("derived again")))
    again = AV2Dataset(av2_log, cache_dir=tmp_path)[1]
    assert np.array_equal(first.points, again.points) and np.array_equal(first.boxes, again.boxes)
    assert all(np.array_equal(first.labels[k], again.labels[k], equal_nan=True) for k in first.labels)
    assert first.meta == again.meta and np.array_equal(first.attributes["ring"], again.attributes["ring"])
    # another class map is another cache entry
    monkeypatch.undo()
    AV2Dataset(av2_log, class_map={"PEDESTRIAN": ["PEDESTRIAN"]}, cache_dir=tmp_path)[1]
    assert len(list(tmp_path.glob("*.frame"))) == 2


@pytest.mark.slow
def test_detection_overfits_the_two_sweeps_and_boxes_land_on_the_annotations(ds, tmp_path):
    """The AV2 box convention holds end to end (reader -> targets -> decoding): the centre
    head, trained 60 steps on the log's two sweeps (front view, 0.2 m voxels), decodes boxes on
    the annotated large vehicles (length >= 4 m, >= 50 points) at BEV IoU >= 0.7, with the
    heading right (within 20 deg, not 180 off). Writes the BEV picture of sweep 0 (annotations
    white, predictions yellow with their scores)."""
    import math

    from mtlfw.data.batch import collate_frames
    from mtlfw.data.transforms import RangeCrop
    from mtlfw.geometry import box_iou_bev
    from mtlfw.model import MultiTaskModel
    from mtlfw.ops import Voxelizer
    from mtlfw.resolvers import grid_shape
    from mtlfw.train import register_builtin
    from mtlfw.viz import BoxLayer, render_bev

    pcr, vox = (0.0, -40.0, -1.5, 70.4, 40.0, 4.0), (0.2, 0.2, 0.2)
    register_builtin()
    torch.manual_seed(0)
    frames = [RangeCrop(pcr)(ds[i]) for i in range(len(ds))]
    batch = collate_frames(frames, Voxelizer(vox, pcr))
    anchors = {"VEHICLE": {"size": [4.63, 2.04, 1.84], "z": 0.71}, "PEDESTRIAN": {"size": [0.71, 0.74, 1.68], "z": 0.34}}
    model = MultiTaskModel({"name": "lidarbev", "grid_shape": grid_shape(pcr, vox)},
                           {"od": {"name": "od_center", "point_cloud_range": pcr, "anchors": anchors,
                                   "bev_backbone": {"layer_nums": [3, 3], "filters": [64, 128], "upsample_strides": [2, 4],
                                                    "upsample_filters": [128, 128]}}})
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    for _ in range(60):
        loss = model.losses(model(batch), batch)["od"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()
    with torch.no_grad():
        dets = model.heads["od"].decode(model(batch)["od"], batch)
    found, total = 0, 0
    for i, (frame, det) in enumerate(zip(frames, dets)):
        idx = points_in_boxes(torch.from_numpy(frame.points[:, :3].copy()), torch.from_numpy(frame.boxes)).numpy()
        counts = np.bincount(idx[idx >= 0], minlength=frame.boxes.shape[0])
        large = (frame.box_labels == 0) & (frame.boxes[:, 3] >= 4.0) & (counts >= 50)
        gt = torch.from_numpy(frame.boxes[large])
        iou = box_iou_bev(det["boxes"], gt)
        best, j = iou.max(dim=0)
        dyaw = torch.remainder(det["boxes"][j, 6] - gt[:, 6] + math.pi, 2 * math.pi) - math.pi
        ok = (best >= 0.7) & (dyaw.abs() < math.radians(20))
        found, total = found + int(ok.sum()), total + int(large.sum())
        if i == 0:
            img = render_bev(frame.points, [], [BoxLayer(frame.boxes, (255, 255, 255)),
                                                BoxLayer(det["boxes"].numpy(), (255, 220, 0), [f"{s:.2f}" for s in det["scores"]])],
                             bounds=(pcr[0], pcr[1], pcr[3], pcr[4]))
            img.save(tmp_path / "av2_overfit.png")
    assert total >= 5
    assert found >= 0.8 * total, (found, total)


def test_data_av2_without_a_root_says_how_to_give_one(monkeypatch):
    from hydra import compose, initialize_config_module

    from mtlfw.apps.common import build_datamodule
    from mtlfw.registry.builtins import register_builtin

    register_builtin()
    monkeypatch.delenv("MTLFW_AV2_ROOT", raising=False)
    with initialize_config_module("mtlfw.conf", version_base="1.3"):
        cfg = compose("train", overrides=["+task=fg", "data=av2"])
    with pytest.raises(ValueError, match="data=av2 needs the folder of your Argoverse 2 sensor logs.*data.root=.*MTLFW_AV2_ROOT"):
        build_datamodule(cfg)


def test_intensity_is_on_one_scale_for_every_reader(ds):
    """Argoverse 2's 0-255 intensity, KITTI's and SemanticKITTI's reflectance and the synthetic
    world's all on [0, 1], so that one model config fits every data set."""
    from mtlfw.data.synthetic import generate_frame

    av2 = ds[0].points[:, 3]
    assert 0.0 <= av2.min() and av2.max() <= 1.0 and av2.max() > 0.2
    assert np.allclose(av2 * 255, np.round(av2 * 255), atol=1e-3)  # the stored 0-255 values, scaled
    synthetic = generate_frame(3, beams=32).points[:, 3]
    assert 0.0 <= synthetic.min() and synthetic.max() <= 1.0
    from conftest import REPO

    kitti = REPO.parent / "shared" / "data" / "kitti" / "training" / "velodyne" / "004139.bin"
    if kitti.is_file():
        from mtlfw.data.kitti import read_scan

        k = read_scan(kitti)[:, 3]
        assert 0.0 <= k.min() and k.max() <= 1.0
