"""LightningDataModule over any frame data set, registered in the dataset registry."""

from __future__ import annotations

from collections.abc import Sequence
from functools import partial

import lightning as L
import numpy as np
from torch.utils.data import DataLoader, Dataset

from mtlfw.data.batch import collate_frames
from mtlfw.data.labels import derive_labels
from mtlfw.data.transforms import FRONT_VIEW_RANGE, build_transforms
from mtlfw.ops import Voxelizer
from mtlfw.registry import DATASETS


class TransformedFrames(Dataset):
    """Frames of a data set with the labels the heads need derived (where the data set lacks
    them and their spec can derive them), then transformed (augmentation, range crop)."""

    def __init__(self, frames, transform, seed: int, augment: bool, labels: Sequence[str] = ()) -> None:
        self.frames, self.transform, self.seed, self.augment = frames, transform, seed, augment
        self.labels = tuple(labels)
        self.calls = 0

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i: int):
        # augmentation differs on every visit of a frame but is reproducible from the seed
        # (the visit counter lives in the worker that serves it)
        rng = np.random.default_rng([self.seed, i, self.calls if self.augment else 0])
        self.calls += 1
        return self.transform(derive_labels(self.frames[i], self.labels), rng)


class FrameDataModule(L.LightningDataModule):
    """Train/val loaders of frames, cropped (and augmented for training), voxelized in the collate.

    ``labels``: the labels the model's heads read; those a data set does not provide are
    derived by their :class:`~mtlfw.data.labels.LabelSpec` where it can (set by the train
    command from the model, or later with :meth:`request_labels`).
    """

    def __init__(self, train_set, val_set, batch_size: int = 2, val_batch_size: int | None = None, num_workers: int = 0,
                 voxel_size: Sequence[float] = (0.1, 0.1, 0.1), point_cloud_range: Sequence[float] = FRONT_VIEW_RANGE,
                 max_voxels: int | None = None, max_points_per_voxel: int | None = None, augment: dict | bool = True,
                 seed: int = 0, labels: Sequence[str] = ()) -> None:
        super().__init__()
        self.train_set, self.val_set = train_set, val_set
        self.batch_size = batch_size
        self.val_batch_size = val_batch_size or batch_size
        self.num_workers = num_workers
        self.point_cloud_range = tuple(point_cloud_range)
        self.voxelizer = Voxelizer(voxel_size, point_cloud_range, max_voxels, max_points_per_voxel)
        aug = augment if isinstance(augment, dict) else ({} if augment else None)
        self.train_tf = build_transforms(point_cloud_range, aug is not None, **(aug or {}))
        self.val_tf = build_transforms(point_cloud_range, False)
        self.seed = seed
        self._train = TransformedFrames(train_set, self.train_tf, seed, True, labels)
        self._val = TransformedFrames(val_set, self.val_tf, seed, False, labels)

    def request_labels(self, labels: Sequence[str]) -> None:
        """Derive these labels where a data set lacks them (the labels the model's heads read)."""
        for ds in (self._train, self._val):
            ds.labels = tuple(dict.fromkeys((*ds.labels, *labels)))

    def dataset(self, split: str) -> TransformedFrames:
        """The transformed frames of ``split`` ("train": augmented; "val": cropped only)."""
        if split not in ("train", "val"):
            raise ValueError(f"FrameDataModule.dataset: split must be 'train' or 'val', got {split!r}")
        return self._train if split == "train" else self._val

    def _loader(self, ds, batch_size, shuffle):
        return DataLoader(ds, batch_size=batch_size, shuffle=shuffle, num_workers=self.num_workers,
                          collate_fn=partial(collate_frames, voxelizer=self.voxelizer),
                          persistent_workers=self.num_workers > 0)

    def train_dataloader(self):
        return self._loader(self._train, self.batch_size, True)

    def val_dataloader(self):
        return self._loader(self._val, self.val_batch_size, False)


@DATASETS.register("synthetic")
def synthetic_datamodule(train_frames: int = 16, val_frames: int = 4, seed: int = 0, beams: int = 64,
                         cache_dir: str | None = "default", world: dict | None = None, **kwargs) -> FrameDataModule:
    from mtlfw.data.synthetic.dataset import SyntheticDataset

    return FrameDataModule(
        SyntheticDataset(train_frames, "train", seed, beams, cache_dir, world),
        SyntheticDataset(val_frames, "val", seed, beams, cache_dir, world),
        seed=seed, **kwargs,
    )


@DATASETS.register("av2")
def av2_datamodule(root: str, train_split: str | None = "val", val_split: str | None = "val",
                   class_map: dict | None = None, train_frames: int | None = None, val_frames: int | None = None,
                   **kwargs) -> FrameDataModule:
    """Argoverse 2 sensor logs under ``root`` (``sensor/<split>/<log_id>/``, or one log folder);
    ``train_frames`` / ``val_frames`` keep only the first that many sweeps (None: all)."""
    from torch.utils.data import Subset

    from mtlfw.data.av2 import AV2Dataset

    def limit(ds, n):
        return ds if n is None or n >= len(ds) else Subset(ds, range(n))

    return FrameDataModule(limit(AV2Dataset(root, train_split, class_map), train_frames),
                           limit(AV2Dataset(root, val_split, class_map), val_frames), **kwargs)
