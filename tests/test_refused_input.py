"""Data and settings that must be refused, or accepted, before they are trained on: each case
the way a user meets it (a real Argoverse 2 log with one file changed, a real run)."""

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
import torch
from conftest import run_app
from pyarrow import feather

SMALL = ["data.beams=32", "data.voxel_size=[0.4,0.4,0.4]", "trainer.enable_progress_bar=false", "logger.name=none"]


def _av2_copy(av2_log: Path, tmp_path: Path, **tables) -> Path:
    """A data root holding the shared log with the named feather files replaced (``name=fn``:
    ``fn(table) -> table``); the other files are links to the shared ones."""
    log = tmp_path / "av2" / "sensor" / "val" / av2_log.name
    shutil.copytree(av2_log, log, copy_function=lambda src, dst: Path(dst).symlink_to(src))
    for name, fn in tables.items():
        path = log / f"{name}.feather"
        table = feather.read_table(path.resolve())
        path.unlink()
        feather.write_feather(fn(table), path, compression="uncompressed")
    return tmp_path / "av2"


def _set_column(table: pa.Table, name: str, row: int, value) -> pa.Table:
    col = table.column(name).to_numpy().copy()
    col[row] = value
    return table.set_column(table.schema.get_field_index(name), name, pa.array(col))


@pytest.mark.slow
def test_a_sweep_without_any_box_trains_and_validates(av2_log, tmp_path):
    """An Argoverse 2 log with no annotated object (a frame without objects is normal): every
    metric accepts it; the foreground subsets have nothing to score (NaN), the rest is scored."""
    root = _av2_copy(av2_log, tmp_path, annotations=lambda t: t.slice(0, 0))
    out = tmp_path / "run"
    run_app(["data=av2", f"data.root={root}", f"data.cache_dir={tmp_path / 'cache'}", "+task=[fg,gh,ip]", *SMALL[1:],
             "trainer.max_epochs=1", "data.batch_size=1", "data.train_frames=1", "data.val_frames=1",
             f"hydra.run.dir={out}"])
    m = json.loads((out / "metrics.json").read_text())["metrics"]
    assert math.isnan(m["val/gh/fg_rmse_all"]) and math.isnan(m["val/ip/rmse_all"])
    assert m["val/gh/rmse_all"] > 0 and m["val/fg/positive_rate"] == 0.0


def test_a_non_finite_ego_pose_is_refused_naming_the_file_and_timestamp(av2_log, tmp_path):
    from mtlfw.data.av2 import AV2Dataset

    root = _av2_copy(av2_log, tmp_path, city_SE3_egovehicle=lambda t: _set_column(t, "tx_m", slice(None), np.nan))
    ds = AV2Dataset(root, "val", cache_dir=None)
    pose_file = root / "sensor" / "val" / av2_log.name / "city_SE3_egovehicle.feather"
    with pytest.raises(ValueError, match=f"{pose_file}: the pose of timestamp {ds.items[0][1]} is not a rigid transform"):
        ds[0]


@pytest.mark.parametrize("value", [np.nan, 0.0, -1.0, np.inf])
def test_boxes_that_are_not_boxes_are_refused_naming_the_sweep(av2_log, tmp_path, value):
    """A box with a NaN, zero, negative or infinite size (kept when data.min_box_points=0, and
    whose loss was NaN while the run reported "ok")."""
    from mtlfw.data.av2 import AV2Dataset

    ann = feather.read_table(av2_log / "annotations.feather")
    ts0 = min(int(p.stem) for p in (av2_log / "sensors" / "lidar").glob("*.feather"))
    row = int(np.flatnonzero((ann.column("timestamp_ns").to_numpy() == ts0)
                             & (ann.column("category").to_numpy().astype(str) == "REGULAR_VEHICLE"))[0])
    root = _av2_copy(av2_log, tmp_path, annotations=lambda t: _set_column(t, "length_m", row, value))
    ds = AV2Dataset(root, "val", cache_dir=None)
    i = next(k for k, (_, ts) in enumerate(ds.items) if ts == ts0)
    with pytest.raises(ValueError, match=rf"av2 \(.*{ts0}.feather.*\): 1 of \d+ boxes are not finite boxes with positive sizes"):
        ds[i]


def test_a_frame_checks_its_boxes_and_pose():
    from mtlfw.data.frame import Frame

    pts = np.zeros((3, 4), np.float32)
    good = np.array([[1, 2, 0.5, 4, 2, 1.5, 0.3]], np.float32)
    Frame(pts, good, np.zeros(1, np.int64), pose=np.eye(4))
    for bad in ([1, 2, 0.5, 4, 0, 1.5, 0.3], [1, 2, 0.5, 4, 2, 1.5, np.nan], [np.inf, 2, 0.5, 4, 2, 1.5, 0.3]):
        with pytest.raises(ValueError, match="1 of 1 boxes are not finite boxes with positive sizes"):
            Frame(pts, np.array([bad], np.float32), np.zeros(1, np.int64), meta={"source": "test"})
    with pytest.raises(ValueError, match="pose must be a finite"):
        Frame(pts, pose=np.full((4, 4), np.nan))


@pytest.mark.slow
def test_a_non_finite_training_loss_stops_the_run_naming_step_task_and_part(tmp_path, cache_dir):
    """NaN inputs at the third training batch (a corrupt sweep): the run stops with an error
    naming the step, the task and the loss part, and its record says it failed; it had said
    "ok" with a NaN score."""
    out = tmp_path / "run"
    res = run_app(["+task=[fg,gh]", *SMALL, "data.train_frames=4", "data.val_frames=1", "data.batch_size=1",
                   "trainer.max_epochs=2", f"data.cache_dir={cache_dir}", f"hydra.run.dir={out}",
                   "+callbacks=[{_target_: mtlfw_test_callbacks.CorruptInputAt, batches: [6]}]"], ok=False)
    assert res.returncode != 0
    assert "training step 6 (epoch 1): the loss is not finite: task fg, loss part" in res.stderr, res.stderr[-3000:]
    assert "task gh" in res.stderr and "Traceback" not in res.stderr
    rec = json.loads((out / "metrics.json").read_text())
    assert rec["status"] == "failed" and "NonFiniteLoss" in rec["error"]
    assert torch.load(out / "checkpoints" / "last.ckpt", weights_only=True)["epoch"] == 0  # the last good one


@pytest.mark.slow
def test_nonfinite_loss_skip_skips_the_step_and_trains_on(tmp_path, cache_dir):
    out = tmp_path / "run"
    res = run_app(["+task=[fg,gh]", *SMALL, "data.train_frames=4", "data.val_frames=1", "data.batch_size=1",
                   "trainer.max_epochs=2", f"data.cache_dir={cache_dir}", f"hydra.run.dir={out}", "nonfinite_loss=skip",
                   "+callbacks=[{_target_: mtlfw_test_callbacks.CorruptInputAt, batches: [2]}]"])
    assert "the loss is not finite: task fg, loss part" in res.stdout + res.stderr
    assert "step skipped (1 so far)" in res.stdout + res.stderr
    ck = torch.load(out / "checkpoints" / "last.ckpt", weights_only=True)
    # a step taken on the NaN batch would have made every weight it reached NaN
    assert all(torch.isfinite(v).all() for v in ck["state_dict"].values() if v.is_floating_point())
    rec = json.loads((out / "metrics.json").read_text())
    assert rec["status"] == "ok" and math.isfinite(rec["metrics"]["val/score"])


@pytest.mark.parametrize("setting, message", [
    ("data.train_frames=0", "no training frame, nothing to train on (data.train_frames and data.val_frames set how many)"),
    ("data.val_frames=0", "no validation frame, and the checkpoints are chosen on them"),
    ("data.augment.scaling=[1.05,0.95]", "augment.scaling must be [low, high] factors with 0 < low <= high, got [1.05, 0.95]"),
])
@pytest.mark.slow
def test_settings_that_cannot_train_are_refused_before_anything_runs(setting, message, tmp_path, cache_dir):
    out = tmp_path / "run"
    res = run_app(["+task=[fg]", *SMALL, "data.train_frames=2", "data.val_frames=1", f"data.cache_dir={cache_dir}",
                   f"hydra.run.dir={out}", setting], ok=False)
    assert res.returncode != 0 and message in res.stderr, res.stderr[-3000:]
    assert not (out / "checkpoints").exists()


@pytest.mark.parametrize("augment, message", [
    ({"flip": 2}, "augment.flip must be a probability in [0, 1], got 2"),
    ({"flip": -0.5}, "augment.flip must be a probability"),
    ({"rotation": -1.0}, "augment.rotation must be the largest turn in radians"),
    ({"rotation": float("nan")}, "augment.rotation must be"),
    ({"scaling": [0.0, 1.0]}, "augment.scaling must be [low, high] factors"),
    ({"scaling": [0.9]}, "augment.scaling must be [low, high] (two factors)"),
])
def test_augmentation_settings_are_checked_when_the_transforms_are_built(augment, message):
    from mtlfw.data.transforms import FRONT_VIEW_RANGE, build_transforms

    with pytest.raises(ValueError, match=message.replace("[", r"\[").replace("]", r"\]").replace("(", r"\(").replace(")", r"\)")):
        build_transforms(FRONT_VIEW_RANGE, True, **augment)
    build_transforms(FRONT_VIEW_RANGE, True, flip=0.0, rotation=0.0, scaling=[1.0, 1.0])  # augmentation off is fine
