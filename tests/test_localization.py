"""Map-based localization: the world's sessions, maps, registration through small_gicp, the
experiment's errors, and the localize command end to end."""

import json

import numpy as np
import pytest
from conftest import run_app as _run

pytest.importorskip("small_gicp")
pytestmark = pytest.mark.localize

from mtlfw.data.synthetic import drive_poses, generate_frame, sequence
from mtlfw.data.synthetic.world import World, WorldConfig
from mtlfw.localization.experiment import (
    INPUTS,
    Noise,
    Track,
    build_map,
    keep_mask,
    localize,
    summarize,
    track_errors,
)
from mtlfw.localization.registration import RegistrationConfig, ScanMatcher


def _pose(x, y, z, yaw_deg):
    a = np.deg2rad(yaw_deg)
    p = np.eye(4)
    p[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    p[:3, 3] = [x, y, z]
    return p


def test_a_later_session_keeps_the_street_and_redraws_every_object():
    a, b, c = World(11), World(11, session=1), World(11, session=2)
    for w in (b, c):
        np.testing.assert_array_equal(w.structures, a.structures)
        np.testing.assert_array_equal(w.spheres_arr, a.spheres_arr)
        assert w.objects.shape[0] > 10
    # the parked cars stand elsewhere: hardly any vehicle of session 0 is where one of session 1 is
    d = np.hypot(*(a.objects[:, None, :2] - b.objects[None, :, :2]).transpose(2, 0, 1))
    assert (d.min(axis=1) < 0.5).mean() < 0.2
    assert not np.array_equal(b.objects, c.objects)
    np.testing.assert_array_equal(World(11, session=1).objects, b.objects)  # deterministic
    with pytest.raises(ValueError, match="session must be >= 0"):
        World(1, session=-1)


def test_repetitive_facades_are_uniform_rows_and_off_by_default():
    np.testing.assert_array_equal(World(3).structures, World(3, WorldConfig(facade_rows=0.0)).structures)
    w = World(3, WorldConfig(facade_rows=1.0, junction_prob=0.0))
    buildings = w.structures[w.materials == 2]
    for side in (-1, 1):
        row = buildings[np.sign(buildings[:, 1]) == side]
        assert row.shape[0] > 8
        assert np.ptp(row[:, 3]) < 1e-9 and np.ptp(row[:, 4]) < 1e-9 and np.ptp(row[:, 5]) < 1e-9  # one l, depth, height
        gaps = np.diff(np.sort(row[:, 0]))
        assert np.ptp(gaps) < 1e-6  # one period


def test_drive_poses_follow_the_lane_and_direction():
    w = World(4)
    right = drive_poses(w, 5, speed=10.0, dt=0.5, start=-20.0)
    np.testing.assert_allclose(right[:, 0], [-20, -15, -10, -5, 0])
    np.testing.assert_allclose(right[:, 1], -w.roads[0].width / 4)
    np.testing.assert_allclose(right[:, 2], 0.0)
    left = drive_poses(w, 3, speed=10.0, dt=0.5, start=20.0, lane="left", weave=0.5)
    np.testing.assert_allclose(left[:, 0], [20, 15, 10])
    assert np.all(np.abs(np.abs(left[:, 2]) - np.pi) < 0.1)
    assert np.all(np.abs(left[:, 1] - w.roads[0].width / 4) <= 0.5 + 1e-9)
    with pytest.raises(ValueError, match="lane must be"):
        drive_poses(w, 2, lane="middle")
    f0, f1 = sequence(4, 2, speed=10.0, dt=0.5, beams=32, start=-20.0)
    np.testing.assert_allclose(f1.pose[:3, 3] - f0.pose[:3, 3], [5.0, 0.0, f1.pose[2, 3] - f0.pose[2, 3]])


def test_keep_mask_drops_positives_keeps_unknown_and_names_a_missing_label():
    labels = {"fg": np.array([1, 0, -1, 0], np.int8), "da": np.array([0, 1, 0, 0], np.int8)}
    np.testing.assert_array_equal(keep_mask(labels, INPUTS["raw"], 4), [True] * 4)
    np.testing.assert_array_equal(keep_mask(labels, INPUTS["no_fg"], 4), [False, True, True, True])
    np.testing.assert_array_equal(keep_mask(labels, INPUTS["no_da_fg"], 4), [False, False, True, True])
    with pytest.raises(ValueError, match="'gc' label"):
        keep_mask(labels, ("gc",), 4)
    with pytest.raises(ValueError, match=r"shape \(4,\), expected \(3,\)"):
        keep_mask(labels, ("fg",), 3)


def test_track_errors_by_hand():
    true = np.stack([_pose(i, 0, 0, 90) for i in range(4)])
    # 1 m to the true ego's left (world -x for yaw 90) and 0.5 m up, yaw +3 degrees on every scan
    est = np.stack([_pose(i - 1.0, 0, 0.5, 93) for i in range(4)])
    tr = Track(est, true, np.full(4, 0.02), np.ones(4, bool), np.full(4, 100))
    e = track_errors(tr)
    assert e["rmse_x"] == pytest.approx(0.0, abs=1e-9) and e["rmse_y"] == pytest.approx(1.0)
    assert e["rmse_z"] == pytest.approx(0.5) and e["rmse_translation"] == pytest.approx(np.sqrt(1.25))
    assert e["rmse_yaw_deg"] == pytest.approx(3.0) and e["rmse_rotation_deg"] == pytest.approx(3.0)
    assert e["success"] == 1.0 and e["ms_per_scan"] == pytest.approx(20.0)
    assert track_errors(tr, max_rotation=2.5)["success"] == 0.0
    assert track_errors(tr, max_translation=1.0)["success"] == 0.0
    s = summarize([e, track_errors(tr, max_translation=1.0)])
    assert s["success_rate"] == 0.5 and s["rmse_y"] == pytest.approx(1.0) and s["trajectories"] == 2


def test_noise_perturbs_guesses_by_the_stated_spread():
    rng = np.random.default_rng(0)
    p = _pose(3, 4, 1, 30)
    assert Noise().apply(p, rng) is p
    out = np.stack([Noise(0.5, 2.0).apply(p, rng) for _ in range(2000)])
    d = np.einsum("ji,tj->ti", p[:3, :3], out[:, :3, 3] - p[:3, 3])
    assert d[:, :2].std(axis=0) == pytest.approx([0.5, 0.5], rel=0.08) and np.abs(d[:, 2]).max() == 0
    yaw = np.degrees(np.arctan2(out[:, 1, 0], out[:, 0, 0])) - 30
    assert yaw.std() == pytest.approx(2.0, rel=0.08)


@pytest.mark.parametrize("method", ["vgicp", "gicp", "plane_icp"])
def test_registration_recovers_a_known_perturbation_against_its_own_map(method):
    """The wiring (frames, units, pose composition): a scan registered against the map made
    from itself, from a guess 0.8 m / 0.5 m / 0.2 m and 3 degrees off, lands on its pose."""
    frame = generate_frame(21, beams=32)
    true = frame.pose
    world_map = build_map([frame], voxel=0.2)
    scan = frame.points[keep_mask(frame.labels, INPUTS["no_da_fg"], frame.num_points)]
    matcher = ScanMatcher(world_map, RegistrationConfig(method=method, threads=1))
    guess = true @ _pose(0.8, -0.5, 0.2, 3.0)
    a = matcher.align(scan, guess)
    err = np.linalg.inv(true) @ a.pose
    assert a.converged
    assert np.linalg.norm(err[:3, 3]) < 0.03, err
    assert abs(np.degrees(np.arctan2(err[1, 0], err[0, 0]))) < 0.1, err
    with pytest.raises(ValueError, match=r"\(4, 4\) pose"):
        matcher.align(scan, np.eye(3))
    with pytest.raises(ValueError, match="registration.method"):
        RegistrationConfig(method="ndt2")


@pytest.mark.slow
def test_removing_fg_and_da_beats_the_raw_scan_on_a_changed_street():
    """Map drive (session 0) and localization drive (session 1) differ by every vehicle and
    pedestrian, on a busy street (90 % of the parking slots taken, 3-6 moving vehicles per
    lane); with the initial guesses perturbed (1 m, 3 degrees; three draws per drive) the scans
    without ground-truth FG and DA localize better than the raw ones, and no draw worse.
    Measured: translation RMSE per draw raw 0.001-0.002 m but one of six dragged 4.49 m along
    the road, no DA + FG 0.001-0.002 m and that draw 0.83 m. (On the default street every draw
    of both stays within 2 mm, the raw one 2 mm against 1: the changed cars pull, but little.)"""
    cfg = RegistrationConfig(threads=1)
    world = WorldConfig(facade_rows=0.5, parked_prob=0.9, moving_per_lane=(3, 6))
    results = {}
    for seed in (5001, 5002):
        mapping = list(sequence(seed, 14, speed=8.0, dt=0.5, beams=32, start=-50.0, world_config=world))
        drive = list(sequence(seed, 8, speed=8.0, dt=0.5, beams=32, start=-40.0, weave=0.8, t0=30.0, session=1,
                              world_config=world))
        matcher = ScanMatcher(build_map(mapping, 0.2, max_range=70.0), cfg)
        true = [f.pose for f in drive]
        motion = np.linalg.inv(true[0]) @ true[1]
        for name in ("raw", "no_da_fg"):
            scans = [f.points[keep_mask(f.labels, INPUTS[name], f.num_points)] for f in drive]
            for draw in range(3):
                tr = localize(matcher, scans, true, true[0], motion, Noise(1.0, 3.0), seed=seed + 100 * draw)
                results.setdefault(name, []).append(track_errors(tr))
    raw, clean = summarize(results["raw"]), summarize(results["no_da_fg"])
    msg = f"raw {raw['rmse_translation']:.3f} m vs no DA + FG {clean['rmse_translation']:.3f} m"
    assert clean["rmse_translation"] < 0.5 * raw["rmse_translation"], msg
    per_draw = [(r["rmse_translation"], c["rmse_translation"]) for r, c in zip(results["raw"], results["no_da_fg"], strict=True)]
    assert all(c <= r + 0.01 for r, c in per_draw), per_draw
    assert clean["points_per_scan"] < 0.6 * raw["points_per_scan"], msg


@pytest.mark.slow
def test_localize_command_with_ground_truth_and_predicted_labels(tmp_path, cache_dir):
    run = tmp_path / "run"
    _run(["+task=[fg,da]", "experiment=quick", "data.train_frames=4", "data.val_frames=1", "data.beams=32",
          "data.voxel_size=[0.3,0.3,0.3]", "trainer.enable_progress_bar=false", "logger.name=none",
          f"data.cache_dir={cache_dir}", f"hydra.run.dir={run}"])
    out = tmp_path / "loc"
    res = _run([f"ckpt={run / 'checkpoints' / 'last.ckpt'}", "trajectories=2", "synthetic.map_drive.num_frames=6",
                "synthetic.drive.num_frames=3", "data.beams=32", "registration.threads=1", f"data.cache_dir={cache_dir}",
                f"out_dir={out}"], module="mtlfw.localize")
    report = json.loads((out / "localization.json").read_text())
    assert set(report["summary"]) == {"gt", "pred"}
    for src in ("gt", "pred"):
        assert set(report["summary"][src]) == set(INPUTS)
        assert len(report["per_trajectory"][src]["raw"]) == 2
        assert (out / f"trajectories_{src}.png").stat().st_size > 10_000
    # the front-view network crops the scans to its range; its labels remove points like the truth's
    assert report["scan_range"] == [0.0, -40.0, -1.5, pytest.approx(70.4), 40.0, 4.0]
    s = report["summary"]
    assert s["pred"]["raw"]["points_per_scan"] == s["gt"]["raw"]["points_per_scan"]
    assert s["pred"]["no_da_fg"]["points_per_scan"] < s["pred"]["raw"]["points_per_scan"]
    assert "| gt | no_da_fg |" in (out / "localization.md").read_text() and "| pred | raw |" in res.stdout
    from hydra import compose, initialize_config_module

    from mtlfw.apps.localize import run

    with initialize_config_module("mtlfw.conf", version_base="1.3"):
        cfg = compose("localize", overrides=["ckpt=/nonexistent.ckpt", f"out_dir={out}"])
    with pytest.raises(SystemExit, match="nonexistent.ckpt"):
        run(cfg)


def test_zero_trajectories_is_refused_before_anything_runs(tmp_path):
    res = _run(["trajectories=0", f"out_dir={tmp_path / 'out'}", f"hydra.run.dir={tmp_path / 'h'}"], module="mtlfw.localize",
               ok=False)
    assert res.returncode != 0 and "localize: trajectories=0: expected 1 or more" in res.stderr, res.stderr[-2000:]
    assert not (tmp_path / "out").exists()
