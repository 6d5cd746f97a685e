"""The synthetic world as a map-style data set, with an on-disk frame cache."""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict
from pathlib import Path

from mtlfw.data.cache import cache_root, cached, load_frame, save_frame
from mtlfw.data.frame import Frame
from mtlfw.data.synthetic import generate_frame
from mtlfw.data.synthetic.world import WorldConfig

_SPLIT_OFFSET = {"train": 0, "val": 1_000_000, "test": 2_000_000}
CACHE_VERSION = 4  # 2: ring and material per point; 3: cars have a cabin; 4: boxes of objects reaching into range


def default_cache_dir() -> Path:
    return cache_root() / "synthetic"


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

    @property
    def identity(self) -> str:
        """Names these frames (the ground-truth database's cache key): world, beams, seed, split, count."""
        return f"synthetic:{self.tag}:seed={self.seed}:{self.split}:{self.num_frames}"

    def frame_seed(self, i: int) -> int:
        return self.seed * 10_000_000 + _SPLIT_OFFSET[self.split] + i

    def __len__(self) -> int:
        return self.num_frames

    def __getitem__(self, i: int) -> Frame:
        if not 0 <= i < self.num_frames:
            raise IndexError(f"SyntheticDataset index {i} out of range [0, {self.num_frames})")
        seed = self.frame_seed(i)
        path = self.cache_dir / f"{seed}.npz" if self.cache_dir is not None else None
        return cached(path, lambda: generate_frame(seed, beams=self.beams, world_config=self.world_config))


__all__ = ["SyntheticDataset", "default_cache_dir", "load_frame", "save_frame"]
