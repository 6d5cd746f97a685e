"""The synthetic world as a map-style data set, with an on-disk frame cache."""

from __future__ import annotations

import hashlib
import json
import os
import zipfile
from dataclasses import asdict
from pathlib import Path

import numpy as np

from mtlfw.data.frame import DEFAULT_CLASSES, Frame
from mtlfw.data.synthetic import generate_frame
from mtlfw.data.synthetic.world import WorldConfig

_SPLIT_OFFSET = {"train": 0, "val": 1_000_000, "test": 2_000_000}
CACHE_VERSION = 4  # 2: ring and material per point; 3: cars have a cabin; 4: boxes of objects reaching into range


def default_cache_dir() -> Path:
    return Path(os.environ.get("MTLFW_CACHE_DIR", Path.home() / ".cache" / "mtlfw")) / "synthetic"


class SyntheticDataset:
    """``num_frames`` frames, frame i of split s drawn from seed ``seed * 10^7 + offset(s) + i``
    (a fresh world each), so train/val/test never share a world. Frames are generated on
    first access and cached as ``.npz`` under ``cache_dir`` (None: no cache)."""

    def __init__(self, num_frames: int, split: str = "train", seed: int = 0, beams: int = 64,
                 cache_dir: str | Path | None = "default", world: dict | None = None) -> None:
        if split not in _SPLIT_OFFSET:
            raise ValueError(f"SyntheticDataset split must be one of {sorted(_SPLIT_OFFSET)}, got {split!r}")
        if num_frames < 0:
            raise ValueError(f"SyntheticDataset num_frames must be >= 0, got {num_frames}")
        self.num_frames = int(num_frames)
        self.split = split
        self.seed = int(seed)
        self.beams = int(beams)
        self.world_config = WorldConfig(**(world or {}))
        tag = json.dumps({"v": CACHE_VERSION, "beams": beams, "world": asdict(self.world_config)}, sort_keys=True)
        self.tag = hashlib.sha1(tag.encode()).hexdigest()[:12]
        if cache_dir == "default":
            cache_dir = default_cache_dir()
        self.cache_dir = Path(cache_dir) / self.tag if cache_dir is not None else None

    def frame_seed(self, i: int) -> int:
        return self.seed * 10_000_000 + _SPLIT_OFFSET[self.split] + i

    def __len__(self) -> int:
        return self.num_frames

    def __getitem__(self, i: int) -> Frame:
        if not 0 <= i < self.num_frames:
            raise IndexError(f"SyntheticDataset index {i} out of range [0, {self.num_frames})")
        seed = self.frame_seed(i)
        path = self.cache_dir / f"{seed}.npz" if self.cache_dir is not None else None
        if path is not None and path.exists():
            try:
                return load_frame(path)
            except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
                path.unlink(missing_ok=True)  # a torn or corrupt file: regenerate it
        if path is not None:
            remove_stale_temporaries(path.parent)
        frame = generate_frame(seed, beams=self.beams, world_config=self.world_config)
        if path is not None:
            save_frame(frame, path)
        return frame


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's live process
        return True
    return True


def remove_stale_temporaries(folder: Path) -> None:
    """Remove ``*.<pid>.tmp.npz`` files whose writer process no longer runs (a killed writer)."""
    for tmp in folder.glob("*.tmp.npz"):
        parts = tmp.name.split(".")
        try:
            pid = int(parts[-3])
        except (IndexError, ValueError):
            continue
        if pid != os.getpid() and not _pid_alive(pid):
            tmp.unlink(missing_ok=True)


def save_frame(frame: Frame, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {"points": frame.points, "boxes": frame.boxes, "box_labels": frame.box_labels}
    arrays.update({f"label_{k}": v for k, v in frame.labels.items()})
    arrays.update({f"attr_{k}": v for k, v in frame.attributes.items()})
    if frame.pose is not None:
        arrays["pose"] = frame.pose
    tmp = path.with_suffix(f".{os.getpid()}.tmp.npz")
    try:
        np.savez(tmp, meta=json.dumps(frame.meta), classes=json.dumps(list(frame.class_names)), **arrays)
        os.replace(tmp, path)
    except BaseException:  # a failed write (disk full) leaves no torn file behind
        tmp.unlink(missing_ok=True)
        raise


def load_frame(path: Path) -> Frame:
    with np.load(path) as z:
        labels = {k[6:]: z[k] for k in z.files if k.startswith("label_")}
        attributes = {k[5:]: z[k] for k in z.files if k.startswith("attr_")}
        return Frame(points=z["points"], boxes=z["boxes"], box_labels=z["box_labels"], labels=labels, attributes=attributes,
                     class_names=tuple(json.loads(str(z["classes"]))) if "classes" in z.files else DEFAULT_CLASSES,
                     pose=z["pose"] if "pose" in z.files else None, meta=json.loads(str(z["meta"])))
