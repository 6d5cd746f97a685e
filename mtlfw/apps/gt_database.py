"""The ground-truth sampling database of a data set's training split:

    python -m mtlfw.gt_database data=synthetic
    python -m mtlfw.gt_database data=av2 data.root=/data/av2 +rebuild=true

Cuts every object with at least ``data.gt_sampling.min_points`` points (default 5) out of the
training frames, with its points' labels, and caches it where training with
``data.gt_sampling={sample: {...}}`` reads it (it is built there on first use otherwise).
"""

from __future__ import annotations

import hydra
import numpy as np
from omegaconf import DictConfig, OmegaConf

from mtlfw.apps.common import build_datamodule, startup


@hydra.main(version_base="1.3", config_path="../conf", config_name="train")
def _main(cfg: DictConfig) -> None:
    from mtlfw.data.gt_database import database_for

    startup(cfg.get("plugins") or [])
    data = OmegaConf.to_container(cfg.data, resolve=True)
    gts = data.pop("gt_sampling", None) or {}
    dm = build_datamodule(data)
    min_points = int(gts.get("min_points", 5))
    where = gts.get("database", "default")
    path, db = database_for(dm.train_set, min_points, path=None if where in (None, "default") else where,
                            rebuild=bool(cfg.get("rebuild")))
    counts = np.bincount(db.attributes["gt_object"], minlength=db.boxes.shape[0]) if db.boxes.shape[0] else np.zeros(0)
    print(f"ground-truth database of {dm.description}: {db.boxes.shape[0]} objects (>= {min_points} points) from "
          f"{db.meta.get('frames')} frames, labels {sorted(db.labels)}")
    for ci, c in enumerate(db.class_names):
        sel = db.box_labels == ci
        if sel.any():
            print(f"  {c}: {int(sel.sum())} objects, median {int(np.median(counts[sel]))} points")
    print(f"wrote {path}")


def main() -> None:
    _main()


if __name__ == "__main__":
    main()
