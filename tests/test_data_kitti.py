"""The KITTI reader on the two real training frames under ../shared/data/kitti (004139: 21
objects and 2 DontCare; 004747: 17 objects): boxes, labels, the ego frame, the splits, bad input."""

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO, run_app

from mtlfw.data.kitti import (
    KITTIDataset,
    box_corners,
    boxes_to_velo,
    in_camera_view,
    read_calib,
    read_labels,
    read_scan,
)

KITTI_ROOT = Path(os.environ.get("MTLFW_KITTI_ROOT", REPO.parent / "shared" / "data" / "kitti"))
TRAINING = KITTI_ROOT / "training"
FRAMES = ("004139", "004747")


@pytest.fixture(scope="module")
def root():
    if not (TRAINING / "velodyne").is_dir():
        pytest.skip(f"KITTI frames not found at {KITTI_ROOT}")
    return KITTI_ROOT


def _projected_boxes(fid):
    """The 2D bbox of each object (label_2) and its 3D box's corners projected with P2."""
    calib, objects = read_calib(TRAINING / "calib" / f"{fid}.txt"), read_labels(TRAINING / "label_2" / f"{fid}.txt")
    corners = box_corners(boxes_to_velo(objects, calib)).reshape(-1, 3)
    rect = (np.c_[corners, np.ones(len(corners))] @ calib.velo_to_rect().T)[:, :3]
    uv = calib.project(rect).reshape(-1, 8, 2)
    proj = np.c_[uv[..., 0].min(1), uv[..., 1].min(1), uv[..., 0].max(1), uv[..., 1].max(1)]
    return objects, proj


def test_boxes_projected_into_the_image_fit_the_annotated_2d_boxes(root):
    """The conversion from the rectified camera frame (bottom centre, h w l, rotation_y) to the
    velodyne frame and back through P2: for every untruncated, unoccluded car and cyclist the
    projected 3D box is its 2D box to within 1 px on every side (measured: at most 0.4 px); for
    pedestrians, whose 2D boxes are drawn tight around the person inside a wider 3D box, the top
    and bottom to within 1 px (measured 0.7) and over three quarters of the 2D box's width. A yaw
    off by a few degrees moves a car's side by several pixels."""
    rigid, peds = [], []  # the largest side error (px); pedestrians: top/bottom error, share of the 2D width covered
    for fid in FRAMES:
        objects, proj = _projected_boxes(fid)
        clear = (objects.truncated == 0) & (objects.occluded == 0)
        for i in np.flatnonzero(clear):
            err = np.abs(proj[i] - objects.bbox[i])
            if objects.types[i] in ("Car", "Cyclist", "Van"):
                rigid.append(err.max())
            elif objects.types[i] == "Pedestrian":
                width = objects.bbox[i, 2] - objects.bbox[i, 0]
                overlap = min(proj[i, 2], objects.bbox[i, 2]) - max(proj[i, 0], objects.bbox[i, 0])
                peds.append((max(err[1], err[3]), overlap / width))
    assert len(rigid) >= 5 and len(peds) >= 12
    assert max(rigid) < 1.0, rigid
    assert max(p[0] for p in peds) < 1.0 and min(p[1] for p in peds) > 0.75, peds


def test_labels_in_the_ego_frame_with_unknown_where_kitti_does_not_annotate(root):
    """FG 1 inside a mapped box, -1 inside a DontCare box or outside the camera's view, 0
    elsewhere; IP in [0, 1]^3 on foreground points; the road at z = 0 after the sensor height;
    DA, GC and GH absent; each box's difficulty kept."""
    ds = KITTIDataset(root, "val", cache_dir=None)  # 004139 (id % 5 == 4)
    assert ds.ids == ["004139"]
    f = ds[0]
    fg, ip = f.labels["fg"], f.labels["ip"]
    assert set(f.labels) == {"fg", "ip"}
    assert f.boxes.shape == (21, 7) and f.class_names == ("VEHICLE", "PEDESTRIAN")
    # 5 cars and 16 pedestrians mapped; the cyclist and the 2 DontCare are not objects
    assert np.bincount(f.box_labels).tolist() == [5, 16]
    view = f.attributes["in_camera_view"].astype(bool)
    assert (fg[~view] == -1).all() and 0.05 < view.mean() < 0.3
    counts = np.array([(f.labels["fg"] == 1).sum()])
    assert counts[0] > 1000
    known = fg >= 0
    assert np.isfinite(ip[fg == 1]).all() and ((ip[fg == 1] >= 0) & (ip[fg == 1] <= 1)).all()
    assert np.isnan(ip[fg != 1]).all()
    # points in the cyclist's box and the DontCare boxes are unknown, not background
    calib = read_calib(TRAINING / "calib" / "004139.txt")
    objects = read_labels(TRAINING / "label_2" / "004139.txt")
    boxes = boxes_to_velo(objects, calib)
    boxes[:, 2] += 1.73
    import torch

    from mtlfw.geometry.boxes import points_in_boxes

    cyc = np.flatnonzero(objects.types == "Cyclist")
    in_cyc = points_in_boxes(torch.from_numpy(f.points[:, :3]), torch.from_numpy(boxes[cyc].astype(np.float32))).numpy() >= 0
    assert in_cyc.sum() > 20 and (fg[in_cyc] == -1).all()
    # the road in front of the car: z about 0 in the ego frame
    near = view & known & (fg == 0) & (f.points[:, 0] > 5) & (f.points[:, 0] < 12) & (np.abs(f.points[:, 1]) < 2)
    assert near.sum() > 200 and abs(np.median(f.points[near, 2])) < 0.15, np.median(f.points[near, 2])
    assert f.meta["difficulty"] == [d for d, t in zip(objects.difficulty(), objects.types) if t in ("Car", "Pedestrian")]
    assert set(f.meta["difficulty"]) <= {-1, 0, 1, 2}


def test_every_box_holds_its_foreground_points(root):
    """The FG count of each mapped box of 004139 (printed: the numbers of the closing note), and
    every foreground point in exactly the box its IP refers to."""
    import torch

    from mtlfw.geometry.boxes import points_in_boxes

    f = KITTIDataset(root, "val", cache_dir=None)[0]
    idx = points_in_boxes(torch.from_numpy(f.points[:, :3]), torch.from_numpy(f.boxes)).numpy()
    fg = f.labels["fg"]
    counts = np.bincount(idx[(idx >= 0) & (fg == 1)], minlength=len(f.boxes))
    print("FG points per box of 004139:", list(zip(f.meta["types"], counts.tolist())))
    assert ((idx >= 0) == (fg == 1))[fg >= 0].all()
    # the cars within 30 m hold 60-120 points each (measured 85, 117, 62), and every box some
    near = np.hypot(f.boxes[:, 0], f.boxes[:, 1]) < 30
    assert (counts[near & (f.box_labels == 0)] > 50).all() and (counts > 0).all(), counts


def test_splits_from_image_sets_and_the_default_split(root, tmp_path):
    ds_train, ds_val = KITTIDataset(root, "train", cache_dir=None), KITTIDataset(root, "val", cache_dir=None)
    assert ds_train.ids == ["004747"] and ds_val.ids == ["004139"]
    mine = tmp_path / "kitti"
    shutil.copytree(root / "training", mine / "training", copy_function=lambda s, d: Path(d).symlink_to(s))
    (mine / "ImageSets").mkdir()
    (mine / "ImageSets" / "train.txt").write_text("004139\n004747\n")
    (mine / "ImageSets" / "val.txt").write_text("004747\n")
    assert KITTIDataset(mine, "train", cache_dir=None).ids == ["004139", "004747"]
    (mine / "ImageSets" / "test.txt").write_text("000001\n")
    with pytest.raises(FileNotFoundError, match=r"test.txt lists 1 frame\(s\) without a scan .* \(first: 000001\)"):
        KITTIDataset(mine, "test", cache_dir=None)


def test_bad_kitti_input_is_named(root, tmp_path):
    mine = tmp_path / "kitti" / "training"
    for d in ("velodyne", "calib", "label_2"):
        (mine / d).mkdir(parents=True)
    shutil.copy(TRAINING / "velodyne" / "004139.bin", mine / "velodyne" / "004139.bin")
    ds = KITTIDataset(mine.parent, "val", cache_dir=None)
    with pytest.raises(FileNotFoundError, match=f"calibration file {mine / 'calib' / '004139.txt'} not found"):
        ds[0]
    calib = (TRAINING / "calib" / "004139.txt").read_text()
    (mine / "calib" / "004139.txt").write_text("\n".join(line for line in calib.splitlines() if not line.startswith("R0")))
    with pytest.raises(ValueError, match="004139.txt has no R0_rect"):
        ds[0]
    (mine / "calib" / "004139.txt").write_text(calib)
    (mine / "label_2" / "004139.txt").write_text("Car 0.00 0 -1.53 562.37 170.20 586.31 188.49 1.44 1.79 3.96 -2.48 0.62\n")
    with pytest.raises(ValueError, match="004139.txt line 1 has 13 fields, expected 15"):
        ds[0]
    (mine / "velodyne" / "004139.bin").write_bytes(b"\0" * 20)
    with pytest.raises(ValueError, match="004139.bin holds 20 bytes, not a whole number of points"):
        read_scan(mine / "velodyne" / "004139.bin")


def test_the_camera_view_is_the_image(root):
    calib = read_calib(TRAINING / "calib" / "004139.txt")
    pts = np.array([[10.0, 0.0, -1.0, 0], [-10.0, 0.0, -1.0, 0], [10.0, 30.0, -1.0, 0], [60.0, 2.0, 0.0, 0]])
    assert in_camera_view(pts, calib, (1242, 375)).tolist() == [True, False, False, True]


@pytest.mark.slow
def test_training_on_kitti_learns_fg_and_skips_the_tasks_kitti_lacks(root, tmp_path):
    """+task=[fg,ip,gh] on the two frames (train 004747, val 004139): FG and IP train and are
    scored on the frames' known points; GH, which KITTI lacks, is neither trained nor scored."""
    out = tmp_path / "run"
    run_app(["data=kitti", f"data.root={root}", f"data.cache_dir={tmp_path / 'cache'}", "+task=[fg,ip,gh]",
             "data.voxel_size=[0.2,0.2,0.2]", "trainer.max_epochs=3", "optim.lr=0.01", "data.batch_size=1",
             "trainer.enable_progress_bar=false", "logger.name=none", f"hydra.run.dir={out}"])
    m = json.loads((out / "metrics.json").read_text())["metrics"]
    assert m["val/fg/ap"] > 2 * m["val/fg/positive_rate"], m
    assert np.isfinite(m["val/ip/rmse_all"])
    assert not [k for k in m if k.startswith("val/gh/")]
    # predict on unlabelled frames: a root whose testing/ holds scans and calibrations alone
    mine = tmp_path / "kitti"
    (mine / "testing").mkdir(parents=True)
    (mine / "training").symlink_to(root / "training")
    for d in ("velodyne", "calib"):
        (mine / "testing" / d).mkdir()
        (mine / "testing" / d / "000001.bin" if d == "velodyne" else mine / "testing" / d / "000001.txt").symlink_to(
            root / "training" / d / ("004139.bin" if d == "velodyne" else "004139.txt"))
    pred = tmp_path / "pred"
    run_app([f"ckpt={out / 'checkpoints' / 'best.ckpt'}", "data=kitti", f"data.root={mine}", "data.test_split=testing", "split=test",
             f"out_dir={pred}", "max_frames=1", f"hydra.run.dir={tmp_path / 'p'}"], module="mtlfw.predict")
    z = np.load(pred / "frame_00000.npz")
    assert z["pred_fg"].shape == (z["points"].shape[0],) and json.loads((pred / "frame_00000.json").read_text())["frame"] == 0


def test_show_draws_a_kitti_and_a_semantickitti_frame_with_their_labels(root, tmp_path, capsys):
    from hydra import compose, initialize_config_module
    from PIL import Image

    from mtlfw.apps.show import show

    sk = REPO.parent / "shared" / "data" / "semantickitti"
    with initialize_config_module("mtlfw.conf", version_base="1.3"):
        kitti = compose("show", overrides=["data=kitti", f"data.root={root}", "data.cache_dir=null", "split=val",
                                           "extent=40", f"out={tmp_path / 'k.png'}"])
        semantic = compose("show", overrides=["data=semantickitti", f"data.root={sk}", "data.cache_dir=null", "split=val",
                                              f"out={tmp_path / 's.png'}"])
    show(kitti)
    assert "21 boxes, labels ['fg', 'ip']" in capsys.readouterr().out
    assert Image.open(tmp_path / "k.png").size[0] > Image.open(tmp_path / "k.png").size[1]  # two panels side by side
    if (sk / "sequences").is_dir():
        show(semantic)
        assert "labels ['da', 'fg', 'gc', 'gh', 'sem']" in capsys.readouterr().out


def test_detections_outside_the_camera_view_count_neither_way(root, monkeypatch):
    """KITTI is scored inside its camera's view alone: the true boxes as detections give AP 1,
    and a confident false detection behind the car changes nothing; the same detection inside
    the view is a false positive that lowers AP."""
    import torch

    from mtlfw.data.batch import collate_frames
    from mtlfw.data.transforms import RangeCrop
    from mtlfw.heads.detection import AnchorDetectionHead
    from mtlfw.ops import Voxelizer

    pcr = (-70.4, -40.0, -1.5, 70.4, 40.0, 4.0)
    f = RangeCrop(pcr)(KITTIDataset(root, "val", cache_dir=None)[0])
    view = f.meta["scored_view"]
    assert view["right"] < 0 < view["left"] and abs(view["left"] - view["right"]) < np.radians(100)
    batch = collate_frames([f], Voxelizer((0.4, 0.4, 0.4), pcr))
    head = AnchorDetectionHead(16, pcr, bev_backbone=False)
    gt, labels = batch.boxes[0], batch.box_labels[0]
    car = torch.tensor([[-15.0, 0.0, 0.8, 3.9, 1.6, 1.56, 0.0]])  # behind the car: outside the view

    def ap(extra_box):
        boxes = torch.cat([gt, extra_box]) if extra_box is not None else gt
        scores = torch.cat([torch.full((len(gt),), 0.5), torch.ones(len(boxes) - len(gt))])
        lab = torch.cat([labels, torch.zeros(len(boxes) - len(gt), dtype=torch.long)])
        monkeypatch.setattr(head, "decode", lambda o, b: [{"boxes": boxes, "scores": scores, "labels": lab}])
        m = head.metrics(exact=True)
        head.update_metrics(m, None, batch)
        return float(m.compute()["ap_bev/VEHICLE/0-30m"])

    assert ap(None) == pytest.approx(1.0)
    assert ap(car) == pytest.approx(1.0)
    inside = car.clone()
    inside[0, 0] = 15.0  # the same box ahead, in view: a false positive scored first
    assert ap(inside) < 0.9


def test_ground_truth_sampling_pastes_kitti_objects_into_kitti_frames(root, tmp_path):
    """The database of the two shared frames' objects (5+ points each), pasted into frame 004747:
    more boxes than it has, each pasted object's points foreground, its difficulty unknown (None:
    pasted objects are only ever in training frames, which are not scored)."""
    from mtlfw.registry import DATASETS
    from mtlfw.registry.builtins import register_builtin

    register_builtin()
    kitti = tmp_path / "kitti"
    (kitti / "ImageSets").mkdir(parents=True)
    (kitti / "training").symlink_to(root / "training")
    (kitti / "ImageSets" / "train.txt").write_text("004139\n004747\n")
    (kitti / "ImageSets" / "val.txt").write_text("004139\n")
    dm = DATASETS.build({"name": "kitti", "root": str(kitti), "cache_dir": str(tmp_path / "c"), "augment": False,
                         "gt_sampling": {"sample": {"VEHICLE": 8, "PEDESTRIAN": 8}, "min_points": 5,
                                         "database": str(tmp_path / "db.frame")}})
    import torch

    from mtlfw.geometry.boxes import points_in_boxes

    pasted = 0
    for e in range(3):
        f = dm.dataset("train")[(1, e)]
        assert len(f.meta["difficulty"]) == len(f.boxes)  # per-box facts stay aligned through paste and crop
        new = np.array([d is None for d in f.meta["difficulty"]])
        pasted += int(new.sum())
        inside = points_in_boxes(torch.from_numpy(f.points[:, :3]), torch.from_numpy(f.boxes[new])).numpy() >= 0
        # the objects' own points: foreground (or unknown where their source frame did not know, e.g. in a
        # DontCare box there), never background: the frame's points inside a pasted box are removed
        fg = f.labels["fg"][inside]
        assert inside.sum() >= 5 * new.sum() and (fg != 0).all() and (fg == 1).mean() > 0.9
    assert pasted >= 6, pasted  # measured: 3, 3 and 5 objects
