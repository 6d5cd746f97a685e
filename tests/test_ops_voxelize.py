import numpy as np
import pytest
import torch

from mtlfw.ops import Voxelizer, native

RANGE = (0.0, -2.0, -1.0, 4.0, 2.0, 1.0)


def _numpy_reference(points, voxel_size, pc_range):
    """Dictionary-based mean voxelization, independent of the implementation."""
    lo = np.array(pc_range[:3])
    hi = np.array(pc_range[3:])
    cells = {}
    for i, p in enumerate(points):
        if np.all(p[:3] >= lo) and np.all(p[:3] < hi):
            c = tuple(np.floor((p[:3] - lo) / voxel_size).astype(int))
            cells.setdefault(c, []).append(i)
    return cells


def test_mean_features_and_inverse_index_match_reference():
    g = torch.Generator().manual_seed(3)
    pts = torch.rand(3000, 4, generator=g) * torch.tensor([5.0, 5.0, 3.0, 1.0]) - torch.tensor([0.5, 2.5, 1.5, 0])
    vox = Voxelizer([0.5, 0.5, 0.25], RANGE)
    v = vox(pts)
    ref = _numpy_reference(pts.numpy().astype(np.float64), np.array([0.5, 0.5, 0.25]), RANGE)
    assert v.coords.shape[0] == len(ref)
    assert v.spatial_shape == (8, 8, 8)
    for row, (b, z, y, x) in enumerate(v.coords.tolist()):
        members = ref[(x, y, z)]
        assert b == 0
        assert v.num_points[row] == len(members)
        np.testing.assert_allclose(v.features[row].numpy(), pts[members].mean(0).numpy(), rtol=1e-5, atol=1e-6)
        assert torch.all(v.point2voxel[members] == row)
    inside = {i for m in ref.values() for i in m}
    outside = [i for i in range(len(pts)) if i not in inside]
    assert torch.all(v.point2voxel[outside] == -1)
    # coords are sorted by (batch, z, y, x)
    keys = ((v.coords[:, 1].long() * 8 + v.coords[:, 2]) * 8 + v.coords[:, 3])
    assert torch.all(keys[1:] > keys[:-1])


def test_batched_frames_are_independent():
    g = torch.Generator().manual_seed(4)
    a = torch.rand(500, 3, generator=g) * 3
    b = torch.rand(700, 3, generator=g) * 3
    vox = Voxelizer([0.5, 0.5, 0.5], (0, 0, 0, 3, 3, 3))
    va, vb, vab = vox(a), vox(b), vox([a, b])
    assert vab.batch_size == 2
    assert vab.coords.shape[0] == va.coords.shape[0] + vb.coords.shape[0]
    second = vab.coords[:, 0] == 1
    assert torch.equal(vab.coords[second, 1:], vb.coords[:, 1:])
    assert torch.allclose(vab.features[second], vb.features)
    assert torch.equal(vab.point2voxel[500:], vb.point2voxel + va.coords.shape[0])
    # the same with an explicit batch index and interleaved points
    perm = torch.randperm(1200, generator=g)
    pts = torch.cat([a, b])[perm]
    bidx = torch.cat([torch.zeros(500), torch.ones(700)]).long()[perm]
    vi = vox(pts, bidx)
    assert torch.equal(vi.coords, vab.coords)
    assert torch.allclose(vi.features, vab.features)


def test_caps_are_deterministic_and_documented_rule():
    # four points in cell A (first seen at index 1), two in B (index 0), one in C (index 5)
    pts = torch.tensor(
        [[1.2, 0.2, 0.2], [0.2, 0.2, 0.2], [0.3, 0.3, 0.3], [0.1, 0.1, 0.1], [0.4, 0.4, 0.4], [2.5, 0.5, 0.5], [1.4, 0.1, 0.1],
         [0.2, 0.1, 0.3]]
    )
    vox = Voxelizer([1.0, 1.0, 1.0], (0, 0, 0, 3, 3, 3), max_voxels=2, max_points_per_voxel=3)
    v = vox(pts)
    # the kept cells are those whose first point is earliest: B (x=1, index 0) and A (x=0, index 1)
    assert v.coords[:, 3].tolist() == [0, 1]
    assert v.num_points.tolist() == [3, 2]
    # A keeps its first three points in input order (1, 2, 3); 4 and 7 are dropped by the cap
    assert v.point2voxel.tolist() == [1, 0, 0, 0, -1, -1, 1, -1]
    assert torch.allclose(v.features[0], pts[[1, 2, 3]].mean(0))
    assert torch.equal(vox(pts).point2voxel, v.point2voxel)


@pytest.mark.skipif(not native.available(), reason="native kernels unavailable")
@pytest.mark.parametrize("voxel_size,max_voxels,max_points", [((0.25, 0.25, 0.25), None, None), ((0.1, 0.1, 0.1), 700, 2),
                                                              ((0.5, 0.5, 2.0), 40, 5), ((0.05, 0.05, 0.05), None, 1)])
def test_native_voxelizer_equals_the_torch_path_bit_for_bit(voxel_size, max_voxels, max_points, monkeypatch):
    """Three frames interleaved, five channels, points on cell boundaries and on the range's
    edges, NaN, +-inf and far points: every output equal with torch.equal."""
    g = torch.Generator().manual_seed(7)
    pts = torch.rand(6000, 5, generator=g) * torch.tensor([5.0, 5.0, 3.0, 1.0, 1.0]) - torch.tensor([0.5, 2.5, 1.5, 0, 0])
    pts[:300, :3] = torch.round(pts[:300, :3] / 0.25) * 0.25  # on cell boundaries
    pts[300:320, 0], pts[320:340, 0] = RANGE[0], RANGE[3]  # on the range's edges (min in, max out)
    pts[::97, 0], pts[::89, 1], pts[::83, 2], pts[::79, 0] = float("nan"), float("inf"), -float("inf"), 1e30
    bidx = torch.randint(0, 3, (pts.shape[0],), generator=g)
    vox = Voxelizer(voxel_size, RANGE, max_voxels=max_voxels, max_points_per_voxel=max_points)
    fast = vox(pts, bidx)
    monkeypatch.setattr(native, "usable", lambda *t: False)
    ref = vox(pts, bidx)
    for a, b in [(fast.features, ref.features), (fast.coords, ref.coords), (fast.num_points, ref.num_points),
                 (fast.point2voxel, ref.point2voxel)]:
        assert a.dtype == b.dtype and torch.equal(a, b)
    assert ref.coords.shape[0] > 10 and (ref.point2voxel == -1).any()


def test_bad_input_errors():
    with pytest.raises(ValueError, match="max_voxels must be a positive count"):
        Voxelizer([0.1] * 3, RANGE, max_voxels=0)
    with pytest.raises(ValueError, match="voxel_size"):
        Voxelizer([0.1, 0.1], RANGE)
    with pytest.raises(ValueError, match="point_cloud_range"):
        Voxelizer([0.1] * 3, (0, 0, 0, -1, 1, 1))
    vox = Voxelizer([0.1] * 3, RANGE)
    with pytest.raises(ValueError, match=r"points must be a float \(N, 3\+F\)"):
        vox(torch.zeros(5, 2))
    with pytest.raises(ValueError, match="points must be a float"):
        vox(torch.zeros(5, 3, dtype=torch.int64))
    with pytest.raises(ValueError, match="batch_idx must be >= 0, got a minimum of -1"):
        vox(torch.zeros(3, 3), torch.tensor([0, -1, 0]))


def test_empty_and_all_outside():
    vox = Voxelizer([0.5] * 3, RANGE)
    v = vox(torch.zeros(0, 4))
    assert v.coords.shape == (0, 4) and v.features.shape == (0, 4)
    v = vox(torch.full((3, 3), 100.0))
    assert v.coords.shape[0] == 0 and torch.all(v.point2voxel == -1)


def test_front_view_grid_matches_paper_setting():
    vox = Voxelizer([0.1, 0.1, 0.1], (0, -40, -1.5, 70.4, 40, 4.0))
    assert vox.spatial_shape == (55, 800, 704)
