"""The ``efficiency`` study (the paper's Fig. 4 and 5): model size and inference speed against
the number of tasks, a chain of single-task networks against one multi-task network.

Tasks join in the paper's order (OD, FG, IP, DA, GC, GH). The single-task networks are
LidarBEV for OD and UNet3D with one point-wise head for the others; the chain for n tasks is
the first n of them, run one after the other (sizes and times add up). The multi-task network
for n >= 2 tasks is UNet3D with the first n heads (at six: LidarMTL); for one task it is that
task's single-task network. Size: MB of fp32 parameters
(the counts of ``python -m mtlfw.params``); speed: frames per second of eval-mode inference
with decoding on held-out frames, every network timed in the same interleaved rounds
(:func:`mtlfw.timing.interleaved`, as the model benchmark). Nothing is trained.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from mtlfw.studies.base import Study, compose_train, line_plot, markdown_table, time_inference

PAPER_ORDER = ("od", "fg", "ip", "da", "gc", "gh")
#: the paper's figures at six tasks: the one network against the chain of six
PAPER_CLAIMS = {"size_ratio": 2.0, "speed_ratio": 6.0}


def claim_verdict(ours: float, paper: float) -> str:
    """A ratio of the chain over the one network against the paper's: "agrees" where ours is at
    least the paper's, "agrees in direction, smaller" where the one network still wins (> 1),
    "disagrees" where it does not."""
    if ours >= paper:
        return "agrees"
    return "agrees in direction, smaller" if ours > 1.0 else "disagrees"


def single_task(task: str) -> list[str]:
    return ["+task=od", "model=lidarbev"] if task == "od" else [f"+task={task}"]


def multi_task(tasks: Sequence[str]) -> list[str]:
    return [f"+task=[{','.join(tasks)}]"]


class Efficiency(Study):
    name = "efficiency"

    def run(self) -> dict:
        from mtlfw.apps.common import build_datamodule, inference_precision
        from mtlfw.apps.params import count
        from mtlfw.data.batch import collate_frames
        from mtlfw.model import MultiTaskModel

        cfg = self.cfg.efficiency
        tasks = list(cfg.tasks)
        unknown = sorted(set(tasks) - set(PAPER_ORDER))
        if unknown:
            raise SystemExit(f"study efficiency: efficiency.tasks has unknown task(s) {unknown}; known: {list(PAPER_ORDER)}")
        precision = inference_precision(self.cfg)
        nets = {f"single {t}": single_task(t) for t in tasks}
        # one task: the multi-task network is that task's single-task network
        nets.update({f"multi {n}": multi_task(tasks[:n]) for n in range(2, len(tasks) + 1)})
        models, batches, params = {}, {}, {}
        for key, overrides in nets.items():
            tc = compose_train([*overrides, *self.network_overrides()])
            torch.manual_seed(0)
            model = MultiTaskModel(self.container(tc.model.backbone), self.container(tc.heads)).eval()
            dm = build_datamodule(tc)
            frames = [dm.dataset("val")[i] for i in range(min(int(cfg.frames), len(dm.dataset("val"))))]
            if not frames:
                raise SystemExit(f"study efficiency: {dm.description} has no validation frames to time")
            models[key], batches[key], params[key] = model, [collate_frames([f], dm.voxelizer) for f in frames], count(model)

        per_frame = time_inference(models, batches, precision, int(cfg.reps))
        mb = {k: 4 * params[k] / 2**20 for k in nets}
        rows = []
        for n in range(1, len(tasks) + 1):
            singles = [f"single {t}" for t in tasks[:n]]
            chain_mb, chain_s = sum(mb[s] for s in singles), sum(per_frame[s] for s in singles)
            multi = f"multi {n}" if n > 1 else singles[0]
            rows.append({"tasks": n, "task_names": tasks[:n], "chain_parameters": sum(params[s] for s in singles),
                         "multi_parameters": params[multi], "chain_mb": chain_mb, "multi_mb": mb[multi],
                         "size_ratio": chain_mb / mb[multi], "chain_fps": 1.0 / chain_s, "multi_fps": 1.0 / per_frame[multi],
                         "speed_ratio": chain_s / per_frame[multi]})
        networks = {k: {"overrides": nets[k], "parameters": params[k], "mb": mb[k], "ms_per_frame": 1e3 * per_frame[k]}
                    for k in nets}
        report = {"rows": rows, "networks": networks, "precision": precision, "frames": len(next(iter(batches.values()))),
                  "reps": int(cfg.reps), "paper": "at six tasks the multi-task network is 2x smaller and 6x faster"}
        table = markdown_table(
            ["tasks", "added", "chain (MB)", "one network (MB)", "smaller by", "chain (FPS)", "one network (FPS)", "faster by"],
            [[r["tasks"], r["task_names"][-1].upper(), f"{r['chain_mb']:.1f}", f"{r['multi_mb']:.1f}", f"{r['size_ratio']:.2f}x",
              f"{r['chain_fps']:.2f}", f"{r['multi_fps']:.2f}", f"{r['speed_ratio']:.2f}x"] for r in rows])
        last = rows[-1]
        md = (f"# Efficiency: single-task networks against one multi-task network\n\n"
              f"Tasks in the paper's order ({', '.join(t.upper() for t in tasks)}); size = MB of fp32 parameters; speed = "
              f"frames per second of inference with decoding ({precision}, {report['frames']} held-out frame(s), median of "
              f"{report['reps']} interleaved rounds, this machine). The paper: {report['paper']}; here at "
              f"{last['tasks']} tasks: {last['size_ratio']:.2f}x smaller and {last['speed_ratio']:.2f}x faster.\n\n"
              f"{table}\n\nPlots: size.png, fps.png.\n")
        if last["tasks"] == 6:  # the paper's claim is at six tasks
            claims = [[f"one network {paper:g}x {what}", f"{last[key]:.2f}x", claim_verdict(last[key], paper)]
                      for key, what, paper in (("size_ratio", "smaller", PAPER_CLAIMS["size_ratio"]),
                                               ("speed_ratio", "faster", PAPER_CLAIMS["speed_ratio"]))]
            report["claims"] = [{"claim": c, "ours": o, "verdict": v} for c, o, v in claims]
            md += "\n## The paper's claims beside ours (six tasks)\n\n" + markdown_table(["claim", "ours", "verdict"], claims) + "\n"
        xs = [r["tasks"] for r in rows]
        line_plot(self.out / "size.png", xs, {"single-task networks (chain)": [r["chain_mb"] for r in rows],
                                              "one multi-task network": [r["multi_mb"] for r in rows]},
                  "number of tasks", "model size (MB, fp32 parameters)", "Model size against the number of tasks")
        line_plot(self.out / "fps.png", xs, {"single-task networks (chain)": [r["chain_fps"] for r in rows],
                                             "one multi-task network": [r["multi_fps"] for r in rows]},
                  "number of tasks", "inference speed (frames per second)", "Inference speed against the number of tasks")
        self.write(report, md)
        return report
