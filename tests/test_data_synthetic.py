"""The synthetic world: determinism, labels consistent with the scene's geometry, sequences."""

import numpy as np
import pytest
import torch

from mtlfw.data.synthetic import (
    LidarConfig,
    SpinningLidar,
    World,
    generate_frame,
    make_frame,
    sequence,
)
from mtlfw.geometry.boxes import points_in_boxes


@pytest.fixture(scope="module")
def frame():
    return generate_frame(11, beams=32)


def test_deterministic_by_seed():
    a, b, c = generate_frame(5, beams=32), generate_frame(5, beams=32), generate_frame(6, beams=32)
    assert np.array_equal(a.points, b.points) and np.array_equal(a.boxes, b.boxes)
    for k in a.labels:
        assert np.array_equal(a.labels[k], b.labels[k], equal_nan=True)
    assert a.points.shape != c.points.shape or not np.array_equal(a.points, c.points)


def test_frame_has_every_label_and_realistic_content(frame):
    assert set(frame.labels) == {"fg", "ip", "da", "gc", "gh"}
    n = frame.num_points
    assert 30_000 < n < 70_000  # 32 beams x 1800 azimuths, minus sky and dropout
    assert set(np.unique(frame.box_labels)) == {0, 1}  # vehicles and pedestrians
    l = frame.boxes[frame.box_labels == 0, 3]
    assert l.min() < 5.0 and l.max() > 6.0  # cars to trucks
    for k in ("fg", "da", "gc"):
        assert 0 < frame.labels[k].mean() < 1
    r = np.hypot(frame.points[:, 0], frame.points[:, 1])
    near, far = (r < 20).sum() / (np.pi * 20**2), ((r > 40) & (r < 60)).sum() / (np.pi * (60**2 - 40**2))
    assert near > 10 * far  # density falls with range


def test_labels_consistent_with_geometry(frame):
    pts, lab = frame.points, frame.labels
    fg = lab["fg"] == 1
    inside = points_in_boxes(torch.from_numpy(pts[:, :3]), torch.from_numpy(frame.boxes)).numpy()
    assert np.array_equal(fg, inside >= 0)  # every FG point is inside a box, and only those
    ip = lab["ip"]
    assert np.all(np.isfinite(ip[fg])) and np.all(np.isnan(ip[~fg]))
    assert ip[fg].min() >= 0 and ip[fg].max() <= 1
    assert not np.any((lab["da"] == 1) & fg)  # DA excludes FG
    # ground returns sit on the terrain: within the curb height plus range noise of GH
    gc = lab["gc"] == 1
    assert np.abs(pts[gc, 2] - lab["gh"][gc]).max() < 0.25
    assert np.isfinite(lab["gh"]).all()


def test_every_object_has_a_front_its_points_show():
    """Cars, trucks, buses and pedestrians are shaped so that their front and rear differ (the
    heading, and IP x, can be read from the points): in each object's box frame (IP x: 0 rear,
    1 front), the highest return over the front quarter sits lower than over the rear quarter,
    for most objects with points at both ends (a box one would face backwards looks the same
    only where occlusion hides an end). Measured: 47 of the 51 objects with 2 returns at either
    end in 4 frames of 64 beams."""
    lower, total, kinds = 0, 0, set()
    for seed in range(4):
        f = generate_frame(seed, beams=64)
        idx = points_in_boxes(torch.from_numpy(f.points[:, :3]), torch.from_numpy(f.boxes)).numpy()
        x = f.labels["ip"][:, 0]
        for b in range(f.boxes.shape[0]):
            own = idx == b
            front, rear = own & (x > 0.75), own & (x < 0.25)
            if front.sum() < 2 or rear.sum() < 2:
                continue
            total += 1
            lower += f.points[front, 2].max() < f.points[rear, 2].max() - 0.05
            length = f.boxes[b, 3]
            kinds.add("pedestrian" if f.box_labels[b] == 1 else "car" if length <= 6.5 else "truck" if length <= 10 else "bus")
    assert kinds == {"car", "truck", "bus", "pedestrian"}, kinds
    assert total > 40 and lower / total > 0.85, (lower, total)


def test_vehicles_face_their_sides_traffic():
    """Right-hand traffic on every road: a vehicle on the right of ``road.yaw`` (v < 0) heads
    along it and one on the left against it, parked or moving (parked cars face their side's
    traffic, as they stand at a curb)."""
    from mtlfw.data.synthetic.world import VEHICLE

    seen = {(moving, right): 0 for moving in (False, True) for right in (False, True)}
    for seed in range(6):
        w = World(seed)
        for box, label, vel in zip(w.objects, w.object_labels, w.velocities, strict=True):
            on = [r for r in w.roads if r.contains(box[0], box[1])]
            if label != VEHICLE or len(on) != 1:
                continue  # off the roads, or in a junction, where the road is ambiguous
            road = on[0]
            _, v = road.local(box[0], box[1])
            along = abs(np.angle(np.exp(1j * (box[6] - road.yaw)))) < np.pi / 2
            assert along == (v < 0), (seed, box, v)
            seen[(bool(np.hypot(*vel) > 0), bool(v < 0))] += 1
    assert min(seen.values()) > 5, seen


def test_ground_height_matches_the_world_height_function(frame):
    world = World(11)
    pose = frame.pose
    world_xyz = frame.points[:, :3].astype(np.float64) @ pose[:3, :3].T + pose[:3, 3]
    expected = world.ground_height(world_xyz[:, 0], world_xyz[:, 1]) - pose[2, 3]
    assert np.abs(frame.labels["gh"] - expected).max() < 1e-4
    # and DA is exactly the road polygons minus objects
    on_road = world.on_road(world_xyz[:, 0], world_xyz[:, 1])
    assert np.array_equal(frame.labels["da"] == 1, on_road & (frame.labels["fg"] == 0))


def test_occlusion_nothing_is_seen_through_a_box():
    world = World(3)
    lidar = SpinningLidar(LidarConfig(beams=32, dropout=0.0, far_dropout=0.0))
    f = make_frame(world, lidar, (0.0, -world.roads[0].width / 4, 0.0))
    # every object point is on the sensor-facing side of its box: no ray passes through a box
    o = np.array([0.0, 0.0, lidar.config.mount_height])
    boxes = torch.from_numpy(f.boxes)
    fg = f.labels["fg"] == 1
    pts = torch.from_numpy(f.points[:, :3])
    # points of the scan that lie behind a foreground point on the same ray do not exist:
    # march each background point's ray and check it crosses no box before the point
    bg = torch.nonzero(torch.from_numpy(~fg)).squeeze(1)[::50]
    ts = torch.linspace(0.05, 0.95, 40)
    ray = torch.from_numpy(o).float()[None, None] + ts[None, :, None] * (pts[bg][:, None] - torch.from_numpy(o).float())
    hit = points_in_boxes(ray.reshape(-1, 3), boxes).view(bg.numel(), -1)
    assert (hit >= 0).float().mean().item() < 0.005


def test_sequence_moves_the_ego_and_keeps_the_world():
    frames = list(sequence(2, 3, speed=10.0, beams=32))
    xs = [f.pose[0, 3] for f in frames]
    assert np.allclose(np.diff(xs), 1.0)  # 10 m/s at 10 Hz
    assert [f.meta["index"] for f in frames] == [0, 1, 2]
    assert frames[0].meta["world_seed"] == frames[2].meta["world_seed"] == 2
