"""The SemanticKITTI reader on the two real scans of sequence 08 under ../shared/data/semantickitti:
labels from the semantic ids, ground height from the scan's own ground, poses, bad input."""

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO, run_app

from mtlfw.data.semantic import SEMANTICKITTI_CLASSES
from mtlfw.data.semantickitti import (
    DRIVABLE_IDS,
    GROUND_IDS,
    OBJECT_IDS,
    SemanticKITTIDataset,
    ground_height,
    read_label_file,
)

ROOT = Path(os.environ.get("MTLFW_SEMANTICKITTI_ROOT", REPO.parent / "shared" / "data" / "semantickitti"))


@pytest.fixture(scope="module")
def root():
    if not (ROOT / "sequences" / "08" / "velodyne").is_dir():
        pytest.skip(f"SemanticKITTI scans not found at {ROOT}")
    return ROOT


def test_labels_follow_the_semantic_classes(root):
    ds = SemanticKITTIDataset(root, "val", cache_dir=None)
    assert ds.items == [("08", "000700"), ("08", "000750")]
    f = ds[0]
    sem = f.attributes["semantic"]
    assert set(f.labels) == {"fg", "gc", "da", "gh", "sem"} and f.boxes.shape == (0, 7)
    unknown = sem == 0
    for name, ids in (("fg", OBJECT_IDS), ("gc", GROUND_IDS), ("da", DRIVABLE_IDS)):
        lab = f.labels[name]
        assert (lab[unknown] == -1).all()
        assert (lab[~unknown] == np.isin(sem[~unknown], ids)).all(), name
    # 000700: 1776 object points (cars, a bicycle, other vehicles, people), 39071 ground, 17934 drivable
    assert [(f.labels[n] == 1).sum() for n in ("fg", "gc", "da")] == [1776, 39071, 17934]
    # the road is at z = 0 in the ego frame (the velodyne raised by 1.73 m)
    road = sem == 40
    assert abs(np.median(f.points[road, 2])) < 0.1
    # sem: the 19 classes of the learning map, unknown for unlabelled points and folded-away classes
    cls = f.labels["sem"]
    assert ds.sem_classes == SEMANTICKITTI_CLASSES and len(SEMANTICKITTI_CLASSES) == 19
    assert (cls[unknown] == -1).all() and (cls[road] == SEMANTICKITTI_CLASSES.index("road")).all()
    assert (cls[sem == 72] == SEMANTICKITTI_CLASSES.index("terrain")).all()
    assert (cls[sem == 52] == -1).all()  # other-structure is not one of the 19
    names = {SEMANTICKITTI_CLASSES[c] for c in np.unique(cls[f.labels["fg"] == 1])}
    assert names <= {"car", "bicycle", "motorcycle", "truck", "other-vehicle", "person", "bicyclist", "motorcyclist"}
    ground_names = {"road", "parking", "sidewalk", "other-ground", "terrain"}
    assert ((f.labels["gc"] == 1) == np.isin(cls, [SEMANTICKITTI_CLASSES.index(c) for c in ground_names])).all()


def test_ground_height_from_the_scans_own_ground_on_held_out_ground_points(root):
    """GH where a point's own z is the truth: a tenth of each scan's ground points held out of
    the derivation (measured: RMSE 2.9 / 3.0 cm on the two scans, every held-out point covered),
    and most labelled points get a height."""
    ds = SemanticKITTIDataset(root, "val", cache_dir=None)
    rng = np.random.default_rng(0)
    for i in range(len(ds)):
        f = ds[i]
        ground = f.labels["gc"] == 1
        held = ground & (rng.random(len(ground)) < 0.1)
        gh = ground_height(f.points[:, :3], ground & ~held)
        err = gh[held] - f.points[held, 2]
        covered = np.isfinite(err)
        rmse = float(np.sqrt(np.mean(err[covered] ** 2)))
        print(f"scan {ds.items[i][1]}: held-out ground RMSE {rmse * 100:.1f} cm, covered {covered.mean():.3f}")
        assert covered.mean() > 0.99 and rmse < 0.06
        assert np.isfinite(f.labels["gh"][f.labels["fg"] >= 0]).mean() > 0.9


def test_poses_from_poses_and_calib_files(root, tmp_path):
    """With poses.txt (camera poses) and calib.txt (Tr), each frame carries world_SE3_ego in the
    sequence's first ego frame; a scan the file has no pose for is named."""
    seq = tmp_path / "sk" / "sequences" / "08"
    shutil.copytree(root / "sequences" / "08", seq, copy_function=lambda s, d: Path(d).symlink_to(s))
    tr = np.array([[0, -1, 0, 0.1], [0, 0, -1, -0.05], [1, 0, 0, -0.3]], dtype=float)  # velodyne -> camera
    (seq / "calib.txt").write_text("P0: " + " ".join(["0"] * 12) + "\nTr: " + " ".join(map(str, tr.ravel())) + "\n")
    cam_motion = np.eye(4)
    cam_motion[:3, 3] = [0.0, 0.0, 5.0]  # the camera 5 m along its z (forward) by scan 750
    lines = []
    for i in range(751):
        p = np.eye(4) if i < 750 else cam_motion
        lines.append(" ".join(map(str, p[:3].ravel())))
    (seq / "poses.txt").write_text("\n".join(lines) + "\n")
    ds = SemanticKITTIDataset(tmp_path / "sk", "val", cache_dir=None)
    assert np.allclose(ds[0].pose, np.eye(4)) or ds.items[0][1] != "000000"
    pose = ds[1].pose  # scan 750: 5 m forward, x in the ego frame
    assert np.allclose(pose[:3, :3], np.eye(3)) and np.allclose(pose[:3, 3], [5.0, 0.0, 0.0])
    (seq / "poses.txt").write_text("\n".join(lines[:10]) + "\n")
    with pytest.raises(ValueError, match="poses.txt has 10 poses, none for scan 000700"):
        SemanticKITTIDataset(tmp_path / "sk", "val", cache_dir=None)[0]


def test_a_label_file_that_does_not_match_its_scan_is_named(root, tmp_path):
    labels = tmp_path / "000700.label"
    labels.write_bytes(np.zeros(10, dtype=np.uint32).tobytes())
    with pytest.raises(ValueError, match="000700.label holds 10 labels for a scan of 100 points"):
        read_label_file(labels, 100)
    raw = np.array([252 | (7 << 16), 40], dtype=np.uint32)  # a moving car (instance 7), road
    labels.write_bytes(raw.tobytes())
    sem, inst = read_label_file(labels, 2)
    assert sem.tolist() == [10, 40] and inst.tolist() == [7, 0]
    with pytest.raises(FileNotFoundError, match="SemanticKITTI: no scan under"):
        SemanticKITTIDataset(root, ["42"], cache_dir=None)


@pytest.mark.slow
def test_training_on_semantickitti_learns_the_road_tasks(root, tmp_path):
    """+task=[fg,da,gc,gh,sem] trained and scored on scan 700: the road tasks learn on real points
    (in fp32 and in bf16 alike: GC AP 0.763 / 0.767, GH 21.70 / 21.70 cm), sem is scored over the
    data set's 19 classes. The shared scans are not centred on their sensor (scan 700 lies 25-157 m to its
    right), so the range covers all of them."""
    out = tmp_path / "run"
    run_app(["data=semantickitti", f"data.root={root}", "data.train_split=[08]", "data.val_split=[08]",
             "data.train_frames=1", "data.val_frames=1", f"data.cache_dir={tmp_path / 'cache'}", "+task=[fg,da,gc,gh,sem]",
             "data.point_cloud_range=[-80.0,-160.0,-1.6,80.0,80.0,4.0]", "data.augment.rotation=0",
             "data.voxel_size=[0.4,0.4,0.4]", "trainer.max_epochs=6", "data.batch_size=1",
             "trainer.enable_progress_bar=false", "logger.name=none", f"hydra.run.dir={out}"])
    m = json.loads((out / "metrics.json").read_text())["metrics"]
    # GC and DA above the AP of a constant score, GH under the ego plane's error (GH alone, 6 epochs: 21.6 cm against 42.8)
    assert m["val/gc/ap"] > m["val/gc/positive_rate"] + 0.15 and m["val/da/ap"] > m["val/da/positive_rate"] + 0.05, m
    assert m["val/gh/rmse_all"] < m["val/gh/plane_rmse_all"], m
    # sem: scored over SemanticKITTI's 19 classes (six epochs of one scan do not yet beat the most
    # frequent class: 0.028 vs 0.027 fp32; the head learning is shown on synthetic data in test_plugins)
    assert 0.0 <= m["val/sem/miou"] <= 1.0 and "val/sem/iou/traffic-sign" in m and "val/sem/majority_miou" in m, m
