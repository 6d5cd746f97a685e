"""Rotated IoU and NMS against shapely and brute force."""

import math

import numpy as np
import pytest
import torch
from shapely.geometry import Polygon

from mtlfw.geometry import box_iou_3d, box_iou_bev, nms_rotated


def _poly(b):
    c, s = math.cos(b[6]), math.sin(b[6])
    pts = [(b[0] + dx * c - dy * s, b[1] + dx * s + dy * c)
           for dx, dy in ((b[3] / 2, b[4] / 2), (-b[3] / 2, b[4] / 2), (-b[3] / 2, -b[4] / 2), (b[3] / 2, -b[4] / 2))]
    return Polygon(pts)


def _ref(a, b, three_d=False):
    out = np.zeros((len(a), len(b)))
    for i, x in enumerate(a):
        px = _poly(x)
        for j, y in enumerate(b):
            inter = px.intersection(_poly(y)).area
            if three_d:
                dz = max(0.0, min(x[2] + x[5] / 2, y[2] + y[5] / 2) - max(x[2] - x[5] / 2, y[2] - y[5] / 2))
                vi = inter * dz
                out[i, j] = vi / (x[3] * x[4] * x[5] + y[3] * y[4] * y[5] - vi)
            else:
                out[i, j] = inter / (x[3] * x[4] + y[3] * y[4] - inter)
    return out


def _random_boxes(rng, n, spread=4.0):
    return np.concatenate([rng.uniform(-spread, spread, (n, 2)), rng.uniform(-1, 1, (n, 1)), rng.uniform(0.5, 5, (n, 2)),
                           rng.uniform(0.5, 3, (n, 1)), rng.uniform(-np.pi, np.pi, (n, 1))], 1)


def test_bev_and_3d_iou_match_shapely_on_random_pairs():
    rng = np.random.default_rng(0)
    a, b = _random_boxes(rng, 60), _random_boxes(rng, 50)  # 3000 pairs
    ta, tb = torch.tensor(a, dtype=torch.float32), torch.tensor(b, dtype=torch.float32)
    a32, b32 = ta.double().numpy(), tb.double().numpy()  # the reference sees the same float32 boxes
    bev = box_iou_bev(ta, tb).double().numpy()
    ref = _ref(a32, b32)
    assert (ref > 0).mean() > 0.2  # plenty of overlapping pairs
    assert np.abs(bev - ref).max() <= 1e-5
    assert np.abs(box_iou_3d(ta, tb).double().numpy() - _ref(a32, b32, True)).max() <= 1e-5


def test_corner_to_corner_pairs_at_the_edge_of_reach_are_not_skipped():
    """Pairs are clipped only where the boxes' BEV circumcircles meet: boxes turned so that
    their corners point at each other, centres a hair nearer than the two half-diagonals
    (they overlap) or farther (they do not), agree with shapely; far pairs are exactly 0."""
    rng = np.random.default_rng(5)
    rows_a, rows_b = [], []
    for _ in range(40):
        la, wa, lb, wb = rng.uniform(0.5, 6.0, 4)
        phi = rng.uniform(-math.pi, math.pi)
        d = (math.hypot(la, wa) + math.hypot(lb, wb)) / 2 + rng.choice([-1e-2, -1e-3, 1e-3])
        rows_a.append([0.0, 0.0, 0.0, la, wa, 1.0, phi - math.atan2(wa, la)])
        rows_b.append([d * math.cos(phi), d * math.sin(phi), 0.0, lb, wb, 1.0, phi + math.pi - math.atan2(wb, lb)])
    a, b = np.array(rows_a), np.array(rows_b)
    ta, tb = torch.tensor(a), torch.tensor(b)
    bev, ref = box_iou_bev(ta, tb).numpy(), _ref(a, b)
    assert 5 < (np.diag(ref) > 0).sum() < 35  # both sides of the edge are there
    assert np.abs(bev - ref).max() <= 1e-9
    assert np.abs(box_iou_3d(ta, tb).numpy() - _ref(a, b, True)).max() <= 1e-9
    far = tb.clone()
    far[:, 0] += 1000.0
    assert torch.equal(box_iou_bev(ta, far), torch.zeros(40, 40, dtype=torch.float64))


@pytest.mark.parametrize("yaw", [0.0, 0.3, math.pi / 2, math.pi])
def test_special_cases_are_exact(yaw):
    base = torch.tensor([[1.0, 2.0, 0.0, 4.0, 2.0, 1.5, yaw]])
    assert box_iou_bev(base, base).item() == pytest.approx(1.0, abs=1e-6)  # identical
    assert box_iou_3d(base, base).item() == pytest.approx(1.0, abs=1e-6)
    c, s = math.cos(yaw), math.sin(yaw)
    far = base.clone()
    far[0, :2] += torch.tensor([10 * c, 10 * s])
    assert box_iou_bev(base, far).item() == 0.0  # disjoint
    touch = base.clone()
    touch[0, :2] += torch.tensor([4 * c, 4 * s])  # shares one edge
    assert box_iou_bev(base, touch).item() == pytest.approx(0.0, abs=1e-6)
    inner = base.clone()
    inner[0, 3:5] = torch.tensor([2.0, 1.0])  # contained: IoU = area ratio
    assert box_iou_bev(base, inner).item() == pytest.approx(2.0 / 8.0, abs=1e-6)
    half = base.clone()
    half[0, :2] += torch.tensor([2 * c, 2 * s])
    assert box_iou_bev(base, half).item() == pytest.approx(4.0 / 12.0, abs=1e-6)
    for eps in (1e-4, 1e-6):  # nearly parallel
        tilt = base.clone()
        tilt[0, 6] += eps
        ref = _ref(base.double().numpy(), tilt.double().numpy())[0, 0]
        assert box_iou_bev(base, tilt).item() == pytest.approx(ref, abs=1e-5)
    # vertical offset only affects 3D
    up = base.clone()
    up[0, 2] += 0.75
    assert box_iou_bev(base, up).item() == pytest.approx(1.0, abs=1e-6)
    assert box_iou_3d(base, up).item() == pytest.approx(0.75 / 2.25, abs=1e-6)


def _brute_nms(boxes, scores, thr, labels=None):
    order = sorted(range(len(scores)), key=lambda i: (-scores[i], i))
    keep = []
    for i in order:
        ok = True
        for k in keep:
            if labels is not None and labels[i] != labels[k]:
                continue
            if _ref(boxes[[i]], boxes[[k]])[0, 0] > thr:
                ok = False
                break
        if ok:
            keep.append(i)
    return keep


def test_nms_matches_brute_force_per_class_and_agnostic():
    rng = np.random.default_rng(2)
    boxes = _random_boxes(rng, 80, spread=6.0)
    scores = rng.random(80).round(2)  # ties included
    labels = rng.integers(0, 2, 80)
    tb, ts = torch.tensor(boxes, dtype=torch.float64), torch.tensor(scores)
    assert nms_rotated(tb, ts, 0.3).tolist() == _brute_nms(boxes, scores, 0.3)
    assert nms_rotated(tb, ts, 0.3, torch.tensor(labels)).tolist() == _brute_nms(boxes, scores, 0.3, labels)
    assert nms_rotated(tb[:0], ts[:0], 0.5).numel() == 0
    with pytest.raises(ValueError, match="scores must be"):
        nms_rotated(tb, ts[:3], 0.5)


def test_shapes_and_errors():
    a = torch.zeros(3, 7)
    assert box_iou_bev(a, torch.zeros(0, 7)).shape == (3, 0)
    with pytest.raises(ValueError, match=r"\(M, 7\)"):
        box_iou_bev(torch.zeros(3, 6), a)


def test_paired_iou_equals_diagonal_of_pairwise():
    from mtlfw.geometry.iou import box_iou_bev_paired

    rng = np.random.default_rng(7)
    a = torch.tensor(_random_boxes(rng, 200), dtype=torch.float32)
    b = torch.tensor(_random_boxes(rng, 200), dtype=torch.float32)
    assert torch.allclose(box_iou_bev_paired(a, b), torch.diagonal(box_iou_bev(a, b)), atol=1e-7)


def test_points_in_boxes_equals_the_all_pairs_test_with_overlaps():
    """The per-box crop gives exactly the all-pairs answer, lowest index winning where boxes overlap."""
    from mtlfw.geometry.boxes import points_in_boxes, points_to_box_frame

    g = torch.Generator().manual_seed(3)
    pts = torch.rand(20000, 4, generator=g) * torch.tensor([60.0, 60, 4, 1]) - torch.tensor([30.0, 30, 1, 0])
    b = torch.cat([torch.rand(40, 2, generator=g) * 50 - 25, torch.rand(40, 1, generator=g),
                   torch.rand(40, 3, generator=g) * 5 + 0.3, torch.rand(40, 1, generator=g) * 6.3 - 3.1], 1)
    b[:8] = b[8:16] + 0.2  # overlapping pairs
    local = points_to_box_frame(pts[:, :3], b)
    inside = (local.abs() <= b[:, 3:6][None] / 2).all(dim=-1)
    want = torch.where(inside.any(1), inside.to(torch.uint8).argmax(1), torch.full((pts.shape[0],), -1))
    got = points_in_boxes(pts, b)
    assert torch.equal(got, want) and (got >= 0).sum() > 500 and (inside.sum(1) > 1).any()
    assert torch.equal(points_in_boxes(pts, b, chunk=257), want)  # in slices of the (point, box) pairs
    assert torch.equal(points_in_boxes(pts.double(), b.double()), want)
    # a box with a non-finite value holds no point; the others keep their indices
    bad = b.clone()
    bad[3, 0], bad[5, 6] = float("nan"), float("inf")
    keep = torch.ones(40, dtype=torch.bool)
    keep[[3, 5]] = False
    inside_kept = inside & keep
    want_bad = torch.where(inside_kept.any(1), inside_kept.to(torch.uint8).argmax(1), torch.full((pts.shape[0],), -1))
    assert torch.equal(points_in_boxes(pts, bad), want_bad) and not torch.equal(want_bad, want)
    # a far box beside a field-sized one, NaN points: the grid grows its cells, NaN is outside
    far = torch.tensor([[0.0, 0, 0, 70, 70, 10, 0.3], [1e6, 0, 0, 1, 1, 1, 0]])
    p2 = pts.clone()
    p2[:10, 0] = float("nan")
    got_far = points_in_boxes(p2, far)
    assert (got_far[:10] == -1).all() and (got_far[10:] == 0).sum() > 10000 and not (got_far == 1).any()


def test_native_points_in_boxes_equals_the_torch_path_bit_for_bit(monkeypatch):
    """The C version (float32 CPU tensors) against the PyTorch path: training frames, points
    on the boxes' faces and corners (where a fused multiply-add would flip the answer), NaN and
    inf points, non-finite and overlapping boxes, strided point rows."""
    from mtlfw.data.synthetic import generate_frame
    from mtlfw.geometry.boxes import points_in_boxes
    from mtlfw.ops import native

    if not native.available():
        pytest.skip("no native kernels (no C compiler)")
    g = torch.Generator().manual_seed(11)
    cases = []
    for seed in (3, 8):
        f = generate_frame(seed, beams=32)
        cases.append((torch.from_numpy(f.points), torch.from_numpy(f.boxes)))
    b = torch.cat([torch.rand(30, 2, generator=g) * 40 - 20, torch.rand(30, 1, generator=g),
                   torch.rand(30, 3, generator=g) * 5 + 0.3, torch.rand(30, 1, generator=g) * 6.3 - 3.1], 1)
    b[:6] = b[6:12] + 0.1
    b[20, 3], b[21, 6] = float("nan"), float("-inf")
    # points on faces and corners: (+-l/2, +-w/2, +-h/2) and face centres, in each box's frame
    u = torch.tensor([[sx, sy, sz] for sx in (-0.5, 0, 0.5) for sy in (-0.5, 0, 0.5) for sz in (-0.5, 0, 0.5)])
    loc = u[None] * b[:, None, 3:6]
    c, s = torch.cos(b[:, 6])[:, None], torch.sin(b[:, 6])[:, None]
    face = torch.stack([b[:, None, 0] + loc[..., 0] * c - loc[..., 1] * s, b[:, None, 1] + loc[..., 0] * s + loc[..., 1] * c,
                        b[:, None, 2] + loc[..., 2]], -1).reshape(-1, 3)
    rnd = torch.rand(20000, 3, generator=g) * torch.tensor([48.0, 48, 4]) - torch.tensor([24.0, 24, 1.5])
    pts = torch.cat([face, rnd, torch.tensor([[float("nan"), 0, 0], [0, float("inf"), 0], [1, 1, float("nan")]])])
    cases.append((pts, b))
    wide = torch.cat([pts, torch.randn(pts.shape[0], 2, generator=g)], 1)
    cases.append((wide[:, :3], b))  # strided rows (a view of the first three columns)
    for p, bx in cases:
        got = points_in_boxes(p, bx)
        with monkeypatch.context() as mp:
            mp.setattr(native, "usable", lambda *t: False)
            want = points_in_boxes(p, bx)
        assert torch.equal(got, want), int((got != want).sum())
        assert (want >= 0).sum() > 100
    assert (points_in_boxes(pts, b)[: face.shape[0]] >= 0).sum() > 0.5 * face.shape[0]  # faces count as inside
