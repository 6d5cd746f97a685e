"""The inference API: a checkpoint's network on raw scans gives what the evaluation path gives on
the cropped frame, aligned with the input points; bad input gets a clear answer; scan files of
every supported kind read back to the same points; the predict command reads a folder of scans."""

import json
import subprocess
import sys

import numpy as np
import pytest
import torch
from conftest import REPO, app_env, run_app
from hydra import compose, initialize_config_module

#: a small grid whose BEV map suits every head (UNet3D's BEV branch, the 2D backbone's strides)
GRID = ["data.voxel_size=[0.2,0.2,0.2]", "data.beams=32", "data.train_frames=1", "data.val_frames=2",
        "logger.name=none"]


@pytest.fixture(scope="module")
def all_tasks(tmp_path_factory, cache_dir):
    """(checkpoint path, data module) of an untrained +task=all network, written as the train
    command writes its checkpoints (hyper_parameters, state_dict, format)."""
    from mtlfw.apps.train import build_module
    from mtlfw.checkpoint import CHECKPOINT_FORMAT
    from mtlfw.registry.builtins import register_builtin

    register_builtin()
    with initialize_config_module("mtlfw.conf", version_base="1.3"):
        cfg = compose("train", overrides=["+task=all", *GRID, f"data.cache_dir={cache_dir}"])
    torch.manual_seed(0)
    module, dm = build_module(cfg)
    path = tmp_path_factory.mktemp("predictor") / "all.ckpt"
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams),
                "mtlfw_format": CHECKPOINT_FORMAT}, path)
    return path, dm


def _reference(predictor, frame, precision):
    """Every head's decoded output on the evaluation path: the cropped frame collated as the
    validation loader collates it."""
    from mtlfw.apps.common import autocast
    from mtlfw.data.batch import collate_frames

    batch = collate_frames([frame], predictor.voxelizer)
    with torch.no_grad(), autocast(precision):
        return predictor.model.predict(batch)


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_predictor_matches_the_evaluation_path_on_a_raw_scan(all_tasks, precision):
    """A raw synthetic scan (all around the car, so most of it is outside the front range) with
    NaN rows mixed in: every per-point output equals the evaluation path's at the points the
    range crop keeps, in their input rows, and is NaN elsewhere; the boxes are the same."""
    from mtlfw import Predictor
    from mtlfw.data.frame import Frame

    path, dm = all_tasks
    predictor = Predictor.from_checkpoint(path, precision=precision)
    assert predictor.precision == precision and predictor.in_channels == 4
    raw0 = dm.val_set[0].points
    r = predictor.point_cloud_range
    keep0 = ((raw0[:, :3] >= r[:3]) & (raw0[:, :3] < r[3:])).all(1)
    assert 0 < keep0.sum() < len(raw0)
    np.testing.assert_array_equal(raw0[keep0], dm.dataset("val")[0].points)  # the evaluation's crop keeps these
    bad = np.flatnonzero(keep0)[[0, 3, 7, 11, 20]]  # points in range, made non-finite
    raw = raw0.copy()
    raw[bad[:4], 1] = np.nan
    raw[bad[4], 3] = np.inf
    res = predictor(raw)
    keep = keep0 & ~np.isin(np.arange(len(raw)), bad)
    np.testing.assert_array_equal(res.in_range, keep)
    ref = _reference(predictor, Frame(points=raw0[keep]), precision)
    assert set(res.points) == {"fg", "ip", "da", "gc", "gh"} and set(res.detections) == {"od"}
    for task in res.points:
        got, want = res.points[task], ref[task].numpy()
        np.testing.assert_array_equal(got[keep], want, err_msg=task)
        assert np.isnan(got[~keep]).all(), task
    assert np.isfinite(res.points["fg"][res.seen]).all() and (res.points["fg"][res.seen] <= 1).all()
    assert res.points["ip"].shape == (len(raw), 3)
    det = res.detections["od"]
    np.testing.assert_array_equal(det.boxes, ref["od"][0]["boxes"].numpy())
    np.testing.assert_array_equal(det.scores, ref["od"][0]["scores"].numpy())
    assert det.class_names == ("VEHICLE", "PEDESTRIAN") and len(det.names) == len(det) > 0
    assert res["od"] is det and res["fg"] is res.points["fg"]
    with pytest.raises(KeyError, match="no head 'sem'"):
        res["sem"]


def test_predictor_batches_streams_and_takes_frames_and_tensors(all_tasks):
    """A list is one batch whose results equal each scan's alone; ``stream`` yields the same; a
    Frame and a float64 tensor are taken as their points."""
    from mtlfw import Predictor

    path, dm = all_tasks
    predictor = Predictor.from_checkpoint(path, precision="fp32")
    frames = [dm.val_set[0], dm.val_set[1]]
    alone = [predictor(f.points) for f in frames]
    together = predictor([frames[0], torch.from_numpy(frames[1].points).double()])
    streamed = list(predictor.stream(iter(frames)))
    for a, b, c in zip(alone, together, streamed, strict=True):
        for task in a.points:
            np.testing.assert_allclose(b.points[task], a.points[task], atol=2e-5, equal_nan=True, err_msg=task)
            np.testing.assert_array_equal(c.points[task], a.points[task], err_msg=task)
        np.testing.assert_allclose(b.detections["od"].scores, a.detections["od"].scores, atol=2e-5)
    assert predictor([]) == []


def test_predictor_answers_empty_scans_and_refuses_bad_input(all_tasks):
    from mtlfw import Predictor

    path, _ = all_tasks
    predictor = Predictor.from_checkpoint(path, precision="fp32")
    behind = np.array([[-5.0, 0.0, 0.5, 0.1], [-9.0, 2.0, 0.1, 0.3]], np.float32)  # x < 0: behind the front range
    for scan, n in ((np.zeros((0, 4), np.float32), 0), (behind, 2), (np.full((3, 4), np.nan, np.float32), 3)):
        res = predictor(scan)
        assert res.num_points == n and not res.seen.any() and not res.in_range.any()
        assert len(res.detections["od"]) == 0 and res.detections["od"].boxes.shape == (0, 7)
        assert res.points["ip"].shape == (n, 3) and res.points["gh"].shape == (n,)
        assert all(np.isnan(v).all() for v in res.points.values())
    mixed = predictor([behind, np.zeros((0, 4), np.float32)])
    assert [r.num_points for r in mixed] == [2, 0]
    cases = [
        (np.zeros((10, 3), np.float32), ValueError, "has 3 values per point; this model reads 4 .x, y, z, intensity."),
        (np.zeros((10, 5), np.float32), ValueError, "has 5 values per point; this model reads 4"),
        (np.zeros(12, np.float32), ValueError, r"shape \(12,\); expected \(N, C\) with C = 4"),
        (np.array([["a"] * 4]), TypeError, "dtype <U1; expected a numeric"),
        ([[0.0, 0.0, 0.0, 0.0]], TypeError, r"scans\[0\] is a list; expected an \(N, C\) numpy array"),
        ("scan.bin", TypeError, "is a str"),
    ]
    for scan, err, msg in cases:
        with pytest.raises(err, match=msg):
            predictor(scan)
    with pytest.raises(ValueError, match="precision='fp16'; expected auto or one of fp32, bf16"):
        Predictor.from_checkpoint(path, precision="fp16")


def test_predictor_reads_checkpoints_as_data(tmp_path, all_tasks):
    """A crafted pickle is refused before anything of it runs; a file that is not an mtlfw
    checkpoint says what it lacks."""
    from mtlfw import Predictor
    from mtlfw.checkpoint import CheckpointError, UnsafeCheckpointError

    marker = tmp_path / "ran"

    class Payload:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    bad = tmp_path / "bad.ckpt"
    torch.save({"state_dict": {}, "hyper_parameters": {"x": Payload()}}, bad)
    with pytest.raises(UnsafeCheckpointError, match="refused"):
        Predictor.from_checkpoint(bad)
    assert not marker.exists()
    bare = tmp_path / "bare.ckpt"
    torch.save({"state_dict": {}}, bare)
    with pytest.raises(CheckpointError, match="not an mtlfw checkpoint"):
        Predictor.from_checkpoint(bare)
    ck = torch.load(all_tasks[0], weights_only=True)
    ck["state_dict"] = {k: v for k, v in ck["state_dict"].items() if "od" not in k}
    torn = tmp_path / "torn.ckpt"
    torch.save(ck, torn)
    with pytest.raises(ValueError, match="weights do not fit the model"):
        Predictor.from_checkpoint(torn)


def test_predictor_starts_without_lightning(all_tasks):
    """``from mtlfw import Predictor`` and a prediction import neither Lightning nor the data
    modules: an inference process starts in the time torch and the heads take."""
    code = ("import sys, numpy as np\nfrom mtlfw import Predictor\n"
            f"p = Predictor.from_checkpoint({str(all_tasks[0])!r}, precision='fp32')\n"
            "r = p(np.random.default_rng(0).uniform([0, -20, -1, 0], [40, 20, 2, 1], (2000, 4)).astype(np.float32))\n"
            "assert r.seen.sum() > 100, r.seen.sum()\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] == 'lightning' or m == 'mtlfw.data.datamodule'))\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=app_env(), capture_output=True, text=True,
                         timeout=300, check=False)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.strip() == "[]", out.stdout


def _write_scans(folder, pts):
    """The same points as every scan kind: KITTI .bin, .npy, Argoverse 2 .feather (0-255
    intensity), PCD ascii and binary_compressed (intensity field named ``intensity``)."""
    import pyarrow as pa
    from pyarrow import feather
    from pypcd4 import Encoding, PointCloud

    folder.mkdir(parents=True, exist_ok=True)
    pts.astype(np.float32).tofile(folder / "a_kitti.bin")
    np.save(folder / "b_array.npy", pts.astype(np.float64))
    feather.write_feather(pa.table({"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2],
                                    "intensity": np.round(pts[:, 3] * 255).astype(np.uint8)}), folder / "c_av2.feather")
    PointCloud.from_xyzi_points(pts).save(folder / "d_ascii.pcd", encoding=Encoding.ASCII)
    PointCloud.from_xyzi_points(pts).save(folder / "e_packed.pcd", encoding=Encoding.BINARY_COMPRESSED)


def test_scan_files_of_every_kind_read_back_the_same_points(tmp_path):
    from mtlfw.data.scans import ScanFormat, list_scans, read_scan, scan_name

    rng = np.random.default_rng(1)
    pts = np.concatenate([rng.uniform(-30, 30, (500, 3)), np.round(rng.uniform(0, 1, (500, 1)) * 255) / 255], 1)
    pts = pts.astype(np.float32)
    _write_scans(tmp_path / "scans", pts)
    (tmp_path / "scans" / "notes.txt").write_text("not a scan")
    files = list_scans(tmp_path / "scans")
    assert [f.name for f in files] == ["a_kitti.bin", "b_array.npy", "c_av2.feather", "d_ascii.pcd", "e_packed.pcd"]
    for f in files:
        got = read_scan(f)
        assert got.shape == (500, 4) and got.dtype == np.float32, f
        np.testing.assert_allclose(got, pts, atol=1e-5 if f.suffix != ".pcd" else 1e-4, err_msg=f.name)
    up = read_scan(files[0], ScanFormat(z_offset=1.73, intensity_scale=0.5))
    np.testing.assert_allclose(up[:, 2], pts[:, 2] + 1.73, atol=1e-5)
    np.testing.assert_allclose(up[:, 3], pts[:, 3] * 0.5, atol=1e-6)
    assert read_scan(files[1], features=3).shape == (500, 3) and scan_name(tmp_path / "0001.pcd.bin") == "0001"
    # nuScenes .pcd.bin: five values a point, intensity 0-255
    nus = np.concatenate([pts[:, :3], pts[:, 3:] * 255, np.zeros((500, 1), np.float32)], 1)
    nus.tofile(tmp_path / "n.pcd.bin")
    np.testing.assert_allclose(read_scan(tmp_path / "n.pcd.bin"), pts, atol=1e-5)


def test_scan_files_that_cannot_give_points_say_why(tmp_path):
    from pypcd4 import PointCloud

    from mtlfw.data.scans import list_scans, read_scan

    np.zeros(10, np.float32).tofile(tmp_path / "odd.bin")
    with pytest.raises(ValueError, match="odd.bin: 40 bytes is not a whole number of points of 4 float32"):
        read_scan(tmp_path / "odd.bin")
    np.save(tmp_path / "obj.npy", np.array([{"x": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(ValueError, match="obj.npy: not a plain numeric .npy array"):
        read_scan(tmp_path / "obj.npy")
    np.save(tmp_path / "flat.npy", np.zeros(12, np.float32))
    with pytest.raises(ValueError, match=r"flat.npy: holds a float32 array of shape \(12,\)"):
        read_scan(tmp_path / "flat.npy")
    PointCloud.from_xyz_points(np.zeros((4, 3), np.float32)).save(tmp_path / "xyz.pcd")
    with pytest.raises(ValueError, match=r"xyz.pcd: PCD fields \['x', 'y', 'z'\] have no intensity"):
        read_scan(tmp_path / "xyz.pcd")
    assert read_scan(tmp_path / "xyz.pcd", features=3).shape == (4, 3)
    (tmp_path / "junk.pcd").write_text("VERSION nonsense\n")
    with pytest.raises(ValueError, match="junk.pcd: not a readable PCD file"):
        read_scan(tmp_path / "junk.pcd")
    with pytest.raises(ValueError, match="reads 5 values per point, but a .bin scan gives x, y, z, intensity"):
        read_scan(tmp_path / "odd.bin", features=5)
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="holds no scan file"):
        list_scans(tmp_path / "empty")
    with pytest.raises(FileNotFoundError, match="not found"):
        list_scans(tmp_path / "nowhere")


@pytest.mark.slow
def test_predict_command_on_a_folder_of_scans(tmp_path, tiny_run):
    """``python -m mtlfw.predict input=<dir>`` on a trained checkpoint: one .npz/.json/.png per
    scan, named after it; the points in range with their rows in the file, and per-point outputs
    equal to the Predictor's on the same file."""
    from mtlfw import Predictor
    from mtlfw.data.scans import read_scan

    rng = np.random.default_rng(2)
    pts = np.concatenate([rng.uniform([-20, -30, -1, 0], [60, 30, 3, 1], (3000, 4))]).astype(np.float32)
    _write_scans(tmp_path / "scans", pts)
    out = tmp_path / "pred"
    ckpt = tiny_run / "checkpoints" / "last.ckpt"
    res = run_app([f"ckpt={ckpt}", f"input={tmp_path / 'scans'}", f"out_dir={out}", "precision=fp32", "max_frames=null",
                   "viewer=rerun"], module="mtlfw.predict")
    assert "wrote predictions for 5 scans" in res.stdout
    from mtlfw.viewer import read_recording

    rrd = read_recording(out / "predictions.rrd")  # a frame per scan, in file order, a layer per head
    assert sorted(rrd) == list(range(5))
    predictor = Predictor.from_checkpoint(ckpt, precision="fp32")
    for stem, file in (("a_kitti", "a_kitti.bin"), ("e_packed", "e_packed.pcd")):
        arrays = np.load(out / f"{stem}.npz")
        record = json.loads((out / f"{stem}.json").read_text())
        assert (out / f"{stem}.png").stat().st_size > 1000
        mine = predictor(read_scan(tmp_path / "scans" / file))
        idx = arrays["input_index"]
        np.testing.assert_array_equal(idx, np.flatnonzero(mine.in_range))
        assert record["points"] == 3000 and record["points_in_range"] == len(idx) > 500
        np.testing.assert_allclose(arrays["points"], pts[idx], atol=1e-4)
        np.testing.assert_array_equal(arrays["pred_fg"], mine.points["fg"][idx])
        np.testing.assert_array_equal(arrays["pred_gh"], mine.points["gh"][idx])
        logged = rrd[0 if stem == "a_kitti" else 4]
        assert {e.rsplit("/", 1)[1] for e in logged} >= {"intensity", "fg_predicted_p_0_5", "gh_predicted_ground_height_m"}
        assert set(logged.values()) == {len(idx)}
    bad = run_app([f"ckpt={ckpt}", f"input={tmp_path / 'nowhere'}", f"out_dir={out}"], module="mtlfw.predict", ok=False)
    assert bad.returncode != 0 and "nowhere not found" in bad.stderr


def test_show_logs_frames_to_a_rerun_recording_that_reads_back(tmp_path, cache_dir):
    """``show viewer=rerun count=2``: per frame, a layer per label and the intensity with every
    point of the frame, the ground-truth boxes, as Rerun's own reader finds them in the .rrd."""
    from mtlfw.apps.common import build_datamodule, startup
    from mtlfw.apps.show import show
    from mtlfw.viewer import read_recording

    startup()
    with initialize_config_module("mtlfw.conf", version_base="1.3"):
        cfg = compose("show", overrides=["viewer=rerun", "count=2", "split=val", f"out={tmp_path / 'world.png'}",
                                         "data.val_frames=2", "data.beams=32", f"data.cache_dir={cache_dir}"])
        dm = build_datamodule(cfg)
    show(cfg)
    got = read_recording(tmp_path / "world.rrd")
    assert sorted(got) == [0, 1]
    for i in (0, 1):
        frame = dm.val_set[i]
        layers = {e.rsplit("/", 1)[1]: n for e, n in got[i].items() if "/points/" in e}
        assert set(layers) == {"intensity", *(f"{k}_label" for k in frame.labels)}, layers
        assert set(layers.values()) == {frame.num_points}
        assert got[i]["/world/ego/boxes/ground_truth"] == len(frame.boxes) > 0


def test_grid_ops_build_the_same_kernel_maps_as_mtlfw_ops():
    """The exporters' dense-grid maps (standard ops only) equal the maps of mtlfw.ops, entry
    for entry: submanifold tables, a strided map's output sites (in key order) and both tables."""
    from mtlfw.ops import grid_ops
    from mtlfw.ops.kernel_map import build_conv_map, build_subm_map

    g = torch.Generator().manual_seed(3)
    shape = (9, 21, 17)
    cells = torch.randperm(9 * 21 * 17, generator=g)[:600]
    idx = torch.stack([torch.zeros_like(cells), cells // (21 * 17), cells // 17 % 21, cells % 17], 1).int()
    idx = idx[torch.argsort((idx[:, 1] * 21 + idx[:, 2]) * 17 + idx[:, 3])]
    mine, ref = grid_ops.subm_map(idx, shape, 1, (3, 3, 3)), build_subm_map(idx, shape, (3, 3, 3))
    assert torch.equal(mine.table, ref.table)
    for k, s, p in (((3, 3, 3), (2, 2, 2), (1, 1, 1)), ((3, 1, 1), (2, 1, 1), (0, 0, 0)), ((3, 3, 3), (2, 2, 2), (0, 1, 1))):
        mine, ref = grid_ops.conv_map(idx, shape, 1, k, s, p), build_conv_map(idx, shape, k, s, p)
        assert torch.equal(mine.out_indices.long(), ref.out_indices.long()), k
        assert torch.equal(mine.table, ref.table) and torch.equal(mine.table_t, ref.table_t), k


def test_the_traced_paths_of_the_dense_ops_give_the_same_numbers():
    """``lowest_in_neighbourhood`` on a fixed extent and ``sample_bev`` under a trace (the paths
    an export takes) equal their eager paths."""
    from mtlfw import ops

    g = torch.Generator().manual_seed(4)
    xyz = torch.rand(3000, 3, generator=g) * torch.tensor([70.0, 80.0, 4.0]) + torch.tensor([0.0, -40.0, -1.0])
    eager = ops.lowest_in_neighbourhood(xyz, torch.zeros(3000, dtype=torch.long), 1.6, (1, 3, 5))
    fixed = ops.lowest_in_neighbourhood(xyz, torch.zeros(3000, dtype=torch.long), 1.6, (1, 3, 5), (0.0, -40.0, 70.4, 40.0))
    assert torch.equal(eager, fixed)
    bev = torch.randn(1, 8, 20, 24, generator=g)
    idx = torch.stack([torch.zeros(500, dtype=torch.long), torch.randint(0, 5, (500,), generator=g),
                       torch.randint(0, 160, (500,), generator=g), torch.randint(0, 192, (500,), generator=g)], 1)
    traced = torch.jit.trace(lambda b, i: ops.sample_bev(b, i, 8.0), (bev, idx), check_trace=False)
    torch.testing.assert_close(traced(bev, idx), ops.sample_bev(bev, idx, 8.0), atol=1e-6, rtol=1e-6)


def test_the_bev_map_exports_whole_to_onnx_and_runs_alike_on_both_runtimes(tmp_path):
    """``height_compression`` (several height slices) as its own ONNX graph: onnxruntime and
    OpenVINO give the eager map exactly, on sites of another count than the trace's (an in-place
    write through a permuted view, the eager path, is lost by the TorchScript exporter)."""
    import warnings

    import onnxruntime as ort

    from mtlfw import ops
    from mtlfw.ops import grid_ops

    class BEV(torch.nn.Module):
        def forward(self, features, indices):
            return ops.height_compression(grid_ops.SparseConvTensor(features, indices, (4, 16, 16), 1))

    def sites(n, seed):
        g = torch.Generator().manual_seed(seed)
        zyx = torch.unique(torch.stack([torch.randint(0, s, (n,), generator=g) for s in (4, 16, 16)], 1), dim=0)
        idx = torch.cat([torch.zeros(zyx.shape[0], 1, dtype=torch.long), zyx], 1)
        return torch.randn(idx.shape[0], 3, generator=g), idx

    path = tmp_path / "bev.onnx"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(BEV(), sites(300, 0), str(path), input_names=["features", "indices"],
                          dynamic_axes={"features": {0: "n"}, "indices": {0: "n"}}, opset_version=18, dynamo=False)
    features, indices = sites(200, 1)
    want = BEV()(features, indices).numpy()
    feed = {"features": features.numpy(), "indices": indices.numpy()}
    np.testing.assert_array_equal(ort.InferenceSession(str(path)).run(None, feed)[0], want)
    pytest.importorskip("openvino")
    from mtlfw.inference.export import openvino_session

    np.testing.assert_array_equal(openvino_session(path)(**feed)[0], want)


def test_onnx_export_runs_on_onnxruntime_as_pytorch(all_tasks, tmp_path):
    """The whole network (UNet3D, five point heads, the centre head) as one ONNX graph, kernel
    maps inside: onnxruntime on two raw scans of other sizes than the trace's gives every head
    output within 1e-5 of PyTorch; the metadata names what the steps around the graph need."""
    import onnx

    from mtlfw import Predictor
    from mtlfw.apps.export import example_scans
    from mtlfw.inference.export import check_onnx, export_onnx, voxel_inputs

    path, dm = all_tasks
    predictor = Predictor.from_checkpoint(path, precision="fp32")
    scans = [dm.val_set[0].points, dm.val_set[1].points]
    assert len({voxel_inputs(predictor, s)[0].shape[0] for s in [*scans, example_scans(predictor)[0]]}) == 3
    names = export_onnx(predictor, tmp_path / "all.onnx", example_scans(predictor)[0])
    assert names == ["fg", "ip", "da", "gc", "gh", "od/heatmap", "od/reg", "od/shared"]
    diffs = check_onnx(predictor, tmp_path / "all.onnx", scans)
    assert set(diffs) == set(names) and max(diffs.values()) < 1e-5, diffs
    # the same file on a second runtime, OpenVINO's (it reads no graph that onnxruntime merely tolerates)
    pytest.importorskip("openvino")
    from mtlfw.inference.export import check_openvino

    diffs = check_openvino(predictor, tmp_path / "all.onnx", scans)
    assert set(diffs) == set(names) and max(diffs.values()) < 1e-4, diffs
    meta = json.loads({p.key: p.value for p in onnx.load(str(tmp_path / "all.onnx")).metadata_props}["mtlfw"])
    assert meta["voxel_size"] == [0.2, 0.2, 0.2] and meta["classes"] == {"od": ["VEHICLE", "PEDESTRIAN"]}
    assert meta["spatial_shape"] == list(predictor.voxelizer.spatial_shape) and meta["outputs"] == names


@pytest.mark.slow
def test_export_command_writes_a_checked_onnx_file(tmp_path, tiny_run):
    out = tmp_path / "tiny.onnx"
    res = run_app([f"ckpt={tiny_run / 'checkpoints' / 'last.ckpt'}", f"out={out}"], module="mtlfw.export")
    assert out.stat().st_size > 100_000 and "outputs fg, gh" in res.stdout
    assert "onnxruntime against PyTorch, largest difference per output" in res.stdout
    bad = run_app([f"ckpt={tiny_run / 'checkpoints' / 'last.ckpt'}", "format=tflite"], module="mtlfw.export", ok=False)
    assert "format='tflite': expected one of onnx" in bad.stderr


def test_torch_export_program_equals_the_eager_network_bit_for_bit(all_tasks, tmp_path):
    """The whole network as a torch.export program on the native kernels (custom operators),
    the number of voxels dynamic: on two scans of other sizes than the trace's every head output
    equals PyTorch's exactly, and a fresh process that loads the .pt2 (importing only
    mtlfw.ops) gets the same numbers."""
    from mtlfw import Predictor
    from mtlfw.apps.export import example_scans
    from mtlfw.inference.export import check_program, export_program, load_program, voxel_inputs

    path, dm = all_tasks
    predictor = Predictor.from_checkpoint(path, precision="fp32")
    scans = [dm.val_set[0].points, dm.val_set[1].points]
    out = tmp_path / "all.pt2"
    names = export_program(predictor, out, example_scans(predictor)[0])
    assert names == ["fg", "ip", "da", "gc", "gh", "od/heatmap", "od/reg", "od/shared"]
    diffs = check_program(predictor, out, scans)
    assert set(diffs) == set(names) and max(diffs.values()) == 0.0, diffs
    program, meta = load_program(out)
    assert meta["outputs"] == names and meta["voxel_size"] == [0.2, 0.2, 0.2]
    ops = {str(n.target) for n in program.graph.nodes if n.op == "call_function"}
    assert {"mtlfw.subm_map.default", "mtlfw.conv_map.default", "mtlfw.gather_gemm.default"} <= ops, ops
    feats, idx = voxel_inputs(predictor, scans[1])
    torch.save({"features": feats, "indices": idx}, tmp_path / "inputs.pt")
    code = ("import sys, torch, mtlfw.ops\n"
            f"p = torch.export.load({str(out)!r})\n"
            f"x = torch.load({str(tmp_path / 'inputs.pt')!r})\n"
            "o = p.module()(x['features'], x['indices'])\n"
            "assert 'lightning' not in sys.modules and 'mtlfw.model' not in sys.modules\n"
            f"torch.save([t.detach() for t in o], {str(tmp_path / 'outputs.pt')!r})\n")
    res = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=app_env(), capture_output=True, text=True,
                         timeout=300, check=False)
    assert res.returncode == 0, res.stderr[-3000:]
    with torch.no_grad():
        ref = predictor.model(predictor.batch([predictor.crop(scans[1])]))
    for name, got in zip(names, torch.load(tmp_path / "outputs.pt"), strict=True):
        task, _, key = name.partition("/")
        assert torch.equal(got, ref[task][key] if key else ref[task]), name


def test_the_network_compiles_as_one_graph_with_the_eager_outputs(all_tasks):
    """torch.compile sees the sparse convolutions, kernel maps and plans as operators: the whole
    +task=all network (backbone and six heads) traces as one graph with no break, and a Predictor
    running it compiled (aot_eager: the traced graph, no code generation) gives the eager
    Predictor's outputs exactly, on two scans of different sizes with no recompilation."""
    import torch._dynamo as dynamo
    from torch._dynamo.utils import counters

    from mtlfw import Predictor

    path, dm = all_tasks
    eager = Predictor.from_checkpoint(path, precision="fp32")
    compiled = Predictor.from_checkpoint(path, precision="fp32", compile="aot_eager")
    dynamo.reset()
    counters.clear()
    with dynamo.config.patch(error_on_recompile=True):
        for frame in (dm.val_set[0], dm.val_set[1]):
            a, b = eager(frame.points), compiled(frame.points)
            for task in a.points:
                np.testing.assert_array_equal(a.points[task], b.points[task])
            for task in a.detections:
                np.testing.assert_array_equal(a.detections[task].boxes, b.detections[task].boxes)
                np.testing.assert_array_equal(a.detections[task].scores, b.detections[task].scores)
    assert counters["stats"]["unique_graphs"] == 1 and not counters["graph_break"], dict(counters["graph_break"])
