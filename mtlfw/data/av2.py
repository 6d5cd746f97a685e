"""Argoverse 2 sensor-log reader."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def read_feather(path: str | Path, columns: list[str] | None = None) -> dict[str, np.ndarray]:
    """Read a feather file into a dict of numpy columns; names the file and missing columns."""
    from pyarrow import feather

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"Argoverse 2: expected a feather file at {path}")
    try:
        table = feather.read_table(path)
    except Exception as e:
        raise ValueError(f"Argoverse 2: {path} is not a readable feather file: {e}") from e
    names = table.schema.names
    if columns is not None:
        missing = [c for c in columns if c not in names]
        if missing:
            raise ValueError(f"Argoverse 2: {path} lacks column(s) {missing}; it has {names}")
    return {c: table.column(c).to_numpy() for c in (columns or names)}


def read_lidar_sweep(path: str | Path) -> np.ndarray:
    """(N, 4) float32 x, y, z, intensity of one sweep, in the ego-vehicle frame."""
    cols = read_feather(path, ["x", "y", "z", "intensity"])
    return np.stack([cols["x"], cols["y"], cols["z"], cols["intensity"]], axis=1).astype(np.float32)
