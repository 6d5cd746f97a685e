"""Statistics of a data set's frames."""

from __future__ import annotations

import numpy as np


def box_statistics(dataset, max_frames: int | None = None) -> dict[str, dict]:
    """Per class: mean box size (l, w, h), mean box-centre height z and the object count over
    the first ``max_frames`` frames of ``dataset`` (all when None)."""
    sums: dict[str, list] = {}
    n = len(dataset) if max_frames is None else min(len(dataset), max_frames)
    for i in range(n):
        f = dataset[i]
        for box, lab in zip(f.boxes, f.box_labels):
            sums.setdefault(f.class_names[int(lab)], []).append(box[[3, 4, 5, 2]])
    out = {}
    for c, rows in sums.items():
        a = np.asarray(rows, dtype=np.float64)
        m = a.mean(axis=0)
        out[c] = {"size": [round(float(v), 3) for v in m[:3]], "z": round(float(m[3]), 3), "count": len(a)}
    return out
