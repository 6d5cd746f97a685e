"""The ``density`` study (the paper's Fig. 7): the jointly trained network evaluated on sparser
inputs: beams kept (by ring, every k-th by elevation, as a lower-resolution sensor sees the
scene) and points dropped at random; every task's headline metric against density.

Training frames are as recorded; only the evaluated frames are thinned (``data.density``).
"""

from __future__ import annotations

from mtlfw.studies.base import markdown_table, panel_plot
from mtlfw.studies.training import TrainingStudy, fmt_stat, mean_of


def retained(full: float | None, thinned: float | None, higher: bool) -> float | None:
    """The share of its full-density score a task keeps on thinned input: thinned / full for a
    score (AP), full / thinned for an error (RMSE); 1 keeps it all."""
    if full is None or thinned is None or full <= 0 or thinned <= 0:
        return None
    return thinned / full if higher else full / thinned


#: the tasks the paper finds the most robust to sparse input (the road: drivable area, ground)
ROAD = ("da", "gc")


class Density(TrainingStudy):
    name = "density"

    def claims(self, axes: dict[str, tuple[str, list, list]], cols: dict) -> tuple[list[list[str]], dict]:
        """The paper's claim, per thinning axis, at its sparsest setting: the road tasks (DA, GC)
        keep the largest share of their full-density score. Returns the rows and, per axis, every
        task's share."""
        rows, shares = [], {}
        for axis, (label, values, results) in axes.items():
            share = {t: retained(mean_of(results[0], t, c.key), mean_of(results[-1], t, c.key), c.higher)
                     for t, c in cols.items()}
            share = {t: v for t, v in share.items() if v is not None}
            shares[axis] = share
            road = [t for t in ROAD if t in share]
            if not road or len(share) <= len(road):
                continue
            ranked = sorted(share, key=share.get, reverse=True)
            top = set(ranked[: len(road)])
            ours = ", ".join(f"{t.upper()} {share[t]:.2f}" for t in ranked)
            word = "agrees" if top == set(road) else (
                "partly" if top & set(road) else "disagrees")
            rows.append([f"{'/'.join(t.upper() for t in road)} the most robust at {label} = {values[-1]:g}",
                         f"share of the full-density score kept: {ours}", word])
        return rows, shares

    def run(self) -> dict:
        cfg = self.cfg.density
        net = "MTL (all tasks)"
        networks = {net: self.network(self.tasks)}
        self.train(networks)
        jobs = networks[net]
        axes = {"beams": ("beams kept", [int(b) for b in cfg.beams], lambda b: {"density": {"beams": b}}),
                "drop": ("points dropped (%)", [float(d) for d in cfg.drop], lambda d: {"density": {"drop": d}})}
        intro = (f"# Metrics against input density\n\nThe {len(self.tasks)}-task network evaluated on the {self.split} "
                 "split thinned: beams kept by ring (every k-th by elevation), and points dropped at random.\n")
        report, md = {"axes": {}}, [intro]
        evaluated, cols = {}, {}
        for axis, (xlabel, values, data) in axes.items():
            results = [self.results(jobs, data(v)) for v in values]
            cols = {t: self.columns(t)[0] for t in self.tasks if self.columns(t)}  # known once results are
            evaluated[axis] = (xlabel, [v * 100 if axis == "drop" else v for v in values], results)
            xs = [v * 100 if axis == "drop" else v for v in values]
            rows = [[f"{x:g}", *(fmt_stat((r or {}).get(t, {}).get(c.key), c.scale) for t, c in cols.items())]
                    for x, r in zip(xs, results)]
            md.append(f"## {xlabel}\n\n" + markdown_table([xlabel, *(f"{t.upper()} {c.label}" for t, c in cols.items())], rows)
                      + "\n")
            report["axes"][axis] = {"values": values, "metrics": {t: c.key for t, c in cols.items()},
                                    "results": [{t: (r or {}).get(t, {}).get(c.key) for t, c in cols.items()} for r in results]}
            panel_plot(self.out / f"density_{axis}.png", xs,
                       {t.upper(): (c.label, [mean_of(r, t, c.key) for r in results]) for t, c in cols.items()},
                       xlabel, f"Metrics against {xlabel}")
        md.append("Plots: density_beams.png, density_drop.png.\n")
        claims, shares = self.claims(evaluated, cols)
        report["retained"] = shares
        if claims:
            md.append("## The paper's claims beside ours\n\n" + markdown_table(["claim", "ours", "verdict"], claims)
                      + "\n\nShare kept: the sparsest setting's mean over the full-density mean for a score (AP), the "
                      "inverse for an error (RMSE), so 1 keeps it all; scores and errors shrink differently, so the "
                      "ranking across kinds of metric is a rough one.\n")
        self.write_training_report(report, "\n".join(md), networks)
        return report
