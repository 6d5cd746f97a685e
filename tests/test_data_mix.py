"""Training across data sets (data=mix): every frame keeps its own set's labels and classes,
sampling follows the sets' weights, validation batches hold one set each, detection neither
trains nor scores where a set draws no boxes, and the metrics and the evaluate report come per
set. The real sets are the shared KITTI and SemanticKITTI frames."""

import json
import os
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import REPO, run_app

from mtlfw.data.batch import collate_frames
from mtlfw.data.frame import Frame
from mtlfw.data.mix import MixedFrames
from mtlfw.data.synthetic import generate_frame
from mtlfw.ops import Voxelizer

SHARED = REPO.parent / "shared" / "data"
KITTI = Path(os.environ.get("MTLFW_KITTI_ROOT", SHARED / "kitti"))
SK = Path(os.environ.get("MTLFW_SEMANTICKITTI_ROOT", SHARED / "semantickitti"))
RANGE = (0.0, -40.0, -1.5, 70.4, 40.0, 4.0)


class Frames(list):
    """A list of frames as a data set."""


def _frame(seed, classes=("VEHICLE", "PEDESTRIAN"), **meta):
    f = generate_frame(seed, beams=32)
    return replace(f, class_names=classes, meta={**f.meta, **meta})


def test_frames_keep_their_labels_and_their_classes_move_onto_the_runs():
    a = Frames([_frame(1), _frame(2)])
    # a set whose class_map names pedestrians first and has a class of its own
    b0 = _frame(3, classes=("PEDESTRIAN", "VEHICLE"))
    b = Frames([replace(b0, labels={k: v for k, v in b0.labels.items() if k in ("fg", "ip")})])
    mix = MixedFrames([("a", a), ("b", b)], ("VEHICLE", "PEDESTRIAN"))
    assert len(mix) == 3 and [n for n, _ in mix.groups()] == ["a", "b"] and mix.set_of(2) == "b"
    f = mix[2]
    assert f.meta["dataset"] == "b" and f.class_names == ("VEHICLE", "PEDESTRIAN") and set(f.labels) == {"fg", "ip"}
    assert (f.box_labels == 1 - b0.box_labels).all() and np.array_equal(f.boxes, b0.boxes)
    assert mix[0].meta["dataset"] == "a" and set(mix[0].labels) == set(a[0].labels)
    bad = MixedFrames([("c", Frames([_frame(4, classes=("VEHICLE", "CYCLIST"))]))], ("VEHICLE", "PEDESTRIAN"))
    with pytest.raises(ValueError, match=r"set 'c' has box classes \['CYCLIST'\] that are not among the run's classes"):
        bad[0]


def test_a_set_with_another_semantic_class_list_gives_no_sem():
    f = _frame(1)
    f = replace(f, labels={**f.labels, "sem": np.zeros(f.num_points, np.int8)})
    mix = MixedFrames([("a", Frames([f])), ("b", Frames([f]))], ("VEHICLE", "PEDESTRIAN"), sem_classes=("x", "y"),
                      own_sem={"a": ("x", "y"), "b": ("p", "q", "r")})
    assert "sem" in mix[0].labels and "sem" not in mix[1].labels


def test_training_draws_follow_the_sets_weights_and_validation_batches_hold_one_set():
    from mtlfw.data.datamodule import EpochSampler, GroupedBatches

    tiny = Frame(points=np.zeros((1, 4), np.float32))
    mix = MixedFrames([("a", Frames([tiny] * 6)), ("b", Frames([tiny]))], ("VEHICLE", "PEDESTRIAN"))
    w = mix.set_weights({"a": 1.0, "b": 3.0})
    assert w[:6].sum() == pytest.approx(0.25) and w[6] == pytest.approx(0.75)
    s = EpochSampler(len(mix), seed=0, shuffle=True, weights=w)
    draws = []
    for e in range(200):
        s.set_epoch(e)
        draws += [i for i, _ in s]
    assert abs(np.mean(np.array(draws) == 6) - 0.75) < 0.03  # 1400 draws
    s.set_epoch(3)
    again = list(s)
    s.set_epoch(3)
    assert list(s) == again  # an epoch's draws are a function of (seed, epoch): a resumed run repeats them
    batches = list(GroupedBatches([r for _, r in mix.groups()], 4))
    assert [[i for i, _ in b] for b in batches] == [[0, 1, 2, 3], [4, 5], [6]]


def test_detection_neither_trains_nor_scores_on_frames_without_box_annotations():
    """A frame whose data set draws no boxes (SemanticKITTI) adds nothing to the detection loss:
    the loss of [annotated, unannotated] is the annotated frame's alone, for the three heads."""
    from hydra import compose, initialize_config_module

    from mtlfw.apps.train import build_module

    vox = Voxelizer([0.2] * 3, RANGE)
    f, g = _frame(1), _frame(2)
    g_un = replace(g, boxes=np.zeros((0, 7), np.float32), box_labels=np.zeros(0, np.int64),
                   meta={**g.meta, "annotated_boxes": False})
    for task in ("od_center", "od", "od_voxel"):
        torch.manual_seed(0)
        with initialize_config_module("mtlfw.conf", version_base="1.3"):
            cfg = compose("train", overrides=[f"+task={task}", "data.train_frames=1",
                                              "data.val_frames=1", "data.test_frames=0", "data.gt_sampling=null"])
        model = build_module(cfg)[0].model.eval()
        one, both = collate_frames([f], vox), collate_frames([f, g_un], vox)
        od = model.heads["od"]
        with torch.no_grad():
            l1 = {k: float(v) for k, v in model.loss_parts(model(one), one)["od"].items()}
            l2 = {k: float(v) for k, v in model.loss_parts(model(both), both)["od"].items()}
        assert l1 == pytest.approx(l2, rel=1e-4, abs=1e-6), task
        assert both.box_frames() == [0] and od.has_labels(both)
        only_un = collate_frames([g_un], vox)
        assert not od.has_labels(only_un)


@pytest.mark.slow
def test_a_mixed_run_of_synthetic_kitti_and_semantickitti_trains_and_scores_each_head_where_its_labels_are(tmp_path,
                                                                                                          cache_dir):
    """+task=all on synthetic + the shared KITTI and SemanticKITTI frames: metrics per data set
    for exactly the tasks each set labels, val/score over all, and an evaluate report with a
    block of tables per set."""
    if not (KITTI / "training" / "velodyne").is_dir() or not (SK / "sequences" / "08").is_dir():
        pytest.skip("the shared KITTI / SemanticKITTI frames are not here")
    out = tmp_path / "run"
    run_app(["data=mix", "+task=all", "data.sets.synthetic.train_frames=2", "data.sets.synthetic.val_frames=1",
             f"++data.sets.synthetic.cache_dir={cache_dir}", "++data.sets.synthetic.beams=32",
             f"+data.sets.kitti={{root: '{KITTI}', cache_dir: '{tmp_path / 'kc'}'}}",
             (f"+data.sets.semantickitti={{root: '{SK}', train_split: ['08'], val_split: ['08'], train_frames: 1, "
              f"val_frames: 1, cache_dir: '{tmp_path / 'sc'}'}}"),
             # one range for every set: the shared SemanticKITTI scans lie mostly to the sensor's right
             "data.point_cloud_range=[-83.2,-166.4,-1.6,83.2,76.8,4.0]", "data.voxel_size=[0.8,0.8,0.2]",
             "trainer.max_epochs=1", "data.batch_size=1", "trainer.enable_progress_bar=false", "logger.name=none",
             f"hydra.run.dir={out}"])
    m = json.loads((out / "metrics.json").read_text())["metrics"]
    tasks = {s: {k.split("/")[2] for k in m if k.startswith(f"val/{s}/")} for s in ("synthetic", "kitti", "semantickitti")}
    assert tasks["synthetic"] == {"fg", "ip", "da", "gc", "gh", "od"}
    assert tasks["kitti"] == {"fg", "ip", "od"}  # KITTI: boxes, no road labels
    assert tasks["semantickitti"] == {"fg", "da", "gc", "gh"}  # SemanticKITTI: road labels, no boxes
    # the all-set metrics pool every set that has the labels: KITTI's and synthetic's boxes
    assert m["val/od/num_gt/VEHICLE/0-30m"] == m["val/synthetic/od/num_gt/VEHICLE/0-30m"] + m["val/kitti/od/num_gt/VEHICLE/0-30m"]
    assert 0.0 <= m["val/score"] <= 1.0
    run_app([f"ckpt={out / 'checkpoints' / 'last.ckpt'}", f"hydra.run.dir={tmp_path / 'eval'}"], module="mtlfw.evaluate")
    md = (out / "checkpoints" / "last.eval.md").read_text()
    titles = [line[4:] for line in md.splitlines() if line.startswith("### ")]
    for s in ("synthetic", "kitti", "semantickitti"):
        assert any(t.startswith(f"{s}: Segmentation") for t in titles), titles
    assert "kitti: Object detection (od), AP %, R40" in titles and not any(t.startswith("semantickitti: Object") for t in titles)
    # KITTI's own table (by difficulty) for the KITTI frames, and only for them
    assert "kitti: KITTI (od), AP %, R40, by difficulty" in titles and "synthetic: KITTI (od), AP %, R40, by difficulty" not in titles
    rec = json.loads((out / "checkpoints" / "last.eval.json").read_text())
    assert set(rec["results_by_set"]) == {"synthetic", "kitti", "semantickitti"}
