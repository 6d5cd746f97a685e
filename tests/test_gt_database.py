"""Ground-truth sampling: the database of objects, pasting them, every label travelling."""

import numpy as np
import pytest
import torch

from mtlfw.data.gt_database import (
    OBJECT_ATTRIBUTE,
    GTSampling,
    build_database,
    database_for,
    load_database,
)
from mtlfw.data.synthetic.dataset import SyntheticDataset
from mtlfw.geometry import box_iou_bev
from mtlfw.geometry.boxes import box_local_coords, points_in_boxes
from mtlfw.train import register_builtin


@pytest.fixture(scope="module")
def frames(cache_dir):
    register_builtin()
    return SyntheticDataset(3, "train", seed=5, beams=32, cache_dir=cache_dir)


@pytest.fixture(scope="module")
def database(frames):
    return build_database(frames, min_points=5)


def _in_boxes(points, boxes):
    return points_in_boxes(torch.from_numpy(np.ascontiguousarray(points[:, :3])), torch.from_numpy(boxes)).numpy()


def test_database_holds_each_object_with_its_points_and_labels(frames, database):
    db = database
    obj = db.attributes[OBJECT_ATTRIBUTE]
    counts = np.bincount(obj, minlength=db.boxes.shape[0])
    assert db.boxes.shape[0] > 20 and counts.min() >= 5
    assert set(np.unique(db.box_labels)) == {0, 1}  # vehicles and pedestrians
    # every point lies in its own object's box, and carries the labels of an object point
    local = box_local_coords(torch.from_numpy(db.points), torch.from_numpy(db.boxes), torch.from_numpy(obj.astype(np.int64)))
    assert torch.isfinite(local).all()
    assert (db.labels["fg"] == 1).all() and (db.labels["da"] == 0).all() and (db.labels["gc"] == 0).all()
    assert np.allclose(db.labels["ip"], local.numpy(), atol=1e-4)
    assert np.isfinite(db.labels["gh"]).all()
    assert set(db.attributes) >= {"ring", "material"}
    # as many objects as the frames have boxes with >= 5 points
    want = sum(int((np.bincount(i[i >= 0], minlength=f.boxes.shape[0]) >= 5).sum())
               for f in frames for i in [_in_boxes(f.points, f.boxes)])
    assert db.boxes.shape[0] == want


def test_pasted_objects_collide_with_nothing_and_their_labels_hold(frames, database):
    """Paste into a frame of another world: no pasted box overlaps any other box; the frame's
    own points inside pasted boxes are gone; FG, IP and DA/GC agree with the new boxes; GH of
    the pasted points moved with the object onto the frame's ground."""
    target = SyntheticDataset(1, "val", seed=5, beams=32, cache_dir=frames.cache_dir.parent)[0]
    sampler = GTSampling(database, {"VEHICLE": 15, "PEDESTRIAN": 10})
    out = sampler(target, np.random.default_rng(0))
    n_old, n_new = target.boxes.shape[0], out.boxes.shape[0]
    assert n_new > n_old + 3, (n_old, n_new)
    iou = box_iou_bev(torch.from_numpy(out.boxes), torch.from_numpy(out.boxes))
    iou.fill_diagonal_(0)
    assert float(iou[n_old:].max()) == 0.0
    idx = _in_boxes(out.points, out.boxes)
    assert np.array_equal(idx >= 0, out.labels["fg"] == 1)  # FG is exactly "inside a box"
    pasted = idx >= n_old
    assert pasted.sum() > 50
    local = box_local_coords(torch.from_numpy(out.points), torch.from_numpy(out.boxes), torch.from_numpy(idx))
    assert np.allclose(out.labels["ip"][pasted], local.numpy()[pasted], atol=1e-4)
    assert (out.labels["da"][pasted] == 0).all() and (out.labels["gc"][pasted] == 0).all()
    # the frame's original points outside the pasted boxes are all still there
    kept = _in_boxes(target.points, out.boxes[n_old:]) < 0
    assert (out.points.shape[0] - pasted.sum()) == kept.sum()
    # GH: the pasted points' ground is the frame's ground near them (within a few cm on the
    # synthetic world's gentle slopes), and each object stands as high above it as before
    for j in range(n_old, n_new):
        sel = idx == j
        near = ((target.points[:, 0] - out.boxes[j, 0]) ** 2 + (target.points[:, 1] - out.boxes[j, 1]) ** 2 < 4.0)
        ground = np.median(target.labels["gh"][near])
        assert abs(np.median(out.labels["gh"][sel]) - ground) < 1e-3
        assert np.median(out.points[sel, 2] - out.labels["gh"][sel]) > 0.05  # above its ground, not sunk in
    for k in target.attributes:
        assert out.attributes[k].shape[0] == out.points.shape[0]


def test_sampling_is_reproducible_and_respects_the_counts(database, frames):
    target = frames[0]
    a = GTSampling(database, {"VEHICLE": 4, "PEDESTRIAN": 0})(target, np.random.default_rng(3))
    b = GTSampling(database, {"VEHICLE": 4, "PEDESTRIAN": 0})(target, np.random.default_rng(3))
    assert np.array_equal(a.points, b.points) and np.array_equal(a.boxes, b.boxes)
    added = a.box_labels[target.boxes.shape[0]:]
    assert added.size <= 4 and (added == 0).all()
    with pytest.raises(ValueError, match=r"unknown class\(es\) \['CYCLIST'\]"):
        GTSampling(database, {"CYCLIST": 3})


def test_database_is_cached_and_a_torn_file_is_rebuilt(frames, tmp_path):
    path, db = database_for(frames, 5, tmp_path)
    assert path.exists() and path.parent == tmp_path / "gt_database"
    again_path, again = database_for(frames, 5, tmp_path)
    assert again_path == path and np.array_equal(again.points, db.points)
    path.write_bytes(path.read_bytes()[:1000])  # torn, as a killed writer would leave it
    with pytest.raises(ValueError, match=str(path)):
        load_database(path)
    _, rebuilt = database_for(frames, 5, tmp_path)
    assert np.array_equal(rebuilt.points, db.points)
    # read lazily from its path (as a loader worker does), the sampler gives the same frame
    f = frames[1]
    assert np.array_equal(GTSampling(path, {"VEHICLE": 5})(f, np.random.default_rng(1)).points,
                          GTSampling(db, {"VEHICLE": 5})(f, np.random.default_rng(1)).points)


def test_training_frames_get_pasted_objects_and_validation_frames_do_not(cache_dir, tmp_path):
    from mtlfw.data.datamodule import synthetic_datamodule

    dm = synthetic_datamodule(3, 1, seed=5, beams=32, cache_dir=str(tmp_path), voxel_size=(0.2, 0.2, 0.2),
                              gt_sampling={"sample": {"VEHICLE": 10, "PEDESTRIAN": 5}})
    raw = dm.train_set[0]
    train = dm.dataset("train")[0, 0]
    plain = synthetic_datamodule(3, 1, seed=5, beams=32, cache_dir=cache_dir, voxel_size=(0.2, 0.2, 0.2)).dataset("train")[0, 0]
    assert train.boxes.shape[0] > plain.boxes.shape[0] and raw.boxes.shape[0] >= plain.boxes.shape[0]
    assert list((dm.train_set.cache_dir / "gt_database").glob("*.frame"))  # built once, beside the frames' cache
    val = dm.dataset("val")[0]
    assert val.boxes.shape[0] == synthetic_datamodule(3, 1, seed=5, beams=32, cache_dir=cache_dir).dataset("val")[0].boxes.shape[0]


@pytest.mark.slow
def test_database_command_and_a_training_run_that_samples_from_it(tmp_path, cache_dir):
    """`python -m mtlfw.gt_database` builds the database where `data.gt_sampling` reads
    it; a training run with `data.gt_sampling.sample` then reads it (it is not built again)."""
    from conftest import run_app

    db = tmp_path / "db.npz"
    common = ["data.train_frames=3", "data.val_frames=1", "data.beams=32", f"data.cache_dir={cache_dir}"]
    res = run_app([*common, f"data.gt_sampling={{min_points:5,database:{db}}}"], module="mtlfw.gt_database")
    assert db.exists() and f"wrote {db}" in res.stdout
    assert "VEHICLE:" in res.stdout and "PEDESTRIAN:" in res.stdout, res.stdout
    n_objects = load_database(db).boxes.shape[0]
    assert f"{n_objects} objects" in res.stdout
    mtime = db.stat().st_mtime_ns
    run_app(["+task=[fg,od_center]", *common, "data.voxel_size=[0.2,0.2,0.2]", "trainer.max_epochs=1",
             "+trainer.limit_train_batches=2", "+trainer.limit_val_batches=1", "trainer.enable_progress_bar=false",
             "logger.name=none", f"hydra.run.dir={tmp_path / 'run'}",
             f"data.gt_sampling={{sample:{{VEHICLE:10,PEDESTRIAN:5}},database:{db}}}"])
    assert db.stat().st_mtime_ns == mtime  # read, not rebuilt
