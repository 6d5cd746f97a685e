"""Plugins from outside mtlfw: a whole new task (its label, head, metrics, config group) and a
backbone, trained, swept, evaluated and predicted through the documented commands."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import PLUGIN_DIR, run_app

from mtlfw.data.frame import Frame
from mtlfw.data.labels import LabelSpec, derive_labels, label_spec, register_label
from mtlfw.data.transforms import GlobalRotation, GlobalScaling, RandomFlipX, RangeCrop
from mtlfw.registry import LABELS

SMALL = ["data.train_frames=4", "data.val_frames=2", "data.beams=32", "data.voxel_size=[0.3,0.3,0.3]",
         "trainer.enable_progress_bar=false", "logger.name=none"]


def _entry_point_dist(root: Path) -> Path:
    """A temporary installed distribution whose entry point names the demo plugin."""
    d = root / "mtlfw_example_plugin-0.1.dist-info"
    d.mkdir(parents=True)
    (d / "METADATA").write_text("Metadata-Version: 2.1\nName: mtlfw-example-plugin\nVersion: 0.1\n")
    (d / "entry_points.txt").write_text("[mtlfw.plugins]\nexample = mtlfw_example_plugin\n")
    return root


@pytest.mark.slow
def test_new_task_from_the_config_plugin_list_in_a_sweep(tmp_path, cache_dir):
    """+task=[fg,mat] with plugins=[...]: the plugin's own task config is found, its metric is in
    the metrics table, val/score and the multirun summary."""
    sweep = tmp_path / "sweep"
    res = run_app(["-m", "plugins=[mtlfw_example_plugin]", "+task=[fg,mat]", "experiment=quick", *SMALL,
                f"data.cache_dir={cache_dir}", "balancer.weights.mat=1,2", f"hydra.sweep.dir={sweep}"])
    assert "| mat | mIoU |" in res.stdout
    rows = json.loads((sweep / "summary.json").read_text())
    assert len(rows) == 2
    for r in rows:
        assert 0.0 <= r["val/mat/miou"] <= 1.0
        # val/score is the mean of the heads' primary scores: FG AP and the plugin's mIoU
        assert r["val/score"] == pytest.approx((r["val/fg/ap"] + r["val/mat/miou"]) / 2)
    md = (sweep / "summary.md").read_text()
    header = md.splitlines()[0]
    cols = [c.strip() for c in header.strip("|").split("|")]
    # each head's headline metrics and their baselines, nothing else (every metric is in summary.json)
    assert cols == ["run", "status", "overrides", "val/score", "val/fg/ap", "val/fg/iou", "val/fg/acc", "val/fg/positive_rate",
                    "val/mat/miou", "val/mat/acc", "val/mat/majority_miou", "error"]
    assert "val/mat/iou/ground" in rows[0]
    # its checkpoint read without the plugin: the error names the plugin its run loaded
    res = run_app([f"ckpt={sweep / '0' / 'checkpoints' / 'best.ckpt'}", f"hydra.run.dir={tmp_path / 'eval'}"],
                  module="mtlfw.evaluate", ok=False)
    assert res.returncode != 0 and "unknown head 'mat'" in res.stderr, res.stderr[-2000:]
    assert "loaded plugins=['mtlfw_example_plugin']: add plugins=[mtlfw_example_plugin]" in res.stderr


@pytest.mark.slow
def test_new_task_and_backbone_from_an_entry_point_train_evaluate_predict(tmp_path, cache_dir):
    """Installed through the entry point (no mention of the module anywhere): the plugin's task
    and backbone config groups, a plugin head variant for FG; the evaluate report and the predict
    outputs carry the new task."""
    site = _entry_point_dist(tmp_path / "site")
    env = {"pythonpath": [site]}
    out = tmp_path / "run"
    res = run_app(["+task=[fg,mat]", "model=tiny_sparse", "heads.fg.name=mlp_fg", *SMALL, "trainer.max_epochs=5", "optim.lr=0.01",
                   "optim.scheduler.name=none",  # ten steps: a constant rate, not a one-cycle warm-up
                   f"data.cache_dir={cache_dir}", f"hydra.run.dir={out}"], **env)
    assert "tiny_sparse backbone" in res.stderr + res.stdout
    m = json.loads((out / "metrics.json").read_text())
    assert m["headline"]["mat"]["val/mat/miou"] == m["metrics"]["val/mat/miou"]
    # five epochs on four frames already beat always predicting the most frequent class (measured: 0.27 vs 0.11)
    assert m["metrics"]["val/mat/miou"] > m["metrics"]["val/mat/majority_miou"], m["metrics"]
    ckpt = out / "checkpoints" / "last.ckpt"
    run_app([f"ckpt={ckpt}", f"hydra.run.dir={tmp_path / 'eval'}"], **env, module="mtlfw.evaluate")
    md = (out / "checkpoints" / "last.eval.md").read_text()
    assert "### Semantic classes (MAT), IoU %" in md and "| FG |" in md
    rec = json.loads((out / "checkpoints" / "last.eval.json").read_text())["results"]
    assert rec["mat"]["miou"] == pytest.approx(m["metrics"]["val/mat/miou"], abs=1e-6)  # same frames, same metric
    pred = tmp_path / "pred"
    run_app([f"ckpt={ckpt}", f"out_dir={pred}", "max_frames=1", f"hydra.run.dir={tmp_path / 'p'}"], **env,
         module="mtlfw.predict")
    z = np.load(pred / "frame_00000.npz")
    assert z["pred_mat"].shape == (z["points"].shape[0],) and set(np.unique(z["pred_mat"])) <= set(range(-1, 8))
    from PIL import Image

    img = Image.open(pred / "frame_00000.png")
    # two panels (FG, MAT) side by side over the front-view range at 6 px/m: 70.4 m up, 80 m across
    assert img.size == (2 * (480 + 4), 422 + 4)


def test_semantic_metrics_against_a_hand_computed_confusion_matrix():
    from mtlfw.heads.semantic import SemanticMetrics

    m = SemanticMetrics(["a", "b", "c"])
    m.update(torch.tensor([0, 0, 1, 1, 2, 0]), torch.tensor([0, 0, 1, 2, 2, 1]))
    out = {k: float(v) for k, v in m.compute().items()}
    # class 0: TP 2, FP 1, FN 0 -> 2/3; class 1: TP 1, FP 1, FN 1 -> 1/3; class 2: TP 1, FP 0, FN 1 -> 1/2
    assert out["miou"] == pytest.approx((2 / 3 + 1 / 3 + 1 / 2) / 3)
    assert out["acc"] == pytest.approx(4 / 6)
    # always class 0 (2 of 6 points): IoU 2/6 for class 0, 0 for the others
    assert out["majority_miou"] == pytest.approx(2 / 6 / 3)
    assert out["iou/b"] == pytest.approx(1 / 3)
    # a class absent from the labels has no IoU and stays out of the mean
    m.reset()
    m.update(torch.tensor([0, 1, 1]), torch.tensor([0, 1, 0]))
    out = {k: float(v) for k, v in m.compute().items()}
    assert np.isnan(out["iou/c"]) and out["miou"] == pytest.approx((1 / 2 + 1 / 2) / 2)


@pytest.fixture
def normal_label():
    spec = register_label(LabelSpec("test_normal", "float", (3,), "vector", doc="a surface normal"))
    yield spec
    LABELS.unregister("test_normal")


def test_a_registered_label_travels_through_validation_transforms_and_collate(normal_label):
    from mtlfw.data.batch import collate_frames
    from mtlfw.ops import Voxelizer

    pts = np.array([[10.0, 2.0, 0.5, 0.1], [20.0, -3.0, 1.0, 0.2], [90.0, 0.0, 0.0, 0.0]], np.float32)
    normals = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], np.float32)
    f = Frame(points=pts, labels={"test_normal": normals, "gh": np.array([0.1, 0.2, 0.3], np.float32)},
              attributes={"ring": np.array([3, 4, 5], np.int16)})
    with pytest.raises(ValueError, match=r"label 'test_normal' must have shape \(3, 3\)"):
        Frame(points=pts, labels={"test_normal": normals[:, :2]})
    with pytest.raises(ValueError, match="unknown label 'nrm'; registered labels: .*test_normal"):
        Frame(points=pts, labels={"nrm": normals})
    rng = np.random.default_rng(0)
    rot = GlobalRotation(np.pi / 2)
    r = rot(f, np.random.default_rng(0))
    a = np.random.default_rng(0).uniform(-np.pi / 2, np.pi / 2)
    # a vector label turns with the points; a height does not
    assert np.allclose(r.labels["test_normal"][0], [np.cos(a), np.sin(a), 0.0], atol=1e-6)
    assert np.array_equal(r.labels["gh"], f.labels["gh"])
    flipped = RandomFlipX(1.0)(f, rng)
    assert np.allclose(flipped.labels["test_normal"][1], [0.0, -1.0, 0.0])
    scaled = GlobalScaling(2.0, 2.0)(f, rng)
    assert np.allclose(scaled.labels["test_normal"][0], [2.0, 0.0, 0.0]) and np.allclose(scaled.labels["gh"], f.labels["gh"] * 2)
    cropped = RangeCrop((0.0, -40.0, -1.5, 70.4, 40.0, 4.0))(f)
    assert cropped.labels["test_normal"].shape == (2, 3) and cropped.attributes["ring"].tolist() == [3, 4]
    other = Frame(points=pts[:1].copy(), attributes={"ring": np.array([7], np.int16)})
    b = collate_frames([cropped, other], Voxelizer([0.5] * 3, (0.0, -40.0, -1.5, 70.4, 40.0, 4.0)))
    assert b.labels["test_normal"].shape == (3, 3) and b.labels["test_normal"].dtype == torch.float32
    assert torch.isnan(b.labels["test_normal"][2]).all()  # the frame without the label carries its ignore value
    assert b.attributes["ring"].tolist() == [3, 4, 7]


def test_a_label_derived_from_point_attributes():
    """The built-in ``sem`` label of the synthetic world, derived from each point's material;
    the plugin's ``mat`` label is the material itself."""
    sys.path.insert(0, str(PLUGIN_DIR))
    import mtlfw_example_plugin  # noqa: F401  (registers "mat")

    from mtlfw.data.synthetic import MATERIALS, generate_frame

    f = generate_frame(5, beams=32)
    assert "sem" not in f.labels and f.attributes["material"].shape == (f.num_points,)
    d = derive_labels(f, ["sem", "fg"])
    sem = d.labels["sem"]
    mat = f.attributes["material"]
    assert label_spec("sem").dtype == "int" and sem.shape == (f.num_points,)
    assert (sem[mat == MATERIALS.index("vehicle")] == 1).all() and (sem[mat == MATERIALS.index("ground")] == 0).all()
    # every vehicle/pedestrian return is a foreground point; the other way round all but a few
    # ground returns just inside a box's bottom (measured: 20 of 1,832)
    obj, fg = np.isin(sem, [1, 2]), f.labels["fg"] == 1
    assert not (obj & ~fg).any() and (fg & ~obj).sum() < 0.03 * fg.sum() and (sem[fg & ~obj] == 0).all()
    # a frame without the attribute gets no label (its task is skipped there), not a wrong one
    assert "sem" not in derive_labels(Frame(points=f.points), ["sem"]).labels


def test_the_search_path_plugin_adds_plugin_configs_to_mtlfw_apps_only(monkeypatch):
    """Hydra's search-path plugin (hydra_plugins.mtlfw_searchpath): the conf/ folder of a plugin
    named by plugins=[...] follows mtlfw's configs; another Hydra app's search path is left alone."""
    from hydra._internal.config_search_path_impl import ConfigSearchPathImpl

    from hydra_plugins.mtlfw_searchpath import MtlfwPluginSearchPath

    monkeypatch.syspath_prepend(str(PLUGIN_DIR))
    monkeypatch.setattr(sys, "argv", ["mtlfw train", "plugins=[mtlfw_example_plugin]", "+task=[fg,mat]"])
    ours, theirs = ConfigSearchPathImpl(), ConfigSearchPathImpl()
    ours.append("main", "pkg://mtlfw/conf")
    theirs.append("main", "pkg://other_app/conf")
    for sp in (ours, theirs):
        MtlfwPluginSearchPath().manipulate_search_path(sp)
    assert [e.path for e in ours.get_path()] == [
        "pkg://mtlfw/conf", f"file://{PLUGIN_DIR / 'mtlfw_example_plugin' / 'conf'}"]
    assert [e.path for e in theirs.get_path()] == ["pkg://other_app/conf"]
