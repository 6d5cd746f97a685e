"""Reading single LiDAR scans from files, for inference on data that is not a data set:
``.bin`` (float32 rows: KITTI's velodyne ``x, y, z, reflectance``, nuScenes' ``.pcd.bin``
``x, y, z, intensity, ring``), ``.npy`` (an (N, C) array), ``.feather`` (an Argoverse 2 sweep)
and ``.pcd`` (the Point Cloud Library's format, ascii / binary / binary_compressed, read with
``pypcd4``: ``pip install mtlfw[pcd]``).

Every reader returns float32 (N, 4) x, y, z, intensity on mtlfw's [0, 1] intensity scale
(``.npy``: the array's own columns, the model's layout), in the frame the file stores, moved up
by ``z_offset`` (KITTI's velodyne sits 1.73 m above the road that mtlfw's ego frame puts at
z = 0).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

#: the file kinds :func:`read_scan` reads, by suffix
SCAN_SUFFIXES = (".bin", ".npy", ".feather", ".pcd")
#: names a PCD file may give its intensity field
PCD_INTENSITY_FIELDS = ("intensity", "reflectance", "i", "remission")


@dataclass(frozen=True)
class ScanFormat:
    """How to read scan files. ``bin_columns``: float32 values per point of a ``.bin`` (KITTI 4;
    a nuScenes ``.pcd.bin`` is read as 5 whatever this says); ``intensity_scale``: what the
    file's intensity is multiplied by to reach [0, 1] (None: the format's known scale: 1 for
    KITTI ``.bin``, ``.npy`` and ``.pcd``, 1/255 for Argoverse 2 and nuScenes); ``z_offset``:
    metres added to z (1.73 for a KITTI velodyne scan)."""

    bin_columns: int = 4
    intensity_scale: float | None = None
    z_offset: float = 0.0

    def __post_init__(self) -> None:
        if self.bin_columns < 3:
            raise ValueError(f"scan.bin_columns must be 3 or more (x, y, z, ...), got {self.bin_columns}")


def scan_name(path: Path) -> str:
    """A scan's name without its suffixes (``000123.pcd.bin`` -> ``000123``)."""
    name = path.name
    for suffix in (".pcd.bin", *SCAN_SUFFIXES):
        if name.endswith(suffix):
            return name[: -len(suffix)]
    return path.stem


def list_scans(path: str | Path) -> list[Path]:
    """The scan files of a folder (sorted by name), or the one file ``path`` names; an error names
    the path and the suffixes read when there is none."""
    path = Path(path)
    if path.is_file():
        if not path.name.endswith(SCAN_SUFFIXES):
            raise ValueError(f"{path}: not a scan file this reader knows (suffixes {', '.join(SCAN_SUFFIXES)})")
        return [path]
    if not path.is_dir():
        raise FileNotFoundError(f"scan input {path} not found (expected a folder of scans or one scan file)")
    files = sorted(p for p in path.iterdir() if p.is_file() and p.name.endswith(SCAN_SUFFIXES))
    if not files:
        raise ValueError(f"{path} holds no scan file (suffixes {', '.join(SCAN_SUFFIXES)})")
    return files


def read_scan(path: str | Path, fmt: ScanFormat = ScanFormat(), features: int = 4) -> np.ndarray:
    """(N, ``features``) float32 points of one scan file: x, y, z, intensity (``features`` 3: no
    intensity; 5 or more: ``.npy`` only, its first columns). A file that cannot give them raises
    a ValueError naming it and what it holds."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"scan {path} not found")
    name = path.name
    if name.endswith(".npy"):
        return _finish(_read_npy(path, features), fmt, 1.0, features, path)
    if features > 4:
        raise ValueError(f"{path}: this model reads {features} values per point, but a {Path(name).suffix} scan gives "
                         "x, y, z, intensity; give it an .npy of the model's layout")
    if name.endswith(".pcd.bin"):  # nuScenes: x, y, z, intensity (0-255), ring
        pts, scale = _read_bin(path, 5), 1.0 / 255.0
    elif name.endswith(".bin"):
        pts, scale = _read_bin(path, fmt.bin_columns), 1.0
    elif name.endswith(".feather"):
        from mtlfw.data.av2 import read_lidar_sweep

        pts, scale = read_lidar_sweep(path), 1.0  # already on [0, 1]
    elif name.endswith(".pcd"):
        pts, scale = _read_pcd(path, features), 1.0
    else:
        raise ValueError(f"{path}: not a scan file this reader knows (suffixes {', '.join(SCAN_SUFFIXES)})")
    if pts.shape[1] < features:
        raise ValueError(f"{path}: holds {pts.shape[1]} values per point; this model reads {features}")
    return _finish(pts[:, :features], fmt, scale, features, path)


def _finish(pts: np.ndarray, fmt: ScanFormat, scale: float, features: int, path: Path) -> np.ndarray:
    pts = np.array(pts, dtype=np.float32, copy=True)
    if features >= 4:
        pts[:, 3] *= np.float32(fmt.intensity_scale if fmt.intensity_scale is not None else scale)
    if fmt.z_offset:
        pts[:, 2] += np.float32(fmt.z_offset)
    return pts


def _read_bin(path: Path, columns: int) -> np.ndarray:
    raw = np.fromfile(path, dtype=np.float32)
    if raw.size % columns:
        raise ValueError(f"{path}: {raw.size * 4} bytes is not a whole number of points of {columns} float32 values "
                         f"({columns * 4} bytes each); set scan.bin_columns to the file's values per point")
    return raw.reshape(-1, columns)


def _read_npy(path: Path, features: int) -> np.ndarray:
    try:
        arr = np.load(path, allow_pickle=False)
    except ValueError as e:  # object arrays need pickle: refused
        raise ValueError(f"{path}: not a plain numeric .npy array ({e}); save the points as an (N, C) float array") from None
    if arr.ndim != 2 or not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise ValueError(f"{path}: holds a {arr.dtype} array of shape {arr.shape}; expected an (N, C) numeric array of "
                         "x, y, z, intensity[, ...] per point")
    if arr.shape[1] < features:
        raise ValueError(f"{path}: holds {arr.shape[1]} values per point; this model reads {features}")
    return arr[:, :features]


def _read_pcd(path: Path, features: int) -> np.ndarray:
    try:
        from pypcd4 import PointCloud
    except ImportError:
        raise ImportError(f"{path}: reading .pcd files needs pypcd4 (pip install mtlfw[pcd])") from None
    try:
        pc = PointCloud.from_path(path)
    except Exception as e:  # noqa: BLE001 - a file pypcd4 cannot parse: say which and why
        raise ValueError(f"{path}: not a readable PCD file: {type(e).__name__}: {e}") from None
    fields = list(pc.fields)
    missing = [f for f in ("x", "y", "z") if f not in fields]
    if missing:
        raise ValueError(f"{path}: PCD fields {fields} lack {missing}")
    want = ["x", "y", "z"]
    if features >= 4:
        inten = next((f for f in PCD_INTENSITY_FIELDS if f in fields), None)
        if inten is None:
            raise ValueError(f"{path}: PCD fields {fields} have no intensity ({'/'.join(PCD_INTENSITY_FIELDS)}), "
                             "which this model reads")
        want.append(inten)
    return np.asarray(pc.numpy(want), dtype=np.float32)


def read_scans(paths: Iterable[Path], fmt: ScanFormat = ScanFormat(), features: int = 4):
    """(path, points) of each scan in turn (read as they are asked for)."""
    for p in paths:
        yield p, read_scan(p, fmt, features)
