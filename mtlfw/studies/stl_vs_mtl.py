"""The ``stl_vs_mtl`` study (the paper's Tables I-V): every task trained alone against all
tasks trained jointly, on the same held-out frames.

Single-task networks: UNet3D with one head (``single`` overrides for a task, by default
LidarBEV for OD); the multi-task network: UNet3D with every head (LidarMTL). Per task one table,
one row per network (mean ± std over seeds), the multi-task minus single-task difference, and
a predictor that learns nothing (the heads' baselines); parameters and inference FPS (eval
mode with decoding, timed in interleaved rounds on held-out frames) for every network.
"""

from __future__ import annotations

from mtlfw.studies.base import markdown_table, time_inference
from mtlfw.studies.training import (
    TrainingStudy,
    agrees,
    fmt_stat,
    mean_of,
    relative_change,
    stat_cell,
    verdict,
)


def time_networks(study: TrainingStudy, jobs: dict, frames: int, reps: int) -> dict[str, float]:
    """Milliseconds per frame of each network's inference (its first seed's best checkpoint),
    all timed in the same interleaved rounds on ``frames`` frames of the report's split."""
    from mtlfw.apps.common import inference_precision
    from mtlfw.apps.evaluate import load_run
    from mtlfw.data.batch import collate_frames

    precision = inference_precision(study.cfg)
    models, batches = {}, {}
    for name, job in jobs.items():
        if not study.pool.finished(job):
            continue
        module, dm = load_run(study.pool.folder(job) / "checkpoints" / "best.ckpt", plugins=list(study.cfg.get("plugins") or []))
        ds = dm.dataset(study.split)
        models[name] = module.model
        batches[name] = [collate_frames([ds[i]], dm.voxelizer) for i in range(min(frames, len(ds)))]
    if not models:
        return {}
    return {n: 1e3 * s for n, s in time_inference(models, batches, precision, reps).items()}


class STLvsMTL(TrainingStudy):
    name = "stl_vs_mtl"

    def claims(self, results: dict, params: dict, ms: dict, mtl: str) -> list[list[str]]:
        """The paper's claims, point by point, with our numbers: the multi-task network within 1 %
        of each single-task one on the task's first metric, and at a fraction of their cost."""
        rows = []
        for t in self.tasks:
            cols = self.columns(t)
            if not cols:
                continue
            c = cols[0]
            a, b = mean_of(results[mtl], t, c.key), mean_of(results[f"STL {t.upper()}"], t, c.key)
            if a is None or b is None:
                continue
            rel = (a - b) / abs(b) if b else float("nan")
            v = verdict(results[mtl], results[f"STL {t.upper()}"], t, c)
            word = ("agrees" if agrees(relative_change(a, b, c.higher), v) else "disagrees") + f" ({v})"
            rows.append([f"{t.upper()}: MTL within 1 % of STL ({c.label or c.key})",
                         f"MTL {a * c.scale:.3f}, STL {b * c.scale:.3f} ({100 * rel:+.1f} %)", word])
        singles = [n for n in params if n != mtl]
        if params.get(mtl) and all(params.get(n) for n in singles):
            total = sum(params[n] for n in singles)
            rows.append([f"one MTL network against {len(singles)} STL networks: parameters",
                         f"{params[mtl] / 1e6:.2f} M against {total / 1e6:.2f} M ({params[mtl] / total:.2f}x)",
                         "agrees" if params[mtl] < total / 2 else "disagrees"])
        if ms.get(mtl) and all(ms.get(n) for n in singles):
            total = sum(ms[n] for n in singles)
            rows.append([f"one MTL network against {len(singles)} STL networks: inference time per frame",
                         f"{ms[mtl]:.0f} ms against {total:.0f} ms ({ms[mtl] / total:.2f}x; the paper: about 1/6)",
                         "agrees" if ms[mtl] < total / 2 else "disagrees"])
        return rows

    def run(self) -> dict:
        cfg = self.cfg.stl_vs_mtl
        networks = {f"STL {t.upper()}": self.network([t]) for t in self.tasks}
        mtl = "MTL (all tasks)" if len(self.tasks) > 1 else None
        if mtl:
            networks[mtl] = self.network(self.tasks)
        self.train(networks)
        results = {n: self.results(jobs) for n, jobs in networks.items()}
        params = {n: (self.pool.record(jobs[0]) or {}).get("parameters") for n, jobs in networks.items()}
        ms = time_networks(self, {n: jobs[0] for n, jobs in networks.items()}, int(cfg.timing_frames), int(cfg.reps))
        seeds = f"mean ± std over {self.seeds} seeds" if self.seeds > 1 else "one seed"
        intro = (f"# Single-task against multi-task networks\n\nEvery task trained alone, and all {len(self.tasks)} "
                 f"jointly; metrics on the {self.split} split ({seeds}); FPS: eval-mode inference with decoding on this "
                 f"machine ({self.cfg.precision}). MTL − STL is the difference of the values: positive is better for AP, "
                 "IoU and accuracy, worse for RMSE and MAE.\n")
        tables, md = {}, [intro]
        for t in self.tasks:
            single = f"STL {t.upper()}"
            cols = self.columns(t)
            if not cols:
                continue
            rows, json_rows = [], []
            for n in ([single, mtl] if mtl else [single]):
                fps = f"{1e3 / ms[n]:.2f}" if n in ms else "-"
                p = f"{params[n] / 1e6:.2f}" if params.get(n) else "-"
                rows.append([n, p, fps, *(stat_cell(results[n], t, c) for c in cols)])
                json_rows.append({"network": n, "parameters": params.get(n), "ms_per_frame": ms.get(n),
                                  "metrics": {c.key: (results[n] or {}).get(t, {}).get(c.key) for c in cols}})
            if mtl:
                diff, verdicts = {}, {}
                for c in cols:
                    a, b = mean_of(results[mtl], t, c.key), mean_of(results[single], t, c.key)
                    diff[c.key] = None if a is None or b is None else a - b
                    verdicts[c.key] = verdict(results[mtl], results[single], t, c)
                rows.append(["MTL − STL", "", "", *("-" if diff[c.key] is None else
                                                     f"{diff[c.key] * c.scale:+.3f} ({verdicts[c.key]})" for c in cols)])
                json_rows.append({"network": "MTL - STL", "metrics": diff, "verdicts": verdicts})
            base_src = results[mtl] if mtl and results[mtl] else results[single]
            if any(c.baseline for c in cols):
                rows.append(["learns nothing", "", "", *(fmt_stat((base_src or {}).get(t, {}).get(c.baseline), c.scale) if c.baseline
                                                         else "" for c in cols)])
            tables[t] = {"columns": [vars(c) for c in cols], "rows": json_rows}
            md.append(f"## {t.upper()}\n\n" + markdown_table(["network", "parameters (M)", "FPS", *(c.label for c in cols)], rows)
                      + "\n")
        claims = self.claims(results, params, ms, mtl) if mtl else []
        if claims:
            md.append("## The paper's claims beside ours\n\n" + markdown_table(["claim", "ours", "verdict"], claims) + "\n\n"
                      "Within noise: the difference is no larger than the two networks' seed spreads added (mean ± std "
                      "intervals that overlap); beyond it, the sign decides.\n")
        report = {"tables": tables, "claims": [dict(zip(("claim", "ours", "verdict"), c, strict=True)) for c in claims],
                  "networks": {n: {"parameters": params[n], "ms_per_frame": ms.get(n), "results": results[n]}
                               for n in networks}}
        self.write_training_report(report, "\n".join(md), networks)
        return report
