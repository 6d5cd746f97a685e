"""The paper's studies as commands: ``python -m mtlfw.study NAME``."""

import json

import pytest
from conftest import run_app as _run
from omegaconf import OmegaConf


@pytest.mark.slow
def test_efficiency_study_reports_sizes_that_add_up_and_match_the_params_command(tmp_path, cache_dir):
    out = tmp_path / "eff"
    res = _run(["efficiency", "efficiency.tasks=[od,fg,gh]", "efficiency.reps=1", "efficiency.frames=1", "data.val_frames=1",
                "data.beams=32", f"data.cache_dir={cache_dir}", f"study_dir={out}"], module="mtlfw.study")
    report = json.loads((out / "report.json").read_text())
    rows, nets = report["rows"], report["networks"]
    assert [r["tasks"] for r in rows] == [1, 2, 3] and rows[2]["task_names"] == ["od", "fg", "gh"]
    assert report["study"] == "efficiency" and report["preset"] == "quick"
    # the chain adds up its single-task networks; one task is its own single-task network
    singles = [nets[f"single {t}"]["parameters"] for t in ("od", "fg", "gh")]
    assert [r["chain_parameters"] for r in rows] == [singles[0], singles[0] + singles[1], sum(singles)]
    assert rows[0]["multi_parameters"] == singles[0] and rows[0]["size_ratio"] == pytest.approx(1.0)
    for r in rows:
        assert r["chain_mb"] == pytest.approx(4 * r["chain_parameters"] / 2**20)
        assert r["size_ratio"] == pytest.approx(r["chain_mb"] / r["multi_mb"])
        assert r["speed_ratio"] == pytest.approx(r["multi_fps"] / r["chain_fps"])
        assert r["multi_fps"] > 0 and r["chain_fps"] > 0
    # the counts are python -m mtlfw.params' totals for the same compositions
    from mtlfw.apps.params import report as params_report
    from mtlfw.studies.base import compose_train

    assert params_report(compose_train(["+task=od", "model=lidarbev"]))["total"] == singles[0]
    assert params_report(compose_train(["+task=[od,fg,gh]"]))["total"] == rows[2]["multi_parameters"]
    # the unet3d backbone is shared: three heads on one backbone are far smaller than three networks
    assert rows[2]["size_ratio"] > 1.5
    for png in ("size.png", "fps.png"):
        assert (out / png).stat().st_size > 10_000
    md = (out / "report.md").read_text()
    assert "| 3 | GH |" in md and "smaller by" in md and "| 3 | GH |" in res.stdout


def test_study_command_names_the_known_studies(tmp_path):
    from hydra import compose, initialize_config_module

    from mtlfw.apps.study import run

    with initialize_config_module("mtlfw.conf", version_base="1.3"):
        for overrides, message in ((["name=nonsense"], "unknown study 'nonsense'; known: density, efficiency, gradients, loss_weights, stl_vs_mtl, task_count"),
                                   (["name=efficiency", "efficiency.tasks=[od,xx]"], r"unknown task\(s\) \['xx'\]"),
                                   (["name=stl_vs_mtl", "tasks=[fg,xx]"], r"tasks \['xx'\] have no task config"),
                                   (["name=density", "data.test_frames=0"], "has no test split to report on"),
                                   (["name=task_count", "task_count.targets=[ip]", "tasks=[fg,gh]"], "not among tasks")):
            cfg = compose("study", overrides=[*overrides, f"study_dir={tmp_path}"])
            with pytest.raises(SystemExit, match=message):
                run(cfg, overrides=[])


# --- the training studies, at a tiny scale: two tasks (FG, GH), one-epoch jobs on two frames ---

TINY = ["tasks=[fg,gh]", "task_count.targets=[fg,gh]", "preset.train=['experiment=quick','trainer.enable_progress_bar=false']",
        "data.test_frames=1", "data.beams=32"]


def _study(args):
    """A study run in this process, as ``python -m mtlfw.study ARGS`` runs it (its jobs train in a
    Hydra multirun subprocess either way)."""
    from hydra import compose, initialize_config_module

    from mtlfw.apps.study import run

    with initialize_config_module("mtlfw.conf", version_base="1.3"):
        return run(compose("study", overrides=list(args)), overrides=list(args))


@pytest.fixture(scope="module")
def pool(tmp_path_factory, cache_dir):
    """The jobs of stl_vs_mtl (FG alone, GH alone, FG+GH), trained once for the module's studies:
    the study is killed (SIGKILL of its own process) once its first job has finished, its
    multirun dies with it, and the study is run again at once."""
    import os
    import signal
    import subprocess
    import sys
    import time

    from conftest import REPO, app_env

    root = tmp_path_factory.mktemp("study")
    args = [*TINY, f"data.cache_dir={cache_dir}", f"jobs_dir={root / 'jobs'}"]
    proc = subprocess.Popen([sys.executable, "-m", "mtlfw.study", "stl_vs_mtl", *args, f"study_dir={root / 'stl'}"], cwd=REPO,
                            env=app_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.monotonic() + 300
    while not list((root / "jobs").glob("*/metrics.json")) and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.1)
    # the study alone is killed, as `kill -9 <pid>` does: its multirun must die with it, not train on
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        try:
            os.killpg(proc.pid, 0)  # a process of the study's group still runs
        except ProcessLookupError:
            break
        time.sleep(0.1)
    else:
        os.killpg(proc.pid, signal.SIGKILL)
        pytest.fail("the killed study's multirun kept running as an orphan")
    finished = sorted(p.parent.name for p in (root / "jobs").glob("*/metrics.json"))
    assert finished and not (root / "stl" / "report.json").exists()
    _run(["stl_vs_mtl", *args, f"study_dir={root / 'stl'}"], module="mtlfw.study")
    return root, args, finished


def _report(path):
    return json.loads((path / "report.json").read_text())


@pytest.mark.slow
def test_stl_vs_mtl_reports_each_task_per_network_with_the_difference(pool):
    root, _, finished = pool
    report = _report(root / "stl")
    # the run after the kill trained what had not finished, and only that
    jobs = [j for n in report["networks_jobs"].values() for j in n["jobs"]]
    assert len(jobs) == 3 and sorted(report["launched"]) == sorted(set(jobs) - set(finished)) and report["failed"] == []
    nets = report["networks"]
    assert set(nets) == {"STL FG", "STL GH", "MTL (all tasks)"}
    fg, gh = report["tables"]["fg"], report["tables"]["gh"]
    assert [r["network"] for r in fg["rows"]] == ["STL FG", "MTL (all tasks)", "MTL - STL"]
    assert [c["key"] for c in fg["columns"]] == ["ap", "iou", "acc"]
    assert [c["key"] for c in gh["columns"]][:4] == ["rmse_all", "mae_all", "fg_rmse_all", "fg_mae_all"]
    for table, single in ((fg, "STL FG"), (gh, "STL GH")):
        stl, mtl, diff = table["rows"]
        for key, d in diff["metrics"].items():
            assert d == pytest.approx(mtl["metrics"][key]["mean"] - stl["metrics"][key]["mean"])
        # the rows are the networks' results on the test split, as their cached evaluations hold them
        assert stl["metrics"][table["columns"][0]["key"]]["mean"] == nets[single]["results"][
            "fg" if table is fg else "gh"][table["columns"][0]["key"]]["mean"]
        assert stl["parameters"] > 1e6 and stl["ms_per_frame"] > 0
    md = (root / "stl" / "report.md").read_text()
    assert "| MTL − STL |" in md and "| learns nothing |" in md and "## GH" in md
    assert all(v == "one seed" for v in fg["rows"][2]["verdicts"].values())
    claims = {c["claim"].split(":")[0]: c for c in report["claims"]}
    assert {"FG", "GH", "one MTL network against 2 STL networks"} <= set(claims)
    assert claims["FG"]["verdict"].endswith("(one seed)") and "## The paper's claims beside ours" in md
    # every job was a job of one Hydra multirun, in its own folder under the pool
    summary = (root / "jobs" / "summary.md").read_text()
    assert summary.count("| ok |") == len(report["launched"])
    assert all(json.loads((root / "jobs" / j / "metrics.json").read_text())["status"] == "ok" for j in jobs)


@pytest.mark.slow
def test_a_rerun_reuses_finished_jobs_and_a_failed_job_is_reported_by_name(pool):
    root, args, _ = pool
    before = _report(root / "stl")
    # GH alone now fails at its first step; FG alone and FG+GH are the finished jobs of before
    _study(["name=stl_vs_mtl", *args, "+single.gh=['optim.lr=-1']", f"study_dir={root / 'bad'}"])
    report = _report(root / "bad")
    assert len(report["launched"]) == 1 and report["launched"][0].startswith("gh-")
    assert [f["network"] for f in report["failed"]] == ["STL GH"] and report["failed"][0]["job"] == report["launched"][0]
    assert "Invalid learning rate" in report["failed"][0]["error"]
    assert report["failed"][0]["job"] in (root / "bad" / "report.md").read_text()
    for t in ("fg", "gh"):  # the others still count, with the very metrics of before (the FPS is timed again)
        rows = {r["network"]: r["metrics"] for r in report["tables"][t]["rows"]}
        old = {r["network"]: r["metrics"] for r in before["tables"][t]["rows"]}
        assert rows["MTL (all tasks)"] == old["MTL (all tasks)"]
    assert report["tables"]["fg"]["rows"][0]["metrics"] == before["tables"]["fg"]["rows"][0]["metrics"]
    assert report["tables"]["gh"]["rows"][0]["metrics"]["rmse_all"] is None


@pytest.mark.slow
def test_task_count_and_density_reuse_the_jobs_and_report_against_the_single_task_network(pool):
    root, args, _ = pool
    _study(["name=task_count", *args, f"study_dir={root / 'tc'}"])
    tc = _report(root / "tc")
    assert tc["launched"] == []  # FG, GH and FG+GH were trained by stl_vs_mtl
    for target in ("fg", "gh"):
        t = tc["targets"][target]
        ref, joint = t["points"][0]["value"]["mean"], t["points"][1]["value"]["mean"]
        sign = 1 if t["higher_is_better"] else -1
        assert t["points"][0]["relative_percent"] == 0
        assert t["points"][1]["relative_percent"] == pytest.approx(sign * (joint - ref) / abs(ref) * 100)
    assert (root / "tc" / "task_count.png").stat().st_size > 10_000
    for claim in tc["claims"]:  # one seed: a point agrees where the target is at most 1 % worse than alone
        target = claim["claim"].split(" ")[0].lower()
        rel = tc["targets"][target]["points"][1]["relative_percent"]
        assert claim["ours"] == f"2 tasks {rel:+.1f} % (one seed)"
        assert claim["verdict"] == ("agrees" if rel >= -1 else "disagrees at 2 tasks")
    assert [c["claim"].split(" ")[0] for c in tc["claims"]] == ["FG", "GH"]

    # two seeds: the joint network of seed 0 is stl_vs_mtl's, seed 1 is trained now
    _study(["name=density", *args, "seeds=2", "density.beams=[32,8]", "density.drop=[0.0,0.9]", f"study_dir={root / 'dn'}"])
    dn = _report(root / "dn")
    assert len(dn["launched"]) == 1 and dn["launched"][0] == dn["networks_jobs"]["MTL (all tasks)"]["jobs"][1]
    beams, drop = dn["axes"]["beams"], dn["axes"]["drop"]
    assert beams["values"] == [32, 8] and drop["values"] == [0.0, 0.9]
    seed0 = _report(root / "stl")["networks"]["MTL (all tasks)"]["results"]
    # all 32 beams and no drop is the unthinned test split; each value is the mean ± std of the two seeds
    gh = beams["results"][0]["gh"]
    assert gh["n"] == 2 and gh["std"] > 0 and "±" in (root / "dn" / "report.md").read_text()
    seed1 = 2 * gh["mean"] - seed0["gh"]["rmse_all"]["mean"]
    assert gh["std"] == pytest.approx(abs(seed1 - seed0["gh"]["rmse_all"]["mean"]) / 2**0.5)
    assert drop["results"][0]["gh"] == gh
    assert beams["results"][1]["gh"]["mean"] != gh["mean"]  # 8 beams is another input
    for png in ("density_beams.png", "density_drop.png"):
        assert (root / "dn" / png).stat().st_size > 10_000


@pytest.mark.slow
def test_loss_weights_ranks_the_five_methods_and_chooses_grid_points_on_val(pool):
    root, args, _ = pool
    _study(["name=loss_weights", *args, "loss_weights.grid={balancer.weights.gh:[1,10]}", "loss_weights.warmup_batches=2",
            "loss_weights.balancers=[famo,upgrad]", f"study_dir={root / 'lw'}"])
    lw = _report(root / "lw")
    # the default weights are stl_vs_mtl's joint network, and the grid point gh=1 is it too
    assert len(lw["launched"]) == 6 and lw["failed"] == []
    methods = lw["methods"]
    assert list(methods) == ["Fixed (default weights)", "Fixed (balanced)", "Fixed (grid search)", "Adaptive (Kendall)",
                             "Adaptive + grid search", "FAMO", "UPGrad (features)"]
    assert "balancer=upgrad" in lw["networks_jobs"]["UPGrad (features)"]["overrides"]
    assert lw["balanced_weights"] == pytest.approx({t: 1 / v for t, v in lw["initial_losses"].items()})
    for m in ("Fixed (grid search)", "Adaptive + grid search"):
        cands = methods[m]["candidates"]
        assert set(cands) == {"gh1", "gh10"}
        assert methods[m]["chosen"] == max(cands, key=lambda p: cands[p]["val_score"])
    assert methods["Fixed (grid search)"]["candidates"]["gh1"]["jobs"] == lw["networks_jobs"]["Fixed (default weights)"]["jobs"]
    for task, key in lw["metrics"].items():
        higher = task != "gh"
        vals = {m: methods[m]["results"][task][key]["mean"] for m in methods}
        best = (max if higher else min)(vals, key=vals.get)
        assert methods[best]["ranks"][task] == min(methods[m]["ranks"][task] for m in methods)
        assert sum(methods[m]["ranks"][task] for m in methods) == pytest.approx(28)  # ranks 1..7, ties shared
    for m in methods.values():
        assert m["average_rank"] == pytest.approx(sum(m["ranks"].values()) / len(m["ranks"]))
    assert "| average rank |" in (root / "lw" / "report.md").read_text()
    # the paper's claim: Kendall against the best fixed weighting of each task (one seed: within 1 % or better)
    (claim,) = lw["claims"]
    fixed, bad = ["Fixed (default weights)", "Fixed (balanced)", "Fixed (grid search)"], []
    for task, key in lw["metrics"].items():
        higher = task != "gh"
        best = (max if higher else min)(methods[m]["results"][task][key]["mean"] for m in fixed)
        rel = (methods["Adaptive (Kendall)"]["results"][task][key]["mean"] - best) / abs(best) * 100 * (1 if higher else -1)
        assert f"{task.upper()} {rel:+.1f} % against" in claim["ours"]
        bad += [task.upper()] if rel < -1 else []
    assert claim["verdict"] == ("agrees" if not bad else f"disagrees on {', '.join(bad)}")


def test_seed_spread_verdicts_and_the_loss_weights_comparisons_on_hand_made_results():
    """verdict: better / worse only beyond the two stds added; Kendall judged against the best fixed
    weighting per task; the methods beyond the spread of the default weights."""
    from mtlfw.heads.base import Headline
    from mtlfw.studies.loss_weights import LossWeights
    from mtlfw.studies.training import agrees, verdict

    def r(fg, gh, std=0.01):
        return {"fg": {"ap": {"mean": fg, "std": std, "n": 2}}, "gh": {"rmse": {"mean": gh, "std": std, "n": 2}}}

    cols = {"fg": Headline("ap", "AP"), "gh": Headline("rmse", "RMSE", higher=False)}
    assert verdict(r(0.90, 0.1), r(0.88, 0.1), "fg", cols["fg"]) == "within noise"  # 0.02 <= 0.01 + 0.01
    assert verdict(r(0.90, 0.1), r(0.87, 0.1), "fg", cols["fg"]) == "better"
    assert verdict(r(0.90, 0.10), r(0.90, 0.07), "gh", cols["gh"]) == "worse"  # a larger error
    assert agrees(-0.9, "worse") and not agrees(-1.1, "worse") and agrees(-5.0, "within noise")
    results = {"Fixed (default weights)": r(0.90, 0.10), "Fixed (balanced)": r(0.95, 0.125), "Fixed (grid search)": r(0.90, 0.075),
               "Adaptive (Kendall)": r(0.94, 0.081), "Adaptive + grid search": None, "DWA": r(0.80, 0.05)}
    study = LossWeights.__new__(LossWeights)
    (claim,) = study.claims(results, cols)
    # FG: 0.94 against balanced's 0.95 is -1.1 % but within the spread; GH: 0.081 against grid search's 0.075
    assert claim[1] == ("FG -1.1 % against Fixed (balanced) (within noise); "
                        "GH -8.0 % against Fixed (grid search) (within noise)")
    assert claim[2] == "agrees"
    results["Adaptive (Kendall)"] = r(0.90, 0.081, std=0.001)
    assert study.claims(results, cols)[0][2] == "disagrees on FG"
    rows = {m: (better, worse) for m, better, worse in study.beyond_noise(results, cols)}
    assert rows["Fixed (balanced)"] == ("FG +5.6 %", "GH -25.0 %") and rows["DWA"] == ("GH +50.0 %", "FG -11.1 %")
    assert rows["Fixed (grid search)"] == ("GH +25.0 %", "-") and "Adaptive + grid search" not in rows


def test_efficiency_claims_are_judged_against_the_papers_ratios():
    from mtlfw.studies.efficiency import claim_verdict

    assert claim_verdict(2.3, 2.0) == "agrees" and claim_verdict(2.0, 2.0) == "agrees"
    assert claim_verdict(3.4, 6.0) == "agrees in direction, smaller"
    assert claim_verdict(0.9, 2.0) == "disagrees"


def test_a_difference_is_within_noise_until_it_exceeds_the_seed_spreads():
    from mtlfw.heads.base import Headline
    from mtlfw.studies.stl_vs_mtl import verdict

    ap, rmse = Headline("ap"), Headline("rmse", higher=False)

    def res(key, mean, std, n=2):
        return {"t": {key: {"mean": mean, "std": std, "n": n}}}

    assert verdict(res("ap", 0.90, 0.01), res("ap", 0.92, 0.01), "t", ap) == "within noise"  # 0.02 <= 0.01 + 0.01
    assert verdict(res("ap", 0.90, 0.01), res("ap", 0.93, 0.01), "t", ap) == "worse"
    assert verdict(res("ap", 0.95, 0.0), res("ap", 0.93, 0.01), "t", ap) == "better"
    assert verdict(res("rmse", 0.05, 0.001), res("rmse", 0.07, 0.001), "t", rmse) == "better"
    assert verdict(res("ap", 0.9, 0.0, 1), res("ap", 0.8, 0.0, 1), "t", ap) == "one seed"
    assert verdict(None, res("ap", 0.8, 0.0), "t", ap) == "-"


def test_gradient_conflict_statistics_by_hand():
    import torch

    from mtlfw.studies.gradients import conflict_stats, cosine

    t = torch.tensor
    assert cosine([t([1.0, 0.0]), t([2.0])], [t([1.0, 0.0]), t([2.0])]) == pytest.approx(1.0)
    s = conflict_stats({"a": [t([1.0, 0.0])], "b": [t([0.0, 2.0])], "c": [t([-1.0, 0.0])]})
    assert s["pairs"] == pytest.approx({"a-b": 0.0, "a-c": -1.0, "b-c": 0.0})
    # a against b + c = (-1, 2): cos = -1 / sqrt(5); b's rest a + c is zero: no direction (nan)
    assert s["vs_rest"]["a"] == pytest.approx(-1 / 5**0.5) and s["vs_rest"]["b"] != s["vs_rest"]["b"]
    assert s["norm_share"] == pytest.approx({"a": 0.5, "b": 1.0, "c": 0.5})  # of the sum (0, 2)


@pytest.mark.slow
def test_the_gradients_study_measures_the_joint_networks_task_gradients(pool):
    root, args, _ = pool
    _study(["name=gradients", *args, "gradients.batches=2", f"study_dir={root / 'gr'}"])
    gr = _report(root / "gr")
    assert gr["launched"] == []  # the FG+GH network is stl_vs_mtl's
    a = gr["summary"]["all shared"]
    assert a["batches"] == 2 and set(a["vs_rest"]) == {"fg", "gh"}
    # two tasks: each one's "rest" is the other, so both cosines are the pair's
    assert a["vs_rest"]["fg"] == pytest.approx(a["vs_rest"]["gh"]) == pytest.approx(a["pairs"]["fg-gh"])
    assert -1 <= a["pairs"]["fg-gh"] <= 1 and 0 < a["norm_share"]["fg"] and 0 < a["norm_share"]["gh"]
    stages = [s for s in gr["summary"] if s != "all shared"]
    assert "conv1" in stages and "| FG |" in (root / "gr" / "report.md").read_text()



@pytest.mark.slow
def test_a_job_trained_with_settings_that_changed_since_is_trained_again(pool, capsys):
    """A finished job whose stored config is not what its overrides compose to now (as after a
    default changed) does not count: the next study trains it afresh, saying what differed, and
    its new config is today's."""
    from omegaconf import OmegaConf

    from mtlfw.studies.base import compose_train

    root, args, _ = pool
    job = _report(root / "stl")["networks_jobs"]["STL FG"]["jobs"][0]
    stored = root / "jobs" / job / ".hydra" / "config.yaml"
    cfg = OmegaConf.load(stored)
    overrides = OmegaConf.load(stored.with_name("overrides.yaml"))
    lr = float(cfg.optim.lr)
    cfg.optim.lr = lr * 2  # what the default was when it was trained, say
    OmegaConf.save(cfg, stored)
    _study(["name=stl_vs_mtl", *args, f"study_dir={root / 'changed'}"])
    report = _report(root / "changed")
    assert report["launched"] == [job] and report["failed"] == []
    said = capsys.readouterr().out
    assert f"study: job {job} was trained with other settings than its overrides give now (optim.lr: {lr * 2} -> {lr})" in said
    retrained = OmegaConf.load(stored)
    assert OmegaConf.to_container(retrained) == OmegaConf.to_container(compose_train(list(overrides)))
    _study(["name=stl_vs_mtl", *args, f"study_dir={root / 'again'}"])
    assert _report(root / "again")["launched"] == []


def test_the_density_claim_ranks_tasks_by_the_share_of_their_score_they_keep():
    from mtlfw.heads.base import Headline
    from mtlfw.studies.density import Density, retained

    assert retained(0.8, 0.6, True) == pytest.approx(0.75) and retained(10.0, 20.0, False) == pytest.approx(0.5)
    assert retained(0.0, 0.5, True) is None and retained(None, 0.5, True) is None
    cols = {"fg": Headline("ap"), "da": Headline("ap"), "gc": Headline("ap"), "gh": Headline("rmse", higher=False)}

    def res(fg, da, gc, gh):
        return {t: {c.key: {"mean": v, "std": 0.0, "n": 2}} for (t, c), v in zip(cols.items(), (fg, da, gc, gh))}

    full = res(0.99, 0.97, 1.0, 12.0)
    axes = {"beams": ("beams kept", [64, 8], [full, res(0.64, 0.88, 0.998, 31.0)]),  # DA 0.91, GC 1.0 lead
            "drop": ("points dropped (%)", [0.0, 90.0], [full, res(0.95, 0.5, 0.99, 13.0)])}  # DA keeps 0.52
    rows, shares = Density.claims(None, axes, cols)
    assert shares["beams"]["gh"] == pytest.approx(12 / 31) and shares["drop"]["da"] == pytest.approx(0.5 / 0.97)
    assert [r[2] for r in rows] == ["agrees", "partly"]
    assert rows[0][0] == "DA/GC the most robust at beams kept = 8" and rows[0][1].startswith("share of the full-density "
                                                                                          "score kept: GC 1.00, DA 0.91")


def test_balanced_weights_ranks_and_seed_aggregation_by_hand():
    from mtlfw.studies.loss_weights import balanced_weights, ranks
    from mtlfw.studies.training import aggregate, fmt_stat

    assert balanced_weights({"fg": 0.5, "gh": 4.0, "od": 2.0}) == {"fg": 2.0, "gh": 0.25, "od": 0.5}
    with pytest.raises(ValueError, match="positive finite initial losses"):
        balanced_weights({"fg": 0.0})
    assert ranks([0.9, 0.7, None, 0.9], higher=True) == [1.5, 3, None, 1.5]
    assert ranks([10.0, 5.0, 7.0], higher=False) == [3, 1, 2]
    agg = aggregate([{"gh": {"rmse": 10.0}}, {"gh": {"rmse": 12.0}}, {"gh": {"rmse": 14.0}}])
    assert agg["gh"]["rmse"] == {"mean": 12.0, "std": 2.0, "n": 3}
    assert fmt_stat(agg["gh"]["rmse"]) == "12.000 ± 2.000"


def test_job_list_sweeper_rejects_bad_job_files(tmp_path):
    from hydra_plugins.mtlfw_job_list import read_jobs

    f = tmp_path / "jobs.json"
    for jobs, message in (([{"name": "a b", "overrides": []}], "not folder names"),
                          ([{"name": "a", "overrides": []}, {"name": "a", "overrides": []}], "more than once"),
                          ({"name": "a"}, "expected")):
        f.write_text(json.dumps(jobs))
        with pytest.raises(ValueError, match=message):
            read_jobs(f)


@pytest.mark.slow
def test_a_multirun_that_cannot_start_its_jobs_is_reported_with_its_message(tmp_path, cache_dir):
    # a job whose config does not compose stops the whole multirun before any job runs; the
    # command writes its report, then exits non-zero naming the failed job (it had exited 0)
    res = _run(["stl_vs_mtl", *TINY, "tasks=[gh]", "+single.gh=['no_such_key=1']", f"data.cache_dir={cache_dir}",
                f"jobs_dir={tmp_path / 'jobs'}", f"study_dir={tmp_path / 'out'}"], module="mtlfw.study", ok=False)
    report = _report(tmp_path / "out")
    assert res.returncode != 0
    assert f"study stl_vs_mtl: 1 job(s) failed: {report['failed'][0]['job']}" in res.stderr, res.stderr[-2000:]
    assert [f["network"] for f in report["failed"]] == ["STL GH"]
    error = report["failed"][0]["error"]
    assert "the multirun exited with code 1" in error and "no_such_key" in error and "multirun-" in error
    log = next((tmp_path / "jobs").glob("multirun-*.log")).read_text()
    assert "no_such_key" in log


@pytest.mark.slow
def test_the_pool_waits_for_a_job_another_live_process_trains(tmp_path, capsys):
    """A job folder locked by another live process (a second study's multirun): the pool waits
    for it, naming the holder, instead of deleting or retraining the folder under it."""
    import subprocess
    import sys

    from conftest import REPO, app_env

    from mtlfw.studies.training import Job, JobPool

    pool = JobPool(tmp_path / "jobs")
    job = Job("fg", ("+task=fg",))
    folder = pool.folder(job)
    code = ("import sys, time; from mtlfw import run_lock; "
            "run_lock.acquire(sys.argv[1]); print('held', flush=True); time.sleep(5)")
    holder = subprocess.Popen([sys.executable, "-c", code, str(folder)], cwd=REPO, env=app_env(), stdout=subprocess.PIPE,
                              text=True)
    assert holder.stdout.readline().strip() == "held"
    assert pool.held(job)["pid"] == holder.pid
    pool.wait_for([job], poll_s=0.1)
    # returned only once the holder let go (its lock goes at its exit, a moment before the process ends)
    assert pool.held(job) is None and holder.wait(timeout=30) == 0
    assert f"job {job.name} is being trained by pid {holder.pid} on " in capsys.readouterr().out
    assert pool.held(job) is None


def test_the_cpu_preset_trains_every_network_on_the_default_runs_schedule_with_two_seeds():
    from hydra import compose, initialize_config_module

    from mtlfw.studies.base import compose_train

    with initialize_config_module("mtlfw.conf", version_base="1.3"):
        study = compose("study", overrides=["name=stl_vs_mtl", "preset=cpu"])
        default = compose_train(["+task=all"])
        job = compose_train(["+task=all", *study.preset.overrides, *study.preset.train])
    assert study.preset.name == "cpu" and study.seeds == 2
    for key in ("trainer.max_epochs", "data.train_frames", "data.gt_sampling", "optim", "model", "od_head"):
        assert OmegaConf.select(job, key) == OmegaConf.select(default, key), key
    assert default.trainer.max_epochs == 6 and default.data.train_frames == 96
