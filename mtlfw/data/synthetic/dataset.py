"""The synthetic world as a map-style data set, with an on-disk frame cache."""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict
from functools import cached_property
from pathlib import Path

import numpy as np

from mtlfw.data.cache import FRAME_SUFFIX, cache_root, cached, load_frame, save_frame
from mtlfw.data.frame import Frame
from mtlfw.data.semantic import SYNTHETIC_CLASSES
from mtlfw.data.synthetic import LidarConfig, SpinningLidar, drive_poses, generate_frame, make_frame
from mtlfw.data.synthetic.world import World, WorldConfig

_SPLIT_OFFSET = {"train": 0, "val": 1_000_000, "test": 2_000_000}
CACHE_VERSION = 6  # 2: ring and material per point; 3: cars have a cabin; 4: boxes of objects reaching into range;
# 5: trucks, buses and pedestrians have a front; 6: parked vehicles face their side's traffic


def default_cache_dir() -> Path:
    return cache_root() / "synthetic"


def _cache_tag(**fields) -> str:
    """Names the frames these generation settings give (with the cache format's version)."""
    return hashlib.sha1(json.dumps({"v": CACHE_VERSION, **fields}, sort_keys=True).encode()).hexdigest()[:12]


def _cache_folder(cache_dir: str | Path | None, *parts: str) -> Path | None:
    """``cache_dir`` ("default": :func:`default_cache_dir`; None: no cache) / ``parts``."""
    if cache_dir is None:
        return None
    return Path(default_cache_dir() if cache_dir == "default" else cache_dir).joinpath(*parts)


class SyntheticDataset:
    """``num_frames`` frames, frame i of split s drawn from seed ``seed * 10^7 + offset(s) + i``
    (a fresh world each), so train/val/test never share a world. Frames are generated on
    first access and cached as ``.frame`` files under ``cache_dir`` (None: no cache)."""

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
        self.sem_classes = SYNTHETIC_CLASSES
        self.world_config = WorldConfig(**(world or {}))
        self.tag = _cache_tag(beams=beams, world=asdict(self.world_config))
        self.cache_dir = _cache_folder(cache_dir, self.tag)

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
        path = self.cache_dir / f"{seed}{FRAME_SUFFIX}" if self.cache_dir is not None else None
        return cached(path, lambda: generate_frame(seed, beams=self.beams, world_config=self.world_config))


class SyntheticDrive:
    """The frames of one drive through world ``seed`` (:func:`~mtlfw.data.synthetic.sequence`'s,
    frame for frame), as a cached map-style data set: a mapping drive, or a later visit
    (``session`` > 0) to localize. Each frame carries its pose (world_SE3_ego)."""

    def __init__(self, seed: int, num_frames: int, session: int = 0, speed: float = 8.0, dt: float = 0.1,
                 start: float = -20.0, lane: str = "right", weave: float = 0.0, t0: float = 0.0, beams: int = 64,
                 cache_dir: str | Path | None = "default", world: dict | None = None) -> None:
        if num_frames < 1:
            raise ValueError(f"SyntheticDrive num_frames must be >= 1, got {num_frames}")
        self.seed, self.num_frames, self.session = int(seed), int(num_frames), int(session)
        self.params = {"speed": float(speed), "dt": float(dt), "start": float(start), "lane": lane, "weave": float(weave)}
        self.t0, self.beams = float(t0), int(beams)
        self.world_config = WorldConfig(**(world or {}))
        self.tag = _cache_tag(beams=beams, world=asdict(self.world_config), seed=self.seed, session=self.session,
                              t0=self.t0, **self.params)
        self.cache_dir = _cache_folder(cache_dir, "drives", self.tag)

    # built on first use: a drive read from the cache needs neither
    @cached_property
    def world(self) -> World:
        return World(self.seed, self.world_config, session=self.session)

    @cached_property
    def poses(self) -> np.ndarray:
        """(num_frames, 3) ego x, y, yaw along the drive."""
        return drive_poses(self.world, self.num_frames, **self.params)

    def __len__(self) -> int:
        return self.num_frames

    def __getitem__(self, i: int) -> Frame:
        if not 0 <= i < self.num_frames:
            raise IndexError(f"SyntheticDrive index {i} out of range [0, {self.num_frames})")
        path = self.cache_dir / f"{i}{FRAME_SUFFIX}" if self.cache_dir is not None else None

        def make() -> Frame:
            lidar = SpinningLidar(LidarConfig(beams=self.beams))
            ego = tuple(float(v) for v in self.poses[i])
            return make_frame(self.world, lidar, ego, t=self.t0 + i * self.params["dt"],
                              seed=self.seed * 100003 + self.session * 7919 + i,
                              meta={"seed": self.seed, "session": self.session, "index": i})

        return cached(path, make)


__all__ = ["SyntheticDataset", "SyntheticDrive", "default_cache_dir", "load_frame", "save_frame"]
