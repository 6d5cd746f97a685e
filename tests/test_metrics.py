"""Metrics against hand-computed cases, scikit-learn and brute force; DDP merging."""

import math
import os

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp
from sklearn.metrics import accuracy_score, average_precision_score, jaccard_score

from mtlfw.metrics import (
    BinarySegmentationMetrics,
    BinnedErrors,
    DetectionAP,
    GroundHeightMetrics,
    interpolated_ap,
)


def _brute_ap(scores, tp, num_gt, points=40):
    """Every distinct threshold counted from scratch: max precision at recall >= r."""
    levels = [i / 40 for i in range(1, 41)] if points == 40 else [i / 10 for i in range(11)]
    pr = []
    for thr in sorted(set(scores)):
        sel = [t for s, t in zip(scores, tp) if s >= thr]
        pr.append((sum(sel) / len(sel), sum(sel) / num_gt))
    return float(np.mean([max([p for p, r in pr if r >= lv - 1e-12], default=0.0) for lv in levels]))


def test_ap_hand_cases():
    s = torch.tensor([0.9, 0.8, 0.7])
    assert interpolated_ap(s, torch.tensor([1.0, 1.0, 1.0]), 3) == pytest.approx(1.0)  # perfect
    assert interpolated_ap(s, torch.tensor([0.0, 0.0, 0.0]), 3) == 0.0  # none matched
    assert interpolated_ap(torch.zeros(0), torch.zeros(0), 3) == 0.0  # no detections
    assert math.isnan(interpolated_ap(s, torch.zeros(3), 0))  # no ground truth
    # one object found once, and a duplicate detection of it (a false positive) ranked after
    assert interpolated_ap(torch.tensor([0.9, 0.8]), torch.tensor([1.0, 0.0]), 1) == pytest.approx(1.0)
    # the duplicate ranked first: precision 1/2 at every recall level
    assert interpolated_ap(torch.tensor([0.9, 0.8]), torch.tensor([0.0, 1.0]), 1) == pytest.approx(0.5)
    # a tie between a false and a true positive cannot favour the true one
    assert interpolated_ap(torch.tensor([0.5, 0.5]), torch.tensor([0.0, 1.0]), 1) == pytest.approx(0.5)
    # half of the objects found at full precision: R40 counts recall levels up to 0.5
    assert interpolated_ap(torch.tensor([0.9]), torch.tensor([1.0]), 2) == pytest.approx(20 / 40)
    assert interpolated_ap(torch.tensor([0.9]), torch.tensor([1.0]), 2, recall_points=11) == pytest.approx(6 / 11)


@pytest.mark.parametrize("points", [40, 11])
def test_ap_matches_brute_force_on_random_detections(points):
    rng = np.random.default_rng(points)
    for _ in range(20):
        n = int(rng.integers(1, 60))
        scores = rng.integers(0, 25, n) / 25.0  # many ties
        tp = (rng.random(n) < 0.5).astype(float)
        num_gt = int(tp.sum() + rng.integers(0, 5)) or 1
        ours = interpolated_ap(torch.tensor(scores), torch.tensor(tp), num_gt, points)
        assert ours == pytest.approx(_brute_ap(list(scores), list(tp), num_gt, points), abs=1e-9)


def _box(x, y, l=4.0, w=2.0, yaw=0.0):
    return [x, y, 0.0, l, w, 1.5, yaw]


def test_detection_ap_matching_ranges_and_classes():
    m = DetectionAP(["VEHICLE", "PEDESTRIAN"])
    gt = torch.tensor([_box(10, 0), _box(40, 0), _box(60, 5), _box(12, 3, 0.6, 0.6)])
    gl = torch.tensor([0, 0, 0, 1])
    pred = torch.tensor([_box(10.1, 0), _box(10, 0.05), _box(40, 0), _box(35, 20), _box(12, 3, 0.6, 0.6)])
    ps = torch.tensor([0.9, 0.8, 0.7, 0.95, 0.6])
    pl = torch.tensor([0, 0, 0, 0, 1])
    m.update([pred], [ps], [pl], [gt], [gl])
    r = {k: float(v) for k, v in m.compute().items()}
    # 0-30 m: the 10 m car is found (0.9); its duplicate (0.8) is a false positive after it -> AP 1
    assert r["ap_bev/VEHICLE/0-30m"] == pytest.approx(1.0)
    # 30-50 m: a false positive at 0.95 (at 40 m) before the true one: precision 1/2 -> AP 0.5
    assert r["ap_bev/VEHICLE/30-50m"] == pytest.approx(0.5)
    # 50-70 m: the 60 m car is missed
    assert r["ap_bev/VEHICLE/50-70m"] == 0.0
    assert r["ap_bev/PEDESTRIAN/0-30m"] == pytest.approx(1.0)
    assert math.isnan(r["ap_bev/PEDESTRIAN/30-50m"])  # no ground truth there: not in the mean
    assert r["map_bev"] == pytest.approx((1.0 + 0.5 + 0.0 + 1.0) / 4)
    # what each AP rests on: one car per range, one pedestrian near
    assert [r[f"num_gt/VEHICLE/{b}"] for b in ("0-30m", "30-50m", "50-70m")] == [1, 1, 1]
    assert [r[f"num_gt/PEDESTRIAN/{b}"] for b in ("0-30m", "30-50m", "50-70m")] == [1, 0, 0]


def test_detection_heading_aos_and_accuracy():
    """Three cars found at BEV IoU 1: one facing the right way, one turned by 180 degrees (same
    IoU, so AP is 1), one turned by 90 degrees (a square-ish box: 2 x 2, IoU 1 still). AOS counts
    each by (1 + cos dyaw) / 2 = 1, 0, 0.5; in score order the precision at recall 1/3, 2/3, 1
    is 1, 1/2, 1/2 (R40: 13 levels at 1, 27 at 0.5); 1 of the 3 matches faces within 90 deg."""
    m = DetectionAP(["VEHICLE"])
    gt = torch.tensor([_box(10, 0), _box(15, 5), _box(20, -5, 2.0, 2.0)])
    pred = torch.tensor([_box(10, 0), _box(15, 5, yaw=math.pi), _box(20, -5, 2.0, 2.0, yaw=math.pi / 2)])
    m.update([pred], [torch.tensor([0.9, 0.8, 0.7])], [torch.tensor([0, 0, 0])], [gt], [torch.tensor([0, 0, 0])])
    r = {k: float(v) for k, v in m.compute().items()}
    assert r["ap_bev/VEHICLE/0-30m"] == pytest.approx(1.0)
    assert r["aos_bev/VEHICLE/0-30m"] == pytest.approx((13 * 1.0 + 27 * 0.5) / 40)
    assert r["maos_bev"] == pytest.approx(r["aos_bev/VEHICLE/0-30m"])  # the other bins have no ground truth
    assert r["heading_acc/VEHICLE"] == pytest.approx(1 / 3)
    from mtlfw.heads.detection import DetectionHead

    rows = {row[0]: row[1:] for row in DetectionHead.report(None, r, "val")[0].rows}
    assert rows["AOS_BEV VEHICLE"][0] == f"{100 * r['aos_bev/VEHICLE/0-30m']:.2f}"
    assert rows["VEHICLE matches facing the right way (%)"][0] == "33.33"
    assert rows["VEHICLE ground-truth objects"] == ["3", "0", "0"]


def test_detection_ap_iou_thresholds_bev_vs_3d():
    m = DetectionAP(["VEHICLE"])
    gt = torch.tensor([_box(10, 0)])
    shifted = torch.tensor([[10.0, 0.0, 0.5, 4.0, 2.0, 1.5, 0.0]])  # same BEV box, 0.5 m higher
    m.update([shifted], [torch.tensor([0.9])], [torch.tensor([0])], [gt], [torch.tensor([0])])
    r = m.compute()
    assert float(r["ap_bev/VEHICLE/0-30m"]) == pytest.approx(1.0)  # BEV IoU 1.0
    assert float(r["ap_3d/VEHICLE/0-30m"]) == 0.0  # 3D IoU 1.0/2.0 = 0.5 < 0.7


def test_detection_ap_at_the_strict_and_the_loose_iou_threshold():
    """A car found with BEV IoU 0.6 (shifted 1 m along its 4 m length: 3 / 5 overlap) misses at
    0.7 and hits at 0.5; a pedestrian at IoU 1/3 misses at 0.5 and hits at 0.25. The loose
    keys carry their threshold, and the report shows both rows."""
    m = DetectionAP(["VEHICLE", "PEDESTRIAN"])
    gt = torch.tensor([_box(10, 0), _box(12, 5, 0.6, 0.6)])
    pred = torch.tensor([_box(11, 0), _box(12.3, 5, 0.6, 0.6)])  # pedestrian: 0.3 / 0.9 overlap
    m.update([pred], [torch.tensor([0.9, 0.8])], [torch.tensor([0, 1])], [gt], [torch.tensor([0, 1])])
    r = {k: float(v) for k, v in m.compute().items()}
    assert r["ap_bev/VEHICLE/0-30m"] == 0.0 and r["ap_bev@0.5/VEHICLE/0-30m"] == pytest.approx(1.0)
    assert r["ap_bev/PEDESTRIAN/0-30m"] == 0.0 and r["ap_bev@0.25/PEDESTRIAN/0-30m"] == pytest.approx(1.0)
    assert r["map_bev"] == 0.0 and r["map_bev_loose"] == pytest.approx(1.0)
    assert r["ap_3d@0.5/VEHICLE/0-30m"] == pytest.approx(1.0)  # same height: 3D IoU = BEV IoU
    from mtlfw.heads import AnchorDetectionHead
    from mtlfw.train import register_builtin

    register_builtin()
    head = AnchorDetectionHead(16, (0.0, -40.0, -1.5, 70.4, 40.0, 4.0), bev_backbone=False)
    rows = {row[0]: row[1] for row in head.report(r, "od")[0].rows}
    assert rows["AP_BEV VEHICLE @0.7"] == "0.00" and rows["AP_BEV VEHICLE @0.5"] == "100.00"
    assert rows["AP_BEV PEDESTRIAN @0.25"] == "100.00" and rows["mAP_BEV (loose IoU)"] == "100.00"
    strict_only = DetectionAP(["VEHICLE"], loose_iou_thresholds=None)
    strict_only.update([pred[:1]], [torch.tensor([0.9])], [torch.tensor([0])], [gt[:1]], [torch.tensor([0])])
    assert not any("@" in k or "loose" in k for k in strict_only.compute())


def test_point_metrics_match_sklearn_and_ignore_unlabelled():
    rng = np.random.default_rng(0)
    p = rng.random(5000)
    y = (rng.random(5000) < 0.3 + 0.4 * p).astype(int)
    y[:300] = -1  # unlabelled
    m = BinarySegmentationMetrics()
    m.update(torch.tensor(p[:2500]), torch.tensor(y[:2500]))
    m.update(torch.tensor(p[2500:]), torch.tensor(y[2500:]))
    r = {k: float(v) for k, v in m.compute().items()}
    keep = y >= 0
    assert r["ap"] == pytest.approx(average_precision_score(y[keep], p[keep]), abs=1e-6)
    assert r["iou"] == pytest.approx(jaccard_score(y[keep], p[keep] >= 0.5), abs=1e-6)
    assert r["acc"] == pytest.approx(accuracy_score(y[keep], p[keep] >= 0.5), abs=1e-6)


def test_range_bins_and_ground_height_baseline_on_constructed_points():
    m = GroundHeightMetrics()
    ranges = torch.tensor([10.0, 20.0, 35.0, 55.0, 80.0])
    target = torch.tensor([0.1, -0.2, 0.3, 0.0, 1.0])
    pred = torch.tensor([0.2, -0.2, 0.0, 0.4, 1.0])
    fg = torch.tensor([1, 0, 1, 0, 0])
    m.update(pred, target, ranges, fg)
    r = {k: float(v) for k, v in m.compute().items()}
    assert r["rmse_0-30m"] == pytest.approx(100 * math.sqrt((0.01 + 0) / 2))
    assert r["mae_30-50m"] == pytest.approx(30.0)
    assert r["mae_50-70m"] == pytest.approx(40.0)
    assert r["mae_all"] == pytest.approx(100 * (0.1 + 0 + 0.3 + 0.4 + 0) / 5)  # the 80 m point counts overall
    assert r["fg_mae_all"] == pytest.approx(100 * (0.1 + 0.3) / 2)
    assert r["plane_mae_all"] == pytest.approx(100 * (0.1 + 0.2 + 0.3 + 0 + 1.0) / 5)  # the z = 0 plane
    e = BinnedErrors(scale=100.0)
    e.update(torch.tensor([[0.5, 0.5, 0.5]]), torch.tensor([[0.4, 0.5, 0.8]]), torch.tensor([5.0]))
    assert float(e.compute()["mae_all"]) == pytest.approx(100 * 0.4 / 3)


def _ddp_worker(rank, world, port, queue, data):
    import torch.distributed as dist

    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    dist.init_process_group("gloo", rank=rank, world_size=world)
    try:
        det = DetectionAP(["VEHICLE"])
        seg = BinarySegmentationMetrics()
        gh = GroundHeightMetrics()
        frames, (p, y), (pred, tgt, rng_) = data
        for i in range(rank, len(frames), world):
            pb, ps, gb = frames[i]
            det.update([pb], [ps], [torch.zeros(len(ps), dtype=torch.long)], [gb], [torch.zeros(len(gb), dtype=torch.long)])
        half = slice(rank * len(p) // world, (rank + 1) * len(p) // world)
        seg.update(p[half], y[half])
        gh.update(pred[half], tgt[half], rng_[half])
        out = {**{f"det/{k}": float(v) for k, v in det.compute().items()}, **{f"seg/{k}": float(v) for k, v in seg.compute().items()},
               **{f"gh/{k}": float(v) for k, v in gh.compute().items()}}
        queue.put((rank, out))
    finally:
        dist.destroy_process_group()


def _random_frames(rng, n):
    frames = []
    for _ in range(n):
        g = int(rng.integers(0, 4))
        gb = torch.tensor([_box(*rng.uniform(5, 65, 1), *rng.uniform(-5, 5, 1)) for _ in range(g)]).reshape(-1, 7)
        pb = gb.clone() + torch.randn_like(gb) * torch.tensor([0.3, 0.3, 0, 0, 0, 0, 0.05])
        extra = torch.tensor([_box(*rng.uniform(5, 65, 1), *rng.uniform(-5, 5, 1)) for _ in range(int(rng.integers(0, 3)))]).reshape(-1, 7)
        pb = torch.cat([pb, extra])
        frames.append((pb, torch.tensor(rng.random(len(pb)), dtype=torch.float32), gb))
    return frames


@pytest.mark.slow
def test_metrics_merged_over_two_ddp_ranks_equal_the_whole_set():
    rng = np.random.default_rng(5)
    frames = _random_frames(rng, 9)  # uneven split: 5 and 4 frames
    p = torch.tensor(rng.random(999), dtype=torch.float32)
    y = torch.tensor((rng.random(999) < 0.4).astype(int))
    pred, tgt, rg = torch.randn(999), torch.randn(999), torch.tensor(rng.uniform(0, 80, 999), dtype=torch.float32)
    whole_det, whole_seg, whole_gh = DetectionAP(["VEHICLE"]), BinarySegmentationMetrics(), GroundHeightMetrics()
    for pb, ps, gb in frames:
        whole_det.update([pb], [ps], [torch.zeros(len(ps), dtype=torch.long)], [gb], [torch.zeros(len(gb), dtype=torch.long)])
    whole_seg.update(p, y)
    whole_gh.update(pred, tgt, rg)
    expected = {**{f"det/{k}": float(v) for k, v in whole_det.compute().items()},
                **{f"seg/{k}": float(v) for k, v in whole_seg.compute().items()},
                **{f"gh/{k}": float(v) for k, v in whole_gh.compute().items()}}
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    port = 29500 + int(rng.integers(0, 2000))
    procs = [ctx.Process(target=_ddp_worker, args=(r, 2, port, q, (frames, (p, y), (pred, tgt, rg)))) for r in range(2)]
    for pr in procs:
        pr.start()
    results = dict(q.get(timeout=120) for _ in procs)
    for pr in procs:
        pr.join(timeout=60)
    for rank in (0, 1):
        got = results[rank]
        assert set(got) == set(expected)
        for k, v in expected.items():
            if math.isnan(v):
                assert math.isnan(got[k]), k
            else:
                assert got[k] == pytest.approx(v, abs=1e-6), k


def test_kitti_ap_by_difficulty_ignores_harder_boxes_as_kittis_evaluation_does():
    """One KITTI frame: three cars of difficulty easy, moderate, hard; detections on the easy and
    the hard one and a false positive (the moderate car missed); a frame of another data set
    with a false positive of its own, which KITTI's table must not see."""
    from mtlfw.metrics.detection import DetectionAP

    m = DetectionAP(["VEHICLE", "PEDESTRIAN"])
    gt = torch.tensor([[10.0, 0.0, 0.8, 4.0, 1.8, 1.6, 0.0], [20.0, 5.0, 0.8, 4.0, 1.8, 1.6, 0.0],
                       [30.0, -5.0, 0.8, 4.0, 1.8, 1.6, 0.0]])
    det = torch.stack([gt[0], gt[2], torch.tensor([50.0, 10.0, 0.8, 4.0, 1.8, 1.6, 0.0])])
    m.update([det], [torch.tensor([0.9, 0.8, 0.7])], [torch.zeros(3, dtype=torch.long)], [gt], [torch.zeros(3, dtype=torch.long)],
             [torch.tensor([0.0, 1.0, 2.0])])
    other = torch.tensor([[15.0, 3.0, 0.8, 4.0, 1.8, 1.6, 0.0]])
    m.update([other], [torch.tensor([0.95])], [torch.zeros(1, dtype=torch.long)], [torch.zeros(0, 7)],
             [torch.zeros(0, dtype=torch.long)])
    out = {k: float(v) for k, v in m.compute().items()}
    # easy: one car counts; the hard car's detection is neither true nor false; 0.9 TP then 0.7 FP -> AP 1
    assert out["kitti_ap_3d/VEHICLE/easy"] == pytest.approx(1.0)
    # moderate: two cars, one found before the false positive: precision 1 up to recall 1/2 -> 20 of 40 levels
    assert out["kitti_ap_3d/VEHICLE/moderate"] == pytest.approx(0.5)
    # hard: three cars, two found first: precision 1 up to recall 2/3 -> 26 of 40 levels
    assert out["kitti_ap_bev/VEHICLE/hard"] == pytest.approx(26 / 40)
    assert [out[f"kitti_num_gt/VEHICLE/{lv}"] for lv in ("easy", "moderate", "hard")] == [1, 2, 3]
    assert math.isnan(out["kitti_ap_3d/PEDESTRIAN/easy"])
    # the range-binned AP sees both frames: the other frame's false positive ranks first
    assert out["ap_3d/VEHICLE/0-30m"] < 1.0
