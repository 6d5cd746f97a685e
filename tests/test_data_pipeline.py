"""Geometry helpers against shapely, augmentation consistency, collate, cache, picture."""

import numpy as np
import pytest
import torch
from shapely.geometry import Point, Polygon

from mtlfw.data.batch import collate_frames
from mtlfw.data.frame import Frame
from mtlfw.data.geometry import PolygonGrid, points_in_polygons
from mtlfw.data.synthetic import generate_frame
from mtlfw.data.synthetic.dataset import SyntheticDataset
from mtlfw.data.transforms import (
    DropEmptyBoxes,
    GlobalRotation,
    GlobalScaling,
    RandomFlipX,
    RangeCrop,
)
from mtlfw.geometry.boxes import box_local_coords, points_in_boxes
from mtlfw.ops import Voxelizer


def _star_polygons(rng, k=5):
    polys = []
    for _ in range(k):  # random star-shaped (possibly concave, overlapping) polygons
        c = rng.uniform(-10, 10, 2)
        ang = np.sort(rng.uniform(0, 2 * np.pi, 9))
        r = rng.uniform(1, 5, 9)
        polys.append(np.stack([c[0] + r * np.cos(ang), c[1] + r * np.sin(ang)], 1))
    return polys


def test_points_in_polygons_matches_shapely():
    rng = np.random.default_rng(0)
    polys = _star_polygons(rng)
    pts = rng.uniform(-15, 15, (3000, 2))
    ours = points_in_polygons(pts, polys)
    shp = [Polygon(p) for p in polys]
    ref = np.array([any(s.contains(Point(*q)) for s in shp) for q in pts])
    assert np.array_equal(ours, ref)


def test_polygon_grid_answers_exactly_as_points_in_polygons():
    """The grid index gives the plain test's answer for every point, those on vertices, edges and
    the grid's own lines included, for fine and coarse cells; it tests only the boundary's points."""
    rng = np.random.default_rng(4)
    for trial in range(8):
        polys = _star_polygons(rng)
        pts = rng.uniform(-15, 15, (6000, 2))
        on_edges = [(p + np.roll(p, -1, axis=0)) / 2 for p in polys]
        pts = np.concatenate([pts, *polys, *on_edges, np.round(pts[:1500] * 2) / 2, [[np.nan, 0.0], [0.0, np.inf]]])
        want = points_in_polygons(pts, polys)
        assert 500 < want.sum() < len(pts) - 500
        for cell in (0.25, 1.0, 4.0):
            grid = PolygonGrid(polys, cell)
            assert np.array_equal(grid.contains(pts), want), (trial, cell)
    squares = [np.array([[0, 0], [4, 0], [4, 4], [0, 4.0]]), np.array([[1, 1], [2, 1], [2, 2], [1, 2.0]])]
    lattice = np.stack(np.meshgrid(np.arange(-1, 5.01, 0.25), np.arange(-1, 5.01, 0.25)), -1).reshape(-1, 2)
    for cell in (0.25, 0.5, 1.0):  # edges along the grid's lines, points on them
        assert np.array_equal(PolygonGrid(squares, cell).contains(lattice), points_in_polygons(lattice, squares))
    grid = PolygonGrid(polys, 0.25)
    assert (grid.state == 2).mean() < 0.2  # most cells answer without the exact test
    assert not PolygonGrid([], 1.0).contains(pts).any()
    with pytest.raises(ValueError, match=r"polygon 1 must be \(V, 2\)"):
        PolygonGrid([polys[0], np.zeros((4, 3))])
    with pytest.raises(ValueError, match=r"xy must be \(N, 2\)"):
        grid.contains(np.zeros((3, 3)))


def test_points_in_boxes_matches_shapely():
    rng = np.random.default_rng(1)
    boxes = np.concatenate([rng.uniform(-8, 8, (12, 2)), rng.uniform(-1, 1, (12, 1)), rng.uniform(0.5, 5, (12, 3)),
                            rng.uniform(-np.pi, np.pi, (12, 1))], 1).astype(np.float32)
    pts = rng.uniform(-10, 10, (4000, 3)).astype(np.float32)
    pts[:, 2] = rng.uniform(-3, 3, 4000)
    ours = points_in_boxes(torch.from_numpy(pts), torch.from_numpy(boxes)).numpy()
    ref = np.full(len(pts), -1)
    for j, b in reversed(list(enumerate(boxes))):
        c, s = np.cos(b[6]), np.sin(b[6])
        corners = [(b[0] + dx * c - dy * s, b[1] + dx * s + dy * c) for dx, dy in
                   ((b[3] / 2, b[4] / 2), (-b[3] / 2, b[4] / 2), (-b[3] / 2, -b[4] / 2), (b[3] / 2, -b[4] / 2))]
        poly = Polygon(corners)
        for i, p in enumerate(pts):
            if abs(p[2] - b[2]) <= b[5] / 2 and poly.contains(Point(p[0], p[1])):
                ref[i] = j
    assert np.array_equal(ours, ref)


@pytest.fixture(scope="module")
def frame():
    return generate_frame(21, beams=32)


@pytest.mark.parametrize("aug", [RandomFlipX(1.0), GlobalRotation(0.7), GlobalScaling(0.9, 1.1)])
def test_augmentation_keeps_points_boxes_and_labels_consistent(frame, aug):
    out = aug(frame, np.random.default_rng(0))
    assert out.points.shape == frame.points.shape
    inside = points_in_boxes(torch.from_numpy(out.points[:, :3]), torch.from_numpy(out.boxes))
    fg = out.labels["fg"] == 1
    # foreground points are still inside their (transformed) boxes (up to float rounding at faces)
    assert ((inside.numpy() >= 0) == fg).mean() > 0.9999
    ip = box_local_coords(torch.from_numpy(out.points[:, :3]), torch.from_numpy(out.boxes), inside).numpy()
    both = fg & (inside.numpy() >= 0)
    assert np.abs(ip[both] - out.labels["ip"][both]).max() < 1e-3
    # ground height stays the height of the ground under each (moved) point
    gc = out.labels["gc"] == 1
    assert np.abs(out.points[gc, 2] - out.labels["gh"][gc]).max() < 0.3
    assert np.array_equal(out.labels["da"], frame.labels["da"])


def test_range_crop_and_collate_with_missing_labels_and_empty_frame(frame):
    crop = RangeCrop((0.0, -40.0, -1.5, 70.4, 40.0, 4.0))
    a = crop(frame)
    assert a.points[:, 0].min() >= 0 and np.all(a.points[:, 0] < 70.4)
    b = Frame(points=frame.points[:100].copy(), labels={"gh": frame.labels["gh"][:100].copy()})
    empty = Frame(points=np.zeros((0, 4), np.float32))
    batch = collate_frames([a, b, empty], Voxelizer([0.2] * 3, (0.0, -40.0, -1.5, 70.4, 40.0, 4.0)))
    n = a.num_points + 100
    assert batch.points.shape == (n, 4) and batch.batch_size == 3
    assert torch.equal(batch.labels["fg"][a.num_points:], torch.full((100,), -1))  # absent for frame b
    assert torch.isnan(batch.labels["ip"][a.num_points:]).all()
    assert torch.equal(batch.labels["gh"][a.num_points:], torch.from_numpy(b.labels["gh"]))
    assert set(batch.voxels.indices[:, 0].tolist()) <= {0, 1}
    p2v = batch.point2voxel
    assert torch.all(batch.voxels.indices[p2v[p2v >= 0], 0] == batch.point_batch[p2v >= 0])


def test_cache_serves_the_same_frame_without_regenerating(tmp_path, monkeypatch):
    ds = SyntheticDataset(2, "val", seed=3, beams=32, cache_dir=tmp_path)
    f0 = ds[1]
    import mtlfw.data.synthetic.dataset as mod

    monkeypatch.setattr(mod, "generate_frame", lambda *a, **k: (_ for _ in ()).throw(AssertionError("regenerated")))
    f1 = SyntheticDataset(2, "val", seed=3, beams=32, cache_dir=tmp_path)[1]
    assert np.array_equal(f0.points, f1.points) and np.array_equal(f0.boxes, f1.boxes)
    for k in f0.labels:
        assert np.array_equal(f0.labels[k], f1.labels[k], equal_nan=True)
    assert SyntheticDataset(2, "train", seed=3, beams=32, cache_dir=None).frame_seed(0) != ds.frame_seed(0)
    with pytest.raises(ValueError, match="split must be one of"):
        SyntheticDataset(2, "tst")


def test_bev_picture(frame, tmp_path):
    from mtlfw.viz import BoxLayer, label_layers, render_bev

    layers = label_layers(frame)
    assert [layer.title for layer in layers] == ["DA label", "FG label", "GC label", "GH label", "IP label"]
    img = render_bev(frame.points, layers, [BoxLayer(frame.boxes)], bounds=(-30, -30, 30, 30), px_per_m=4.0)
    assert img.size == (2 * 244, 3 * 244)  # five panels of 240 px, two per row
    arr = np.asarray(img)
    assert (arr[:240, 244:484] == [255, 80, 60]).all(axis=2).any()  # foreground colour drawn in the FG panel
    from hydra import compose, initialize_config_module

    from mtlfw.apps.show import show

    with initialize_config_module("mtlfw.conf", version_base="1.3"):
        cfg = compose("show", overrides=["index=2", "data.beams=32", f"data.cache_dir={tmp_path / 'c'}",
                                         f"out={tmp_path / 'f.png'}", "extent=20"])
    show(cfg)
    assert (tmp_path / "f.png").stat().st_size > 1000


def test_frame_validation_names_the_field():
    with pytest.raises(ValueError, match="label 'gh' must have shape"):
        Frame(points=np.zeros((3, 4), np.float32), labels={"gh": np.zeros(2, np.float32)})
    with pytest.raises(ValueError, match="unknown label 'xx'"):
        Frame(points=np.zeros((3, 4), np.float32), labels={"xx": np.zeros(3)})


def test_model_handles_a_batch_with_an_empty_frame(frame):
    from mtlfw.model import MultiTaskModel
    from mtlfw.train import register_builtin

    register_builtin()
    vox = Voxelizer([0.4] * 3, (0.0, -40.0, -1.5, 70.4, 40.0, 4.0))
    crop = RangeCrop((0.0, -40.0, -1.5, 70.4, 40.0, 4.0))
    empty = Frame(points=np.zeros((0, 4), np.float32), labels={k: v[:0] for k, v in frame.labels.items()})
    batch = collate_frames([crop(frame), empty], vox)
    model = MultiTaskModel({"name": "unet3d", "bev": False}, {t: {"name": t} for t in ("fg", "ip", "da", "gc", "gh")})
    out = model(batch)
    losses = model.losses(out, batch)
    assert set(losses) == {"fg", "ip", "da", "gc", "gh"} and all(torch.isfinite(v) for v in losses.values())
    sum(losses.values()).backward()
    only_empty = collate_frames([empty], vox)
    assert only_empty.voxels.features.shape[0] == 0


def test_boxes_the_sensor_does_not_see_are_dropped(frame):
    """Boxes with fewer than min_box_points points go (the synthetic world keeps occluded
    objects: ~30 % of its boxes hold no point); points and labels stay as they are."""
    cropped = RangeCrop((0.0, -40.0, -1.5, 70.4, 40.0, 4.0))(frame)
    idx = points_in_boxes(torch.from_numpy(cropped.points[:, :3].copy()), torch.from_numpy(cropped.boxes)).numpy()
    counts = np.bincount(idx[idx >= 0], minlength=cropped.boxes.shape[0])
    assert (counts == 0).any() and (counts > 0).any()
    out = DropEmptyBoxes(1)(cropped)
    assert out.boxes.shape[0] == int((counts >= 1).sum())
    assert np.array_equal(out.boxes, cropped.boxes[counts >= 1]) and np.array_equal(out.box_labels, cropped.box_labels[counts >= 1])
    assert out.points is cropped.points and all(out.labels[k] is cropped.labels[k] for k in cropped.labels)
    assert DropEmptyBoxes(10)(cropped).boxes.shape[0] == int((counts >= 10).sum())
    assert DropEmptyBoxes(0)(cropped) is cropped
    with pytest.raises(ValueError, match="min_box_points must be >= 0"):
        DropEmptyBoxes(-1)


def test_sparsify_keeps_every_kth_ring_by_elevation_and_drops_points_with_their_labels(frame):
    from mtlfw.data.transforms import Sparsify, build_transforms

    ring = frame.attributes["ring"]
    p = frame.points
    elevation = np.arctan2(p[:, 2], np.hypot(p[:, 0], p[:, 1]))
    rings = np.unique(ring)
    by_elevation = rings[np.argsort([elevation[ring == r].mean() for r in rings])]
    out = Sparsify(beams=8)(frame, np.random.default_rng(0))
    assert set(np.unique(out.attributes["ring"])) == set(by_elevation[:: len(rings) // 8])
    kept = np.isin(ring, by_elevation[:: len(rings) // 8])
    assert out.points.shape[0] == kept.sum()
    for k, v in frame.labels.items():  # every point-wise label travels with its point
        np.testing.assert_array_equal(out.labels[k], v[kept])
    assert out.boxes.shape == frame.boxes.shape
    assert Sparsify(beams=len(rings))(frame, np.random.default_rng(0)) is frame  # all beams: the frame itself
    dropped = Sparsify(drop=0.7)(frame, np.random.default_rng(1))
    assert abs(dropped.points.shape[0] / p.shape[0] - 0.3) < 0.01
    survivors = np.random.default_rng(1).random(p.shape[0]) >= 0.7  # the draw Sparsify made
    np.testing.assert_array_equal(dropped.points, p[survivors])
    np.testing.assert_array_equal(dropped.labels["gh"], frame.labels["gh"][survivors])
    # in an evaluation pipeline, boxes left without a point go
    thin = build_transforms((0, -40, -1.5, 70.4, 40, 4), False, min_box_points=1, density={"beams": 4, "drop": 0.5})
    assert thin(frame, np.random.default_rng(0)).boxes.shape[0] < build_transforms(
        (0, -40, -1.5, 70.4, 40, 4), False, min_box_points=1)(frame, np.random.default_rng(0)).boxes.shape[0]
    with pytest.raises(ValueError, match=r"density.drop must be in \[0, 1\)"):
        Sparsify(drop=1.0)
    with pytest.raises(ValueError, match="unknown key"):
        build_transforms((0, -40, -1.5, 70.4, 40, 4), False, density={"rings": 4})
    from dataclasses import replace

    with pytest.raises(ValueError, match="no per-point `ring` attribute"):
        Sparsify(beams=8)(replace(frame, attributes={}), np.random.default_rng(0))


def test_synthetic_test_split_is_held_out_from_train_and_val(tmp_path):
    from mtlfw.data.datamodule import synthetic_datamodule

    dm = synthetic_datamodule(train_frames=1, val_frames=1, test_frames=1, beams=32, cache_dir=str(tmp_path),
                              density={"beams": 8})
    frames = {s: dm.dataset(s).frames[0] for s in ("train", "val", "test")}
    assert len({f.points.shape[0] for f in frames.values()}) == 3  # three worlds
    # evaluation frames are thinned, training frames never
    assert len(np.unique(dm.dataset("test")[0].attributes["ring"])) <= 8
    assert len(np.unique(dm.dataset("train")[0].attributes["ring"])) > 8
    assert len(dm.eval_dataloader("test")) == 1
    with pytest.raises(ValueError, match="has no test split"):
        synthetic_datamodule(train_frames=1, val_frames=1, beams=32, cache_dir=str(tmp_path)).dataset("test")
