"""The Hydra CLI end to end: training learns, multirun sweeps, plugins, DDP on CPU."""

import json

import numpy as np
import pytest
from conftest import run_app as _run
from hydra import compose, initialize_config_module

SMALL = [
    "data.train_frames=4", "data.val_frames=2", "data.beams=32", "data.voxel_size=[0.3,0.3,0.3]",
    "trainer.enable_progress_bar=false", "logger.name=none",
]


@pytest.mark.slow
def test_training_improves_fg_ap_gh_and_ip_rmse(tmp_path, cache_dir):
    """FG AP, GH RMSE and IP RMSE improve on held-out worlds, and GH and IP beat the baselines
    that learn nothing there (GH: the ego ground plane; IP: the constant 0.5 and the per-axis
    mean of the labels). Measured: FG AP 0.04 -> 0.81; GH RMSE 30.5 -> 14.0 cm vs 19.9 cm for
    the plane."""
    import lightning as L

    from mtlfw.lit import MultiTaskLitModule
    from mtlfw.train import build_datamodule, register_builtin

    register_builtin()
    with initialize_config_module("mtlfw.conf", version_base="1.3"):
        cfg = compose("train", overrides=["+task=[fg,gh,ip]", *SMALL, f"data.cache_dir={cache_dir}", "trainer.max_epochs=16",
                                          "data.train_frames=6", "optim.lr=0.005", f"output_dir={tmp_path}"])
    from omegaconf import OmegaConf

    L.seed_everything(0)
    dm = build_datamodule(cfg)
    mc = OmegaConf.to_container(cfg.model, resolve=True)
    mc["heads"] = OmegaConf.to_container(cfg.heads)
    module = MultiTaskLitModule(mc, OmegaConf.to_container(cfg.balancer), OmegaConf.to_container(cfg.optim))
    trainer = L.Trainer(**OmegaConf.to_container(cfg.trainer, resolve=True), logger=False, enable_checkpointing=False)
    trainer.validate(module, datamodule=dm, verbose=False)
    before = dict(module.final_metrics)
    trainer.fit(module, datamodule=dm)
    after = module.final_metrics
    assert after["val/fg/ap"] > before["val/fg/ap"] + 0.2, (before, after)
    assert after["val/gh/rmse_all"] < 0.7 * before["val/gh/rmse_all"], (before, after)
    assert after["val/gh/rmse_all"] < 0.8 * after["val/gh/plane_rmse_all"], after
    ip = {k: after[f"val/ip/{k}"] for k in ("rmse_all", "const_rmse_all", "mean_rmse_all")}
    assert ip["rmse_all"] < before["val/ip/rmse_all"] and ip["rmse_all"] < min(ip["const_rmse_all"], ip["mean_rmse_all"]), ip


@pytest.mark.slow
def test_cli_trains_writes_checkpoint_and_resumes(tmp_path, cache_dir):
    out = tmp_path / "run"
    args = ["+task=[fg,da]", "experiment=quick", *SMALL, f"data.cache_dir={cache_dir}", f"hydra.run.dir={out}"]
    res = _run(args)
    assert (out / "checkpoints" / "last.ckpt").exists()
    metrics = json.loads((out / "metrics.json").read_text())["metrics"]
    assert {"val/fg/ap", "val/da/ap", "val/score"} <= set(metrics)
    assert "| fg |" in res.stdout
    # Lightning's lines come out once, in the job's log format (not also through its own console handler)
    assert (res.stdout + res.stderr).count("Seed set to 0") == 1, res.stderr[-2000:]
    _run([*args, "resume=last", "trainer.max_epochs=2"])
    import torch

    # last.ckpt follows every epoch (not only the ones that improved the objective)
    assert torch.load(out / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)["epoch"] == 1
    # the evaluate command reads the run's own data settings and writes the paper's tables
    ev = _run([f"ckpt={out / 'checkpoints' / 'last.ckpt'}", f"hydra.run.dir={tmp_path / 'eval'}"], module="mtlfw.evaluate")
    assert "Segmentation (per point)" in ev.stdout and "Object detection" not in ev.stdout
    assert (ev.stdout + ev.stderr).count("GPU available:") == 1, ev.stderr[-2000:]
    rec = json.loads((out / "checkpoints" / "last.eval.json").read_text())["results"]
    assert 0 <= rec["fg"]["ap"] <= 1 and 0 <= rec["da"]["iou"] <= 1
    md = (out / "checkpoints" / "last.eval.md").read_text()
    assert "| FG |" in md and "| DA |" in md
    # the model's voxel size comes from the checkpoint, the data source may change, a conflicting override is named
    assert "voxel size [0.3, 0.3, 0.3] (the checkpoint's)" in ev.stdout
    # a fresh run into the folder is refused (evaluate would read the earlier run's best.ckpt) unless
    # told to overwrite, which replaces the checkpoints and their reports
    again = _run(args, ok=False)
    assert again.returncode != 0 and "holds the checkpoints of an earlier run (best.ckpt, last.ckpt)" in again.stderr
    assert "resume=last" in again.stderr and "overwrite=true" in again.stderr
    _run([*args, "overwrite=true", "trainer.max_epochs=1"])
    ckpts = sorted(p.name for p in (out / "checkpoints").iterdir())
    assert ckpts == ["best.ckpt", "last.ckpt"], ckpts
    assert torch.load(out / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)["epoch"] == 0
    # ... and the held-out test split is evaluated on request, into its own file
    ev2 = _run([f"ckpt={out / 'checkpoints' / 'last.ckpt'}", "data.val_frames=1", "data.test_frames=1", "split=test",
                f"hydra.run.dir={tmp_path / 'eval2'}", f"out_dir={tmp_path / 'eval2'}"], module="mtlfw.evaluate")
    # the data.* overrides go on top of the run's own data settings (its 4 training frames, its
    # cache), not on the data group's defaults
    assert "(4 training / 1 validation / 1 test frames" in ev2.stdout and "test split" in ev2.stdout
    assert "voxel size [0.3, 0.3, 0.3] (the checkpoint's)" in ev2.stdout
    assert json.loads((tmp_path / "eval2" / "last.test.eval.json").read_text())["split"] == "test"
    bad = _run([f"ckpt={out / 'checkpoints' / 'last.ckpt'}", "data.voxel_size=[0.2,0.2,0.2]",
                f"hydra.run.dir={tmp_path / 'eval3'}"], module="mtlfw.evaluate", ok=False)
    assert bad.returncode != 0 and "data.voxel_size=[0.2,0.2,0.2] contradicts the checkpoint" in bad.stderr
    # a checkpoint of a newer format is refused with its version; the current one loads
    from mtlfw.lit import CHECKPOINT_FORMAT, MultiTaskLitModule

    ck = torch.load(out / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    assert ck["mtlfw_format"] == CHECKPOINT_FORMAT and ck["hyper_parameters"]["data_spec"]["voxel_size"] == [0.3] * 3
    ck["mtlfw_format"] = CHECKPOINT_FORMAT + 1
    torch.save(ck, tmp_path / "future.ckpt")
    with pytest.raises(ValueError, match=f"checkpoint format {CHECKPOINT_FORMAT + 1} was written by a newer mtlfw"):
        MultiTaskLitModule.load_from_checkpoint(tmp_path / "future.ckpt", map_location="cpu")


@pytest.mark.slow
def test_multirun_over_two_weights_writes_summary(tmp_path, cache_dir):
    sweep = tmp_path / "sweep"
    _run(["-m", "+task=[fg,gh]", "experiment=quick", *SMALL, f"data.cache_dir={cache_dir}",
          "balancer.weights.gh=1,5", f"hydra.sweep.dir={sweep}"])
    rows = json.loads((sweep / "summary.json").read_text())
    assert len(rows) == 2
    swept = sorted(o for r in rows for o in r["overrides"] if o.startswith("balancer.weights.gh="))
    assert swept == ["balancer.weights.gh=1", "balancer.weights.gh=5"]
    assert all("val/score" in r for r in rows)
    assert "| run | status | overrides |" in (sweep / "summary.md").read_text()


@pytest.mark.slow
@pytest.mark.parametrize("balancer", ["kendall", "famo", "gradnorm"])
def test_ddp_two_cpu_processes_keep_balancer_and_metrics_in_sync(tmp_path, cache_dir, balancer):
    """Kendall's log-variances train through DDP's gradient averaging; FAMO's logits and
    GradNorm's weights (a gradient-aggregating balancer) move with losses and Gramians averaged
    over the ranks: every rank keeps the same state."""
    dump = tmp_path / "ranks"
    _run(["+task=[fg,gh]", "experiment=quick", *SMALL, f"data.cache_dir={cache_dir}", "trainer=ddp",
          "trainer.accelerator=cpu", "trainer.devices=2", "trainer.max_epochs=2", "trainer.limit_train_batches=2",
          "trainer.limit_val_batches=1", "data.train_frames=4", "data.val_frames=2", f"balancer={balancer}",
          f"hydra.run.dir={tmp_path / 'run'}", f"+callbacks=[{{_target_: mtlfw_test_callbacks.RankDump, out_dir: '{dump}'}}]"],
         timeout=900)
    r0 = json.loads((dump / "rank0.json").read_text())
    r1 = json.loads((dump / "rank1.json").read_text())
    assert r0["world_size"] == r1["world_size"] == 2 and r0["pid"] != r1["pid"]
    assert r0["balancer"] == r1["balancer"]
    state = r0["balancer"]
    if balancer == "kendall":  # the log-variances did train
        moved = [abs(v) for k, v in state.items() if k.startswith("log_vars")]
    else:  # FAMO's logits start at 0, GradNorm's weights at 1
        moved = [abs(v) for v in state["logits"]] if balancer == "famo" else [abs(v - 1) for v in state["a"]]
    assert max(moved) > 1e-6, state
    assert r0["weights_head"] == r1["weights_head"]
    assert r0["metrics"] == r1["metrics"] and "val/fg/ap" in r0["metrics"]


def test_paper_experiment_and_grid_compose():
    with initialize_config_module("mtlfw.conf", version_base="1.3"):
        cfg = compose("train", overrides=["+task=lidarmtl", "experiment=lidarmtl_paper"])
        assert cfg.optim.lr == 0.01 and cfg.data.batch_size == 4 and cfg.trainer.max_epochs == 80
        assert list(cfg.data.voxel_size) == [0.1, 0.1, 0.1] and cfg.trainer.accelerator == "gpu"
        assert set(cfg.heads) == {"fg", "ip", "da", "gc", "gh", "od"}
        assert list(cfg.heads.od.bev_backbone.layer_nums) == [5, 5] and list(cfg.heads.od.bev_backbone.filters) == [128, 256]
        grid = compose("train", overrides=["+task=all", "hparams_search=loss_weights_grid"], return_hydra_config=True)
        assert grid.hydra.sweeper.params["balancer.weights.gh"] == "1,5,10"


def test_the_mirror_flip_follows_the_schedule_with_task_all():
    """+task=all trains without the flip on the default schedule, experiment=lidarmtl_cpu (all
    six tasks on the 25-epoch schedule) with it; other tasks keep the data set's flip, and a
    command-line value wins."""
    with initialize_config_module("mtlfw.conf", version_base="1.3"):
        flip = {tuple(ov): compose("train", overrides=ov).data.augment.flip for ov in (
            ["+task=all"], ["experiment=lidarmtl_cpu"], ["+task=od", "experiment=detection_cpu"],
            ["+task=lidarmtl"], ["+task=all", "data.augment.flip=0.3"], ["experiment=lidarmtl_cpu", "data.augment.flip=0.2"])}
    assert list(flip.values()) == [0.0, 0.5, 0.5, 0.5, 0.3, 0.2]


def test_lidarmtl_cpu_is_task_all_on_the_detection_schedule_with_finer_centre_maps():
    """experiment=lidarmtl_cpu: +task=all's six heads, detection_cpu's schedule, the centre head's
    maps twice as fine (and a head half as wide) and IP at the paper's loss weight; the default
    schedule and a bare +task=od_center keep the od_head's resolution."""
    with initialize_config_module("mtlfw.conf", version_base="1.3"):
        cfgs = {tuple(ov): compose("train", overrides=ov) for ov in (
            ["+task=all"], ["experiment=lidarmtl_cpu"], ["+task=od_center", "experiment=detection_cpu"],
            ["experiment=lidarmtl_cpu", "heads.od.map_scale=4"])}
    od = [c.heads.od for c in cfgs.values()]
    assert [(o.map_scale, o.head_channels) for o in od] == [(1, 64), (2, 32), (1, 64), (4, 32)]
    all_, cpu = cfgs[("+task=all",)], cfgs[("experiment=lidarmtl_cpu",)]
    assert list(cpu.heads) == list(all_.heads) == ["fg", "ip", "da", "gc", "gh", "od"]
    assert (all_.balancer.weights.ip, cpu.balancer.weights.ip) == (6.0, 10.0)
    assert (cpu.trainer.max_epochs, cpu.optim.lr, cpu.optim.scheduler.name) == (25, 0.003, "onecycle")


def test_params_command_reports_unet3d_and_lidarmtl_counts():
    from mtlfw.params import report

    with initialize_config_module("mtlfw.conf", version_base="1.3"):
        cfg = compose("train", overrides=["+task=[fg,ip,da,gc,gh]"])
        paper = compose("train", overrides=["+task=lidarmtl", "od_head=paper", "data.voxel_size=[0.1,0.1,0.1]"])
    rows = report(cfg)
    assert rows["backbone (unet3d)"] == 1_897_952
    # FG, DA, GC 16->1; IP 16->3; GH (16 + 3 heights above the local lowest returns) -> its hidden
    # layer of 64 (no bias, then BN's scale and shift) -> 6
    assert rows["total"] == 1_897_952 + 3 * 17 + 3 * 17 + 19 * 64 + 2 * 64 + 64 * 6 + 6
    # the LidarMTL model of the paper (UNet3D + conv_out, BEV head, five point heads) at 0.1 m voxels
    assert report(paper)["total"] == 6_522_346


@pytest.mark.slow
def test_the_mtlfw_command_runs_each_app_as_python_m_does():
    """The console script (``mtlfw APP ARGS``, installed by pip) lists the apps and hands an
    app its overrides; an unknown app is named."""
    import shutil
    import subprocess
    import sys
    from pathlib import Path

    from conftest import REPO, app_env

    script = shutil.which("mtlfw", path=str(Path(sys.executable).parent)) or shutil.which("mtlfw")
    cmd = [script] if script else [sys.executable, "-m", "mtlfw.cli"]
    res = subprocess.run([*cmd, "--help"], cwd=REPO, env=app_env(), capture_output=True, text=True, check=True)
    assert "usage: mtlfw APP" in res.stdout and "  train " in res.stdout and "  study " in res.stdout
    res = subprocess.run([*cmd, "params", "+task=[fg]"], cwd=REPO, env=app_env(), capture_output=True, text=True,
                         check=True)
    assert "1,897,952" in res.stdout or "1897952" in res.stdout, res.stdout[-2000:]
    res = subprocess.run([*cmd, "trian"], cwd=REPO, env=app_env(), capture_output=True, text=True, check=False)
    assert res.returncode != 0 and "mtlfw: unknown app 'trian'" in res.stderr


@pytest.mark.slow
@pytest.mark.av2
def test_cli_trains_on_argoverse2(tmp_path, av2_log):
    out = tmp_path / "av2"
    _run(["+task=all", "data=av2", f"data.root={av2_log}", "data.voxel_size=[0.2,0.2,0.2]", "experiment=quick",
          "trainer.enable_progress_bar=false", "logger.name=none", f"hydra.run.dir={out}"])
    m = json.loads((out / "metrics.json").read_text())["metrics"]
    assert {"val/fg/ap", "val/gc/ap", "val/gh/rmse", "val/da/ap", "val/ip/rmse", "val/od/map_bev"} <= set(m)


@pytest.mark.slow
def test_predict_writes_per_frame_outputs_and_pictures(tmp_path, cache_dir):
    out = tmp_path / "run"
    _run(["+task=[fg,gh,od]", "experiment=quick", *SMALL, "data.voxel_size=[0.2,0.2,0.2]", f"data.cache_dir={cache_dir}",
          f"hydra.run.dir={out}"])
    pred_dir = tmp_path / "pred"
    _run([f"ckpt={out / 'checkpoints' / 'last.ckpt'}", f"out_dir={pred_dir}", "max_frames=1",
          f"hydra.run.dir={tmp_path / 'p'}"], module="mtlfw.predict")
    z = np.load(pred_dir / "frame_00000.npz")
    assert z["pred_fg"].shape == (z["points"].shape[0],) and z["pred_gh"].shape == (z["points"].shape[0],)
    assert z["od_boxes"].ndim == 2 and z["od_boxes"].shape[1] == 7
    rec = json.loads((pred_dir / "frame_00000.json").read_text())
    assert isinstance(rec["od"], list)
    assert (pred_dir / "frame_00000.png").stat().st_size > 1000


@pytest.mark.slow
def test_bf16_mixed_precision_trains_and_keeps_fp32_checkpoints(tmp_path, cache_dir):
    out = tmp_path / "bf16"
    _run(["+task=[fg,gh,od]", "experiment=quick", *SMALL, "data.voxel_size=[0.2,0.2,0.2]", "trainer.precision=bf16-mixed",
          f"data.cache_dir={cache_dir}", f"hydra.run.dir={out}"])
    import torch

    ck = torch.load(out / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    assert all(v.dtype in (torch.float32, torch.int64) for v in ck["state_dict"].values())
    m = json.loads((out / "metrics.json").read_text())["metrics"]
    assert all(np.isfinite(m[k]) for k in ("val/fg/ap", "val/gh/rmse"))
