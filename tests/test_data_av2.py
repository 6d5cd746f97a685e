"""The Argoverse 2 reader on the shipped log."""

import json
import shutil

import numpy as np
import pytest
import torch

from mtlfw.data.av2 import AV2Dataset, read_flow_ground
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
    assert len(list(tmp_path.glob("*.npz"))) == 1
    monkeypatch.setattr(AV2Dataset, "_derive", lambda *a: (_ for _ in ()).throw(AssertionError("derived again")))
    again = AV2Dataset(av2_log, cache_dir=tmp_path)[1]
    assert np.array_equal(first.points, again.points) and np.array_equal(first.boxes, again.boxes)
    assert all(np.array_equal(first.labels[k], again.labels[k], equal_nan=True) for k in first.labels)
    assert first.meta == again.meta and np.array_equal(first.attributes["ring"], again.attributes["ring"])
    # another class map is another cache entry
    monkeypatch.undo()
    AV2Dataset(av2_log, class_map={"PEDESTRIAN": ["PEDESTRIAN"]}, cache_dir=tmp_path)[1]
    assert len(list(tmp_path.glob("*.npz"))) == 2
