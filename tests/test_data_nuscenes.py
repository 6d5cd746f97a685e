"""The nuScenes reader on synthetic frames exported in nuScenes' official layout
(tests/helpers/nuscenes_export.py): points, boxes, poses and labels come back as exported;
sweeps move into the keyframe's ego frame with their time lag; bad tables are named."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from mtlfw.data.nuscenes import NuScenesDataset, official_splits
from mtlfw.data.semantic import NUSCENES_CLASSES
from mtlfw.data.synthetic import generate_frame

sys.path.insert(0, str(Path(__file__).parent / "helpers"))
from nuscenes_export import export, rigid, sem_of


@pytest.fixture(scope="module")
def frames():
    return [generate_frame(s, beams=32) for s in (3, 4)]


@pytest.fixture(scope="module")
def exported(frames, tmp_path_factory):
    root = tmp_path_factory.mktemp("nusc")
    return root, export(frames, root)


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def test_the_official_splits_are_the_devkits():
    s = official_splits()
    assert [len(s[k]) for k in ("train", "val", "test", "mini_train", "mini_val")] == [700, 150, 150, 8, 2]
    assert not set(s["train"]) & set(s["val"]) and "scene-0061" in s["mini_train"] and "scene-0061" in s["train"]


def test_points_boxes_poses_and_lidarseg_labels_come_back_as_exported(frames, exported):
    root, out = exported
    ds = NuScenesDataset(root, "v1.0-mini", "train", cache_dir=None)  # scene-0061 is in mini_train
    assert len(ds) == 2 and ds.sem_classes == NUSCENES_CLASSES
    for i, src in enumerate(frames):
        f = ds[i]
        assert f.points.shape == (src.num_points, 5) and (f.points[:, 4] == 0).all()
        np.testing.assert_allclose(f.points[:, :3], src.points[:, :3], atol=2e-5)
        np.testing.assert_allclose(f.points[:, 3], src.points[:, 3], atol=1e-6)  # intensity 0-255 back on [0, 1]
        np.testing.assert_allclose(f.pose, out["poses"][i], atol=1e-9)
        assert f.box_labels.tolist() == src.box_labels.tolist() and f.class_names == ("VEHICLE", "PEDESTRIAN")
        np.testing.assert_allclose(f.boxes[:, :6], src.boxes[:, :6], atol=1e-4)  # w, l, h in the file, l, w, h here
        np.testing.assert_allclose(_wrap(f.boxes[:, 6] - src.boxes[:, 6]), 0, atol=1e-5)
        cats = out["categories"][i]
        sem = f.labels["sem"]
        assert (sem == sem_of(cats)).all()
        known = sem >= 0
        assert (f.labels["fg"][known] == (sem[known] < 10)).all() and (f.labels["fg"][~known] == -1).all()
        noise = cats == 0
        assert (f.labels["gc"][noise] == -1).all() and np.isnan(f.labels["gh"][noise]).all()
        flat = np.isin(cats, [24, 26])
        assert (f.labels["gc"][~noise] == flat[~noise]).all() and (f.labels["da"][~noise] == (cats == 24)[~noise]).all()
        # ground height from the scan's own ground: the synthetic ground's true height where both exist
        ok = np.isfinite(f.labels["gh"]) & np.isfinite(src.labels["gh"]) & (f.labels["gc"] == 1)
        assert ok.sum() > 1000 and np.sqrt(np.mean((f.labels["gh"][ok] - src.labels["gh"][ok]) ** 2)) < 0.05
        # IP where lidarseg says object and a box holds the point: the box's own fractions
        both = (f.labels["fg"] == 1) & (src.labels["fg"] == 1)
        np.testing.assert_allclose(f.labels["ip"][both], src.labels["ip"][both], atol=1e-3)
        assert f.meta["source"] == "nuscenes" and f.meta["scene"] == "scene-0061"


def test_without_lidarseg_fg_and_ip_come_from_the_boxes_and_empty_boxes_are_not_objects(frames, tmp_path):
    root = tmp_path / "nusc"
    export(frames, root, lidarseg=False)
    ann_path = root / "v1.0-mini" / "sample_annotation.json"
    anns = json.loads(ann_path.read_text())
    first = [a for a in anns if a["sample_token"] == anns[0]["sample_token"]]
    first[0]["num_lidar_pts"] = 0  # annotated, but no lidar point: not an object
    ann_path.write_text(json.dumps(anns))
    ds = NuScenesDataset(root, "v1.0-mini", "train", cache_dir=None)
    f, src = ds[0], frames[0]
    assert set(f.labels) == {"fg", "ip"} and ds.sem_classes is None
    assert len(f.boxes) == len(src.boxes) - 1
    from mtlfw.geometry.boxes import points_in_boxes

    in_empty = (points_in_boxes(torch.from_numpy(src.points[:, :3]), torch.from_numpy(src.boxes[:1])) == 0).numpy()
    others = ~in_empty
    # the empty box's points are unknown (unless another box holds them); the rest as the synthetic labels
    assert (f.labels["fg"][in_empty & (src.labels["fg"] == 1)] <= 0).all()
    agree = (f.labels["fg"][others] == src.labels["fg"][others]).mean()
    assert agree > 0.999, agree
    g = ds[1]
    assert (g.labels["fg"] == frames[1].labels["fg"]).mean() > 0.999


def test_sweeps_move_into_the_keyframes_ego_frame_with_their_time_lag(frames, tmp_path):
    root = tmp_path / "nusc"
    sweep_pose = (0.25, (590.0, 1602.0, 0.1))
    key_pose = (0.35, (597.0, 1604.0, 0.0))
    export([frames[0]], root, poses={0: key_pose}, sweeps={0: [(frames[1], sweep_pose)]})
    none = NuScenesDataset(root, "v1.0-mini", "train", cache_dir=None)[0]
    f = NuScenesDataset(root, "v1.0-mini", "train", sweeps=1, cache_dir=None)[0]
    n = frames[0].num_points
    assert none.num_points == n and f.meta["sweeps"] == 1
    key, sweep = f.points[:n], f.points[n:]
    np.testing.assert_allclose(key, none.points, atol=1e-6)
    # the sweep's points: ego(sweep) -> global -> ego(key), minus those within 1 m of the sensor
    src = frames[1].points
    m = np.linalg.inv(rigid(key_pose[0], key_pose[1])) @ rigid(sweep_pose[0], sweep_pose[1])
    from nuscenes_export import SENSOR_T

    far = np.hypot(src[:, 0] - SENSOR_T[0], src[:, 1] - SENSOR_T[1]) >= 1.0
    want = src[far, :3].astype(np.float64) @ m[:3, :3].T + m[:3, 3]
    assert len(sweep) == far.sum()
    np.testing.assert_allclose(sweep[:, :3], want, atol=5e-5)
    np.testing.assert_allclose(sweep[:, 4], 0.05, atol=1e-6)  # 50 ms behind the keyframe
    for name, v in f.labels.items():  # only the keyframe is annotated
        tail = v[n:]
        assert (np.isnan(tail).all() if v.dtype.kind == "f" else (tail == -1).all()), name


def test_the_point_feature_count_flows_into_the_backbone(frames, tmp_path):
    """data=nuscenes data.sweeps=1: five values per point (the time lag), the model built with
    five input channels from the config; a training step runs on it."""
    from hydra import compose, initialize_config_module

    from mtlfw.apps.train import build_module

    root = tmp_path / "nusc"
    export(frames, root, scene="scene-0103", sweeps={1: [(frames[0], (0.0, (595.0, 1601.0, 0.0)))]})  # mini_val
    with initialize_config_module("mtlfw.conf", version_base="1.3"):
        cfg = compose("train", overrides=["data=nuscenes", f"data.root={root}", "data.version=v1.0-mini", "data.sweeps=1",
                                          "data.train_split=[scene-0103]", "data.cache_dir=null", "+task=[fg,sem]",
                                          "data.voxel_size=[0.4,0.4,0.4]"])
    module, dm = build_module(cfg)
    assert cfg.model.backbone.in_channels == 5 and module.model.backbone.in_channels == 5
    batch = next(iter(dm.train_dataloader()))
    assert batch.voxels.features.shape[1] == 5
    parts = module.model.loss_parts(module.model(batch), batch)
    assert set(parts) == {"fg", "sem"} and all(torch.isfinite(v).all() for p in parts.values() for v in p.values())


def test_bad_nuscenes_input_is_named(frames, tmp_path):
    root = tmp_path / "nusc"
    export(frames[:1], root)
    v = root / "v1.0-mini"
    with pytest.raises(FileNotFoundError, match=r"nuScenes: .*v1.0-trainval not found"):
        NuScenesDataset(root, "v1.0-trainval", "train", cache_dir=None)
    with pytest.raises(ValueError, match="split 'training': expected one of"):
        NuScenesDataset(root, "v1.0-mini", "training", cache_dir=None)
    poses = json.loads((v / "ego_pose.json").read_text())
    del poses[0]["translation"]
    (v / "ego_pose.json").write_text(json.dumps(poses))
    with pytest.raises(ValueError, match=r"ego_pose.json: record '[0-9a-f]+' has no key 'translation'"):
        NuScenesDataset(root, "v1.0-mini", "train", cache_dir=None)[0]
    export(frames[:1], root)
    lidar = next((root / "samples" / "LIDAR_TOP").glob("*.pcd.bin"))
    lidar.unlink()
    with pytest.raises(FileNotFoundError, match=f"lidar file .*{lidar.name} not found"):
        NuScenesDataset(root, "v1.0-mini", "train", cache_dir=None)[0]
    export(frames[:1], root)
    seg = next((root / "lidarseg" / "v1.0-mini").glob("*.bin"))
    seg.write_bytes(seg.read_bytes()[:-3])
    with pytest.raises(ValueError, match=f"{seg.name} holds {frames[0].num_points - 3} labels for a scan of"):
        NuScenesDataset(root, "v1.0-mini", "train", cache_dir=None)[0]
    (v / "sample.json").unlink()
    with pytest.raises(FileNotFoundError, match=r"table .*sample.json not found"):
        NuScenesDataset(root, "v1.0-mini", "train", cache_dir=None)
    with pytest.raises(ValueError, match="data=nuscenes needs the folder"):
        from mtlfw.registry import DATASETS

        DATASETS.build({"name": "nuscenes", "root": None})
