"""Nothing lost, nothing silently wrong: each case reproduced the way it fails (a killed
process, a corrupt file, a full disk, two processes at once, a bad config)."""

import csv
import json
import logging
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import REPO, app_env
from conftest import run_app as _run
from torch.utils._python_dispatch import TorchDispatchMode

SMALL = ["data.train_frames=6", "data.val_frames=2", "data.beams=32", "data.voxel_size=[0.4,0.4,0.4]",
         "trainer.enable_progress_bar=false"]


def _state(path: Path) -> dict:
    return torch.load(path, map_location="cpu", weights_only=True)


def _csv_rows(run: Path) -> list[dict]:
    files = sorted((run / "logs").glob("version_*/metrics.csv"))
    assert len(files) == 1, files  # one log, continued in place
    with files[0].open(newline="") as f:
        return list(csv.DictReader(f))


def _losses(rows):
    return {int(r["step"]): r["train/loss"] for r in rows if r.get("train/loss")}


def _kill_when(proc: subprocess.Popen, ckpt: Path, epoch: int, timeout: float = 300) -> None:
    """SIGKILL ``proc`` (its whole process group) once ``ckpt`` holds ``epoch``, a moment into the next one."""
    t0 = time.time()
    while time.time() - t0 < timeout:
        assert proc.poll() is None, "the run ended before it could be killed: make it longer"
        if ckpt.exists():
            try:
                if _state(ckpt)["epoch"] >= epoch:
                    break
            except (OSError, RuntimeError, EOFError):  # mid-rename on the other process's side: look again
                pass
        time.sleep(0.05)
    time.sleep(0.3)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()


def _uninterrupted_and_resumed(tmp_path: Path, args: list[str], epoch: int, timeout: float = 600) -> tuple[Path, Path]:
    """The run of ``args`` twice: once through (``full``), once SIGKILLed a moment after its
    checkpoint holds ``epoch`` and resumed with ``resume=last`` (``cut``)."""
    full = tmp_path / "full"
    _run([*args, f"hydra.run.dir={full}"], timeout=timeout)
    cut = tmp_path / "cut"
    proc = subprocess.Popen([sys.executable, "-m", "mtlfw.train", *args, f"hydra.run.dir={cut}"], cwd=REPO, env=app_env(),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    _kill_when(proc, cut / "checkpoints" / "last.ckpt", epoch=epoch)
    assert not (cut / "metrics.json").exists()  # killed before it finished
    _run([*args, f"hydra.run.dir={cut}", "resume=last"], timeout=timeout)
    return full, cut


@pytest.mark.slow
def test_resume_after_sigkill_ends_bitwise_equal_to_the_uninterrupted_run(tmp_path, cache_dir):
    # with ground-truth sampling, as the default config trains: its draws must resume where they were too
    args = ["+task=[fg,ip,gh]", *SMALL, "trainer.max_epochs=5", f"data.cache_dir={cache_dir}",
            "data.gt_sampling={sample: {VEHICLE: 15, PEDESTRIAN: 10}}"]
    full, cut = _uninterrupted_and_resumed(tmp_path, args, epoch=2)  # killed in the fourth epoch
    a, b = _state(full / "checkpoints" / "last.ckpt"), _state(cut / "checkpoints" / "last.ckpt")
    assert a["epoch"] == b["epoch"] == 4
    for k, v in a["state_dict"].items():
        assert torch.equal(v, b["state_dict"][k]), k
    ma = json.loads((full / "metrics.json").read_text())["metrics"]
    mb = json.loads((cut / "metrics.json").read_text())["metrics"]
    assert ma == mb
    # the CSV log continues in one file: every step once, with the uninterrupted run's losses
    la, lb = _losses(_csv_rows(full)), _losses(_csv_rows(cut))
    assert la == lb and sorted(la) == list(range(15))


@pytest.mark.slow
@pytest.mark.parametrize("balancer", ["gradnorm", "dwa"])
def test_a_balancer_with_state_resumes_bitwise_after_sigkill(tmp_path, cache_dir, balancer):
    """GradNorm (gradient-aggregating: learnt weights, Adam state, first losses) and DWA (epoch
    loss history) keep their state in the checkpoint: killed in the fourth epoch and resumed,
    the run ends with the uninterrupted run's network and balancer state, bit for bit."""
    args = ["+task=[fg,gh]", *SMALL, "trainer.max_epochs=4", f"data.cache_dir={cache_dir}", f"balancer={balancer}",
            "logger.name=none"]
    full, cut = _uninterrupted_and_resumed(tmp_path, args, epoch=2)
    a, b = _state(full / "checkpoints" / "last.ckpt"), _state(cut / "checkpoints" / "last.ckpt")
    assert a["epoch"] == b["epoch"] == 3
    for k, v in a["state_dict"].items():
        assert torch.equal(v, b["state_dict"][k]), k
    moved = a["state_dict"]["balancer.a" if balancer == "gradnorm" else "balancer.current"]
    assert not torch.equal(moved, torch.ones_like(moved))  # the weights did move from 1


@pytest.mark.slow
def test_ddp_run_killed_and_resumed_completes_equal_to_the_uninterrupted_one(tmp_path, cache_dir):
    args = ["+task=[fg,gh]", *SMALL, "trainer=ddp", "trainer.accelerator=cpu", "trainer.devices=2", "trainer.max_epochs=4",
            "data.train_frames=8", f"data.cache_dir={cache_dir}", "logger.name=none"]
    full, cut = _uninterrupted_and_resumed(tmp_path, args, epoch=1, timeout=900)
    a, b = _state(full / "checkpoints" / "last.ckpt"), _state(cut / "checkpoints" / "last.ckpt")
    assert a["epoch"] == b["epoch"] == 3
    for k, v in a["state_dict"].items():
        assert torch.equal(v, b["state_dict"][k]), k


@pytest.mark.slow
def test_a_failing_sweep_job_is_in_the_summary_and_the_others_count(tmp_path, cache_dir):
    sweep = tmp_path / "sweep"
    base = ["-m", "+task=[fg]", "experiment=quick", *SMALL, f"data.cache_dir={cache_dir}", "logger.name=none",
            f"hydra.sweep.dir={sweep}"]
    res = _run([*base, "data.voxel_size=[0.4,0.4,0.4],[0.4,0,0.4],[0.5,0.5,0.5]"], ok=False)
    assert res.returncode != 0 and "sweep: 1 of 3 jobs failed (1)" in res.stderr + res.stdout
    rows = json.loads((sweep / "summary.json").read_text())
    assert [r["status"] for r in rows] == ["ok", "failed", "ok"]
    assert "voxel/pillar size must be > 0 on every axis" in rows[1]["error"]
    assert all("val/score" in rows[i] for i in (0, 2))
    md = (sweep / "summary.md").read_text()
    assert "| 1 | failed |" in md and "2 of 3 jobs finished; 1 failed: 1" in md
    # the same folder again with one job: the summary lists exactly this sweep's job
    _run([*base, "data.voxel_size=[0.5,0.5,0.5]"])
    rows = json.loads((sweep / "summary.json").read_text())
    assert len(rows) == 1 and rows[0]["status"] == "ok"
    assert "data.voxel_size=[0.5,0.5,0.5]" in rows[0]["overrides"]
    # ... and its job folder holds this job's checkpoints only (the earlier job 0's were replaced)
    import torch

    ck = torch.load(sweep / "0" / "checkpoints" / "best.ckpt", map_location="cpu", weights_only=True)
    assert ck["hyper_parameters"]["data_spec"]["voxel_size"] == [0.5, 0.5, 0.5]
    assert sorted(p.name for p in (sweep / "0" / "checkpoints").iterdir()) == ["best.ckpt", "last.ckpt"]


@pytest.mark.parametrize("kind", ["fixed", "kendall"])
def test_negative_and_all_zero_loss_weights_are_errors_a_zero_weight_is_said_once(kind, caplog):
    from mtlfw.balancers import FixedWeights, KendallUncertainty

    cls = {"fixed": FixedWeights, "kendall": KendallUncertainty}[kind]
    with pytest.raises(ValueError, match=f"{kind} balancer: the weight of task 'fg' is -5.0; weights must be finite and >= 0"):
        cls(["fg", "gh"], {"fg": -5, "gh": 1})
    with pytest.raises(ValueError, match=r"every task's weight is 0 \(fg, gh\)"):
        cls(["fg", "gh"], {"fg": 0, "gh": 0})
    with pytest.raises(ValueError, match="weight of task 'gh' is nan"):
        cls(["fg", "gh"], {"fg": 1, "gh": float("nan")})
    with caplog.at_level(logging.WARNING, logger="mtlfw.balancers"):
        bal = cls(["fg", "gh"], {"fg": 0, "gh": 1})
    said = [r.getMessage() for r in caplog.records if "weight 0" in r.getMessage()]
    assert said == ["fg: weight 0, its head trains nothing (its metrics are still reported)"]
    fg = torch.tensor(3.0, requires_grad=True)
    bal.combine({"fg": fg, "gh": torch.tensor(1.0)}).backward()
    assert fg.grad.item() == 0.0


@pytest.mark.slow
def test_no_point_in_range_stops_with_an_error_and_writes_no_best_checkpoint(tmp_path, cache_dir):
    out = tmp_path / "run"
    res = _run(["+task=[fg]", "experiment=quick", *SMALL, f"data.cache_dir={cache_dir}", "logger.name=none",
                "data.point_cloud_range=[500.0,500.0,-1.5,570.4,580.0,4.0]", f"hydra.run.dir={out}"], ok=False)
    assert res.returncode != 0
    assert ("no frame of the synthetic data set (6 training / 2 validation / 4 test frames, point cloud range "
            "[500.0, 500.0, -1.5, 570.4, 580.0, 4.0]) has a point inside the point cloud range") in res.stderr
    assert not (out / "checkpoints" / "best.ckpt").exists()


def test_a_nan_objective_never_becomes_best(tmp_path):
    from mtlfw.lit import FiniteModelCheckpoint

    class _Trainer:
        current_epoch = 0

    cb = FiniteModelCheckpoint(dirpath=str(tmp_path), monitor="val/score", mode="max", filename="best")
    cb._save_topk_checkpoint(_Trainer(), {"val/score": torch.tensor(float("nan"))})
    assert cb.best_model_path == "" and not list(tmp_path.iterdir())


def test_corrupt_cached_frames_are_regenerated_and_stale_temporaries_removed(tmp_path):
    from mtlfw.data.synthetic.dataset import SyntheticDataset

    ds = SyntheticDataset(3, "val", seed=9, beams=32, cache_dir=tmp_path)
    fresh = [ds[i] for i in range(3)]
    files = sorted(ds.cache_dir.glob("*.frame"))
    files[0].write_bytes(files[0].read_bytes()[: files[0].stat().st_size // 2])  # torn
    files[1].write_bytes(b"")  # 0 bytes
    flipped = bytearray(files[2].read_bytes())
    flipped[-1000] ^= 0x10  # one bit of the data, the size unchanged
    files[2].write_bytes(bytes(flipped))
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True,
                          check=True).stdout.strip()
    stale = ds.cache_dir / f".{ds.frame_seed(2)}.{dead}.tmp.frame"
    stale.write_bytes(b"half a frame")
    again = SyntheticDataset(3, "val", seed=9, beams=32, cache_dir=tmp_path)
    from mtlfw.data.cache import load_frame

    with pytest.raises(ValueError, match="torn or corrupt"):
        load_frame(files[2])
    for a, b in zip(fresh, (again[0], again[1], again[2])):
        assert np.array_equal(a.points, b.points) and np.array_equal(a.labels["ip"], b.labels["ip"], equal_nan=True)
    assert not stale.exists()
    assert load_frame(files[0]).points.shape == fresh[0].points.shape  # rewritten whole


def test_anything_found_in_the_cache_folder_is_moved_aside_and_the_frame_made_again(tmp_path, caplog):
    """A folder, a dangling link or a pipe where a cache file should be (it crashed the cache's
    own recovery with IsADirectoryError): moved aside with a warning, the frame made again."""
    from mtlfw.data.cache import load_frame
    from mtlfw.data.synthetic.dataset import SyntheticDataset

    ds = SyntheticDataset(3, "val", seed=9, beams=32, cache_dir=tmp_path)
    ds.cache_dir.mkdir(parents=True, exist_ok=True)
    paths = [ds.cache_dir / f"{ds.frame_seed(i)}.frame" for i in range(3)]
    (paths[0] / "inside").mkdir(parents=True)
    paths[1].symlink_to(tmp_path / "nowhere")
    os.mkfifo(paths[2])
    with caplog.at_level(logging.WARNING, logger="mtlfw.cache"):
        frames = [ds[i] for i in range(3)]
    assert sum("was not a cache file" in r.getMessage() for r in caplog.records) == 3
    for p, f in zip(paths, frames):
        assert p.is_file() and np.array_equal(load_frame(p).points, f.points)
    assert len(list(ds.cache_dir.glob("*.invalid-*"))) == 3  # kept, out of the way


def _small_tmpfs(tmp_path: Path, mb: int = 16, options: str = "") -> Path:
    mnt = tmp_path / "small"
    mnt.mkdir()
    opts = f"size={mb}m" + (f",{options}" if options else "")
    if subprocess.run(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(mnt)], capture_output=True, check=False).returncode:
        pytest.skip("cannot mount a tmpfs here (needs root)")
    return mnt


def _fill(mnt: Path, leave_bytes: int) -> None:
    st = os.statvfs(mnt)
    free = st.f_bavail * st.f_frsize
    with open(mnt / "filler", "wb") as f:
        f.write(b"\0" * max(0, free - leave_bytes))


@pytest.mark.parametrize("kind", ["full", "read-only"])
def test_a_full_or_read_only_cache_runs_uncached_with_one_warning(tmp_path, caplog, kind):
    from mtlfw.data.synthetic.dataset import SyntheticDataset

    mnt = _small_tmpfs(tmp_path, options="ro" if kind == "read-only" else "")
    try:
        if kind == "full":
            _fill(mnt, 4096)
        ds = SyntheticDataset(3, "val", seed=9, beams=32, cache_dir=mnt)
        with caplog.at_level(logging.WARNING, logger="mtlfw.cache"):
            frames = [ds[i] for i in range(3)]
        said = [r.getMessage() for r in caplog.records if "cannot write the frame cache" in r.getMessage()]
        assert len(said) == 1, said
        ref = SyntheticDataset(3, "val", seed=9, beams=32, cache_dir=None)
        assert all(np.array_equal(f.points, ref[i].points) for i, f in enumerate(frames))
        assert not [p for p in mnt.rglob("*") if ".tmp" in p.name]
    finally:
        subprocess.run(["umount", str(mnt)], check=False)


@pytest.mark.slow
def test_predict_on_a_full_disk_stops_naming_the_folder_and_leaves_no_torn_file(tmp_path, tiny_run):
    """A real full tmpfs under predict's output folder: it stops with a message naming the
    folder; every file it left is whole (before, a torn .npz stayed behind)."""
    mnt = _small_tmpfs(tmp_path)
    try:
        out = mnt / "pred"
        out.mkdir()
        _fill(mnt, 400_000)  # about one frame's files
        res = _run([f"ckpt={tiny_run / 'checkpoints' / 'best.ckpt'}", f"out_dir={out}", "max_frames=4",
                    f"hydra.run.dir={tmp_path / 'p'}", "data.val_frames=4"], module="mtlfw.predict", ok=False)
        assert res.returncode != 0
        assert f"predict: no space left on the device of {out} while writing frame_0000" in res.stderr, res.stderr[-2000:]
        files = sorted(out.iterdir())
        assert not [p for p in files if ".tmp" in p.name]
        from PIL import Image

        for p in files:
            if p.suffix == ".npz":
                assert np.load(p)["points"].shape[1] == 4
            elif p.suffix == ".json":
                json.loads(p.read_text())
            else:
                Image.open(p).load()
    finally:
        subprocess.run(["umount", str(mnt)], check=False)


def test_two_processes_generating_the_same_frames_at_once_give_identical_valid_files(tmp_path):
    code = ("import sys; from mtlfw.data.synthetic.dataset import SyntheticDataset; "
            "ds = SyntheticDataset(4, 'train', seed=21, beams=32, cache_dir=sys.argv[1]); [ds[i] for i in range(4)]")
    procs = [subprocess.Popen([sys.executable, "-c", code, str(tmp_path)]) for _ in range(2)]
    assert [p.wait(timeout=300) for p in procs] == [0, 0]
    from mtlfw.data.synthetic import generate_frame
    from mtlfw.data.synthetic.dataset import SyntheticDataset, load_frame

    ds = SyntheticDataset(4, "train", seed=21, beams=32, cache_dir=tmp_path)
    files = sorted(ds.cache_dir.glob("*.frame"))
    assert len(files) == 4 and not list(ds.cache_dir.glob("*.tmp.frame"))
    ref = generate_frame(ds.frame_seed(0), beams=32)
    assert np.array_equal(load_frame(ds.cache_dir / f"{ds.frame_seed(0)}.frame").points, ref.points)


@pytest.mark.slow
def test_unreadable_checkpoints_are_named(tmp_path):
    from mtlfw.checkpoint import CheckpointError, read_checkpoint

    good = tmp_path / "good.ckpt"
    torch.save({"state_dict": {"w": torch.randn(1000)}, "epoch": 0}, good)
    (tmp_path / "empty.ckpt").write_bytes(b"")
    (tmp_path / "random.ckpt").write_bytes(np.random.default_rng(0).bytes(5000))
    (tmp_path / "torn.ckpt").write_bytes(good.read_bytes()[:2000])
    torch.save([1, 2, 3], tmp_path / "list.ckpt")
    assert read_checkpoint(good)["epoch"] == 0
    for name, msg in (("empty", "is empty"), ("random", "is not a readable checkpoint"),
                      ("torn", "is not a readable checkpoint"), ("list", "is not a Lightning checkpoint"),
                      ("missing", "not found")):
        with pytest.raises(CheckpointError, match=str(tmp_path / f"{name}.ckpt") + ".*" + msg):
            read_checkpoint(tmp_path / f"{name}.ckpt")
    res = _run([f"ckpt={tmp_path / 'random.ckpt'}"], module="mtlfw.evaluate", ok=False)
    assert res.returncode != 0 and f"evaluate: {tmp_path / 'random.ckpt'} is not a readable checkpoint" in res.stderr


def test_a_failed_checkpoint_write_leaves_the_previous_file_intact(tmp_path, monkeypatch):
    from mtlfw.lit import SafeCheckpointIO

    io = SafeCheckpointIO()
    path = tmp_path / "last.ckpt"
    io.save_checkpoint({"state_dict": {"w": torch.ones(10)}, "epoch": 1}, path)

    real_save = torch.save

    def full_disk(obj, f, *a, **k):  # writes part of the file, then the disk is full
        f.write(b"x" * 100)
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(torch, "save", full_disk)
    with pytest.raises(OSError, match="No space left"):
        io.save_checkpoint({"state_dict": {"w": torch.zeros(10)}, "epoch": 2}, path)
    monkeypatch.setattr(torch, "save", real_save)
    assert _state(path)["epoch"] == 1 and list(tmp_path.iterdir()) == [path]


@pytest.mark.slow
def test_a_full_disk_during_training_keeps_the_last_good_checkpoint(tmp_path, cache_dir):
    """A real full disk: the run's folder on a small tmpfs, filled up after the first epoch's
    checkpoints (by a callback of the demo plugin)."""
    mnt = tmp_path / "small"
    mnt.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64m", "tmpfs", str(mnt)], capture_output=True, check=False).returncode:
        pytest.skip("cannot mount a tmpfs here (needs root)")
    try:
        out = mnt / "run"
        res = _run(["+task=[fg]", *SMALL, "trainer.max_epochs=3", f"data.cache_dir={cache_dir}", "logger.name=none",
                    f"hydra.run.dir={out}", f"+callbacks=[{{_target_: mtlfw_test_callbacks.FillDisk, path: '{mnt}', leave_mb: 4}}]"],
                   ok=False)
        assert res.returncode != 0 and "No space left on device" in res.stderr
        assert _state(out / "checkpoints" / "last.ckpt")["epoch"] == 0
        assert not [p for p in (out / "checkpoints").iterdir() if ".tmp" in p.name]
    finally:
        subprocess.run(["umount", str(mnt)], check=False)


def test_empty_av2_lidar_folder_is_named(tmp_path):
    from mtlfw.data.av2 import AV2Dataset

    log = tmp_path / "log1"
    (log / "sensors" / "lidar").mkdir(parents=True)
    with pytest.raises(FileNotFoundError, match=f"{log / 'sensors' / 'lidar'} holds no sweep"):
        AV2Dataset(log)


def test_frames_with_no_point_in_range_give_empty_outputs():
    from mtlfw.apps.common import register_builtin
    from mtlfw.data.batch import collate_frames
    from mtlfw.data.frame import Frame
    from mtlfw.model import MultiTaskModel
    from mtlfw.ops import Voxelizer
    from mtlfw.resolvers import grid_shape

    register_builtin()
    pcr = (0.0, -40.0, -1.5, 70.4, 40.0, 4.0)
    heads = {t: {"name": t} for t in ("fg", "ip", "da", "gc", "gh")} | {"od": {"name": "od", "point_cloud_range": list(pcr)}}
    model = MultiTaskModel({"name": "unet3d", "grid_shape": grid_shape(pcr, [0.2] * 3)}, heads).eval()
    for pts in (np.full((50, 4), np.nan, np.float32), np.full((50, 4), -100.0, np.float32)):
        batch = collate_frames([Frame(points=pts, labels={"fg": np.zeros(50, np.int8)})], Voxelizer([0.2] * 3, pcr))
        with torch.no_grad():
            pred = model.predict(batch)
            losses = model.losses(model(batch), batch)
        assert pred["fg"].shape == (50,) and torch.isnan(pred["fg"]).all() and pred["ip"].shape == (50, 3)
        assert pred["od"][0]["boxes"].shape == (0, 7)
        assert all(torch.isfinite(v) for v in losses.values())


def test_one_cycle_restored_into_a_longer_run_continues_on_the_longer_schedule():
    """`resume=last trainer.max_epochs=<more>`: the one-cycle of the new length goes on from the
    step reached (OneCycleLR itself would keep the old total and fail past it)."""
    import torch

    from mtlfw.lit import ResumableOneCycleLR

    def sched(total):
        opt = torch.optim.Adam([torch.nn.Parameter(torch.zeros(1))], lr=0.01)
        return opt, ResumableOneCycleLR(opt, max_lr=0.01, total_steps=total, pct_start=0.4, div_factor=10.0)

    opt, short = sched(10)
    for _ in range(4):
        opt.step()
        short.step()
    opt_long, longer = sched(20)
    longer.load_state_dict(short.state_dict())
    ref_opt, ref = sched(20)
    for _ in range(4):
        ref_opt.step()
        ref.step()
    for _ in range(12):  # past the old total of 10
        opt_long.step()
        longer.step()
        ref_opt.step()
        ref.step()
        assert longer.get_last_lr() == pytest.approx(ref.get_last_lr())


def test_handing_voxel_predictions_to_points_has_a_bitwise_reproducible_backward():
    """Many points share a voxel: a gather whose backward accumulates with float atomics
    (``x[idx]`` on the CPU) gives a different gradient almost every call (measured 300 of 300)."""
    from mtlfw.data.batch import Batch
    from mtlfw.heads.base import to_points

    g = torch.Generator().manual_seed(0)
    n_vox, n_pts = 20000, 60000
    p2v = torch.randint(-1, n_vox, (n_pts,), generator=g)
    batch = Batch.__new__(Batch)
    batch.point2voxel = p2v
    vox = torch.randn(n_vox, 3, generator=g, requires_grad=True)
    up = torch.randn(n_pts, 3, generator=g)
    ref = None
    for _ in range(30):
        pts, has = to_points(vox, batch)
        (grad,) = torch.autograd.grad(pts, vox, up)
        ref = grad if ref is None else ref
        assert torch.equal(grad, ref)
    assert torch.equal(pts[has], vox.detach()[p2v[has]])


class _SharedRowAccumulation(TorchDispatchMode):
    """Records every accumulating index_put (the backward of ``x[idx]``) whose indices repeat:
    on the CPU those adds race, so the sum's rounding depends on thread timing."""

    def __init__(self):
        super().__init__()
        self.found = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func.__name__.startswith("index_put") and kwargs.get("accumulate", len(args) > 3 and args[3]):
            idx = [i for i in args[1] if i is not None]
            if idx and idx[0].dtype != torch.bool:
                flat = torch.stack(torch.broadcast_tensors(*idx)).reshape(len(idx), -1)
                if torch.unique(flat, dim=1).shape[1] != flat.shape[1]:
                    self.found.append(tuple(args[0].shape))
        return func(*args, **kwargs)


@pytest.mark.parametrize("overrides", [["+task=all"], ["+task=lidarmtl"], ["+task=od_voxel"], ["+task=od", "model=pointpillars"]],
                         ids=["all", "lidarmtl", "od_voxel", "pointpillars"])
@pytest.mark.slow
def test_no_training_step_accumulates_racily_into_shared_rows(overrides, cache_dir):
    """Two runs of one config end bitwise equal only if no backward sums into one row from
    several threads at once; checked op by op over a whole training step of each model."""
    import lightning as L
    from hydra import compose, initialize_config_module
    from omegaconf import OmegaConf

    from mtlfw.apps.common import MODEL_DATA_KEYS, build_datamodule, register_builtin
    from mtlfw.lit import MultiTaskLitModule

    register_builtin()
    with initialize_config_module("mtlfw.conf", version_base="1.3"):
        cfg = compose("train", overrides=[*overrides, "data.beams=32", "data.train_frames=2", "data.val_frames=1",
                                          f"data.cache_dir={cache_dir}"])
    L.seed_everything(0)
    mc = OmegaConf.to_container(cfg.model, resolve=True)
    mc["heads"] = OmegaConf.to_container(cfg.heads, resolve=True)
    dc = OmegaConf.to_container(cfg.data, resolve=True)
    module = MultiTaskLitModule(mc, OmegaConf.to_container(cfg.balancer, resolve=True), OmegaConf.to_container(cfg.optim, resolve=True),
                                data_spec={k: dc[k] for k in MODEL_DATA_KEYS if k in dc})
    dm = build_datamodule(cfg, module.model.label_names())
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    mode = _SharedRowAccumulation()
    with mode:
        parts = module.model.loss_parts(module.model(batch), batch)
        total = module.balancer.combine({t: module.model.heads[t].total_loss(p) for t, p in parts.items()})
        total.backward()
    assert torch.isfinite(total)
    assert mode.found == [], f"accumulating index_put with repeated indices into tensors of shapes {mode.found}"


# --- one writer per run folder ---

LOCK_ARGS = ["+task=[fg]", "data.train_frames=4", "data.val_frames=1", "data.beams=32", "data.voxel_size=[0.4,0.4,0.4]",
             "trainer.enable_progress_bar=false"]


def _wait_for(path: Path, proc: subprocess.Popen, timeout: float = 120) -> None:
    t0 = time.time()
    while not path.exists():
        assert proc.poll() is None, "the first run ended before the second started"
        assert time.time() - t0 < timeout
        time.sleep(0.05)


@pytest.mark.slow
def test_a_second_run_into_a_held_folder_stops_at_once_naming_the_holder(tmp_path, cache_dir):
    """Two real trains into one folder: the second stops before writing anything (the first's
    config files, log and metrics are its own), naming the first's PID; the first ends ok."""
    out = tmp_path / "run"
    first = subprocess.Popen([sys.executable, "-m", "mtlfw.train", *LOCK_ARGS, "trainer.max_epochs=6",
                              f"data.cache_dir={cache_dir}", f"hydra.run.dir={out}"], cwd=REPO, env=app_env(),
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _wait_for(out / ".mtlfw.lock", first)
    second = _run([*LOCK_ARGS, "trainer.max_epochs=1", "seed=7", f"data.cache_dir={cache_dir}", f"hydra.run.dir={out}"],
                  ok=False)
    assert second.returncode != 0
    assert f"{out} is in use by another run: pid {first.pid} on " in second.stderr, second.stderr[-2000:]
    assert "Traceback" not in second.stderr
    _, err = first.communicate(timeout=600)
    assert first.returncode == 0, err[-3000:]
    assert "seed=7" not in (out / ".hydra" / "overrides.yaml").read_text()
    assert "max_epochs=6" in (out / ".hydra" / "overrides.yaml").read_text()
    rows = _csv_rows(out)
    assert {int(float(r["epoch"])) for r in rows if r.get("epoch")} == {0, 1, 2, 3, 4, 5}
    assert json.loads((out / "metrics.json").read_text())["status"] == "ok"
    assert not (out / ".mtlfw.lock").exists()  # released at the end


@pytest.mark.slow
def test_the_lock_of_a_killed_run_is_taken_over_and_said_so(tmp_path, cache_dir):
    out = tmp_path / "run"
    first = subprocess.Popen([sys.executable, "-m", "mtlfw.train", *LOCK_ARGS, "trainer.max_epochs=3",
                              f"data.cache_dir={cache_dir}", f"hydra.run.dir={out}"], cwd=REPO, env=app_env(),
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    _wait_for(out / ".mtlfw.lock", first)
    os.killpg(first.pid, signal.SIGKILL)
    first.wait()
    assert json.loads((out / ".mtlfw.lock").read_text())["pid"] == first.pid  # left behind by the kill
    res = _run([*LOCK_ARGS, "trainer.max_epochs=1", f"data.cache_dir={cache_dir}", f"hydra.run.dir={out}",
                "overwrite=true"])
    assert f"took over the lock of a run that is no longer running (pid {first.pid} on " in res.stdout + res.stderr
    assert json.loads((out / "metrics.json").read_text())["status"] == "ok"


_TAKER = """
import sys, time
from pathlib import Path
from mtlfw import run_lock
folder, go, release = sys.argv[1], Path(sys.argv[2]), Path(sys.argv[3])
print("READY", flush=True)
while not go.exists():
    time.sleep(0.005)
try:
    run_lock.acquire(folder)
except run_lock.RunFolderInUse as e:
    print("REFUSED", e, flush=True)
    sys.exit(3)
print("TOOK", flush=True)
t0 = time.time()
while not release.exists() and time.time() - t0 < 60:  # hold the lock until both have tried
    time.sleep(0.01)
"""


def test_two_processes_taking_over_one_stale_lock_one_wins(tmp_path):
    """A dead holder's lock (a torn one, as a kill while writing it leaves) and two processes
    started together to take it: one holds the folder, the other is refused naming it, four
    times over."""
    for i in range(4):
        folder = tmp_path / f"f{i}"
        folder.mkdir()
        dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True,
                              check=True)
        stale = {"pid": int(dead.stdout), "host": os.uname().nodename, "since": "then"}
        (folder / ".mtlfw.lock").write_text(json.dumps(stale) if i % 2 else '{"pid": 12')
        go, release = tmp_path / f"go{i}", tmp_path / f"release{i}"
        procs = [subprocess.Popen([sys.executable, "-c", _TAKER, str(folder), str(go), str(release)], cwd=REPO,
                                  env=app_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
        assert [p.stdout.readline().strip() for p in procs] == ["READY", "READY"]
        go.touch()  # both start taking the lock together
        firsts = [p.stdout.readline() for p in procs]  # each has tried once it says
        release.touch()
        outs = [(first + out, err) for first, (out, err) in zip(firsts, (p.communicate(timeout=60) for p in procs))]
        codes = sorted(p.returncode for p in procs)
        assert codes == [0, 3], outs
        winner = next(p for p in procs if p.returncode == 0)
        loser = next(o for p, o in zip(procs, outs) if p.returncode == 3)
        assert f"in use by another run: pid {winner.pid} on " in loser[0], outs
        assert not (folder / ".mtlfw.lock").exists()  # the winner released it on exit
