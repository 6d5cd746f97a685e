"""Anchors, target assignment and box coding on hand-made boxes."""

import math

import pytest
import torch

from mtlfw.heads.anchors import (
    AnchorSpec,
    apply_direction,
    assign_targets,
    class_of_anchor,
    decode_boxes,
    direction_target,
    encode_boxes,
    make_anchors,
)

SPECS = [AnchorSpec((4.0, 2.0, 1.6), 0.8), AnchorSpec((0.8, 0.6, 1.7), 0.85)]
PCR = (0.0, -8.0, -1.5, 16.0, 8.0, 4.0)


def test_anchor_grid_layout():
    a = make_anchors(SPECS, (4, 8), PCR)
    assert a.shape == (4, 8, 4, 7)
    assert a[0, 0, 0, :2].tolist() == [0.0, -8.0]  # 2 m cells in x and 4 m in y, anchored at the cell origin
    assert a[3, 7, 0, :2].tolist() == [14.0, 4.0]
    assert a[0, 0, :, 6].tolist() == pytest.approx([0.0, math.pi / 2, 0.0, math.pi / 2])
    assert class_of_anchor(SPECS).tolist() == [0, 0, 1, 1]


def test_box_coding_round_trips_exactly():
    g = torch.Generator().manual_seed(0)
    anchors = make_anchors(SPECS, (4, 8), PCR).reshape(-1, 7).double()
    boxes = anchors.clone()
    boxes[:, :3] += torch.randn(anchors.shape[0], 3, generator=g, dtype=torch.float64)
    boxes[:, 3:6] *= torch.exp(0.3 * torch.randn(anchors.shape[0], 3, generator=g, dtype=torch.float64))
    boxes[:, 6] = (torch.rand(anchors.shape[0], generator=g, dtype=torch.float64) * 2 - 1) * math.pi
    back = decode_boxes(encode_boxes(boxes, anchors), anchors)
    assert torch.allclose(back, boxes, atol=1e-12)
    # the direction bin recovers the full heading from a yaw known only up to pi
    yaw = boxes[:, 6]
    flipped = yaw + math.pi * (torch.rand(yaw.shape, generator=g) < 0.5).double()
    rec = apply_direction(flipped, direction_target(yaw))
    assert torch.allclose(torch.remainder(rec - yaw + math.pi, 2 * math.pi) - math.pi, torch.zeros_like(yaw), atol=1e-9)


def test_assignment_on_hand_made_boxes():
    anchors = make_anchors(SPECS, (4, 8), PCR).reshape(-1, 7)
    acls = class_of_anchor(SPECS).repeat(4 * 8)
    # a car exactly on the yaw-0 vehicle anchor of cell (y=1, x=2) and a pedestrian between cells
    car = torch.tensor([[4.0, -4.0, 0.8, 4.0, 2.0, 1.6, 0.0]])
    ped = torch.tensor([[8.3, 0.2, 0.85, 0.8, 0.6, 1.7, 0.2]])
    t = assign_targets(anchors, acls, torch.cat([car, ped]), torch.tensor([0, 1]), {0: (0.6, 0.45), 1: (0.5, 0.35)})
    car_anchor = (1 * 8 + 2) * 4 + 0
    assert t.labels[car_anchor] == 1 and t.matched[car_anchor] == 0
    assert torch.allclose(t.box_codes[car_anchor], torch.zeros(7), atol=1e-6)  # identical box: zero residual
    # the pedestrian overlaps no anchor at IoU 0.5 but its best one is forced positive
    ped_pos = torch.nonzero(t.labels == 2).squeeze(1)
    assert ped_pos.numel() >= 1 and torch.all(t.matched[ped_pos] == 1)
    assert torch.allclose(decode_boxes(t.box_codes[ped_pos], anchors[ped_pos]), ped.expand(ped_pos.numel(), 7), atol=1e-5)
    # the car's 90-degree anchor (IoU 1/3 with it) is negative (< 0.45); far anchors are negative
    assert t.labels[car_anchor + 1] == 0
    assert (t.labels == 0).sum() > 100
    # no ground truth: everything negative
    empty = assign_targets(anchors, acls, torch.zeros(0, 7), torch.zeros(0, dtype=torch.long), {0: (0.6, 0.45)})
    assert torch.all(empty.labels == 0)


@pytest.mark.parametrize("iou_between", [True])
def test_assignment_ignores_the_band_between_thresholds(iou_between):
    anchors = torch.tensor([[0.0, 0.0, 0.0, 4.0, 2.0, 1.6, 0.0], [0.9, 0.0, 0.0, 4.0, 2.0, 1.6, 0.0],
                            [3.0, 0.0, 0.0, 4.0, 2.0, 1.6, 0.0]])
    box = torch.tensor([[0.0, 0.0, 0.0, 4.0, 2.0, 1.6, 0.0]])
    t = assign_targets(anchors, torch.zeros(3, dtype=torch.long), box, torch.tensor([0]), {0: (0.6, 0.45)})
    # IoU 1.0 -> positive; IoU 3.1/4.9 = 0.63 -> positive; IoU 1/7 = 0.14 -> negative
    assert t.labels.tolist() == [1, 1, 0]
    t2 = assign_targets(anchors, torch.zeros(3, dtype=torch.long), box, torch.tensor([0]), {0: (0.7, 0.45)})
    assert t2.labels.tolist() == [1, -1, 0]  # 0.63 falls between 0.45 and 0.7: ignored
