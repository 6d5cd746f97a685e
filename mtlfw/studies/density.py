"""The ``density`` study (the paper's Fig. 7): the jointly trained network evaluated on sparser
inputs: beams kept (by ring, every k-th by elevation, as a lower-resolution sensor sees the
scene) and points dropped at random; every task's headline metric against density.

Training frames are as recorded; only the evaluated frames are thinned (``data.density``).
"""

from __future__ import annotations

from mtlfw.studies.base import markdown_table, panel_plot
from mtlfw.studies.training import TrainingStudy, fmt_stat, mean_of


class Density(TrainingStudy):
    name = "density"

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
        for axis, (xlabel, values, data) in axes.items():
            results = [self.results(jobs, data(v)) for v in values]
            cols = {t: self.columns(t)[0] for t in self.tasks if self.columns(t)}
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
        self.write_training_report(report, "\n".join(md), networks)
        return report
