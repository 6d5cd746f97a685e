"""LightningDataModule over any frame data set, registered in the dataset registry."""

from __future__ import annotations

from collections.abc import Sequence
from functools import partial
from pathlib import Path

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from mtlfw.data.batch import collate_frames
from mtlfw.data.labels import derive_labels
from mtlfw.data.transforms import FRONT_VIEW_RANGE, build_transforms
from mtlfw.ops import Voxelizer
from mtlfw.registry import DATASETS


class EpochSampler(Sampler):
    """Yields ``(index, epoch)``: the frame order of an epoch (shuffled when ``shuffle``) and the
    epoch's number, both a pure function of ``(seed, epoch)``. The epoch travels with each index
    to the data set (also into loader workers), so augmentation depends on nothing but the seed,
    the frame and the epoch, and a run resumed from a checkpoint sees the very frames and
    augmentations of the run it continues. ``weights``: per frame, the probability of drawing
    it (``data=mix``'s sampling weights): an epoch is then ``n`` draws with replacement."""

    def __init__(self, n: int, seed: int, shuffle: bool, weights: np.ndarray | None = None) -> None:
        self.n, self.seed, self.shuffle = n, int(seed), shuffle
        self.weights = None if weights is None else torch.as_tensor(np.asarray(weights, np.float64))
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return self.n

    def __iter__(self):
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + self.epoch)
        if self.weights is not None and self.n:
            order = torch.multinomial(self.weights, self.n, replacement=True, generator=g).tolist()
        elif self.shuffle:
            order = torch.randperm(self.n, generator=g).tolist()
        else:
            order = range(self.n)
        return iter([(i, self.epoch) for i in order])


class GroupedBatches(Sampler):
    """Batches of ``(index, 0)`` that never mix two groups (the data sets of a mix), in order:
    each validation batch belongs to one data set, so that its metrics go to that set's."""

    def __init__(self, groups: Sequence[range], batch_size: int) -> None:
        self.groups, self.batch_size = [g for g in groups if len(g)], int(batch_size)

    def __len__(self) -> int:
        return sum(-(-len(g) // self.batch_size) for g in self.groups)

    def __iter__(self):
        for g in self.groups:
            for start in range(0, len(g), self.batch_size):
                yield [(i, 0) for i in g[start:start + self.batch_size]]


class TransformedFrames(Dataset):
    """Frames of a data set with the labels the heads need derived (where the data set lacks
    them and their spec can derive them), then transformed (augmentation, range crop).

    Indexed by a frame index or by ``(index, epoch)`` (from :class:`EpochSampler`): the
    augmentation of frame i in epoch e is drawn from ``(seed, i, e)``, so it differs between
    epochs and is the same wherever and whenever it is computed."""

    def __init__(self, frames, transform, seed: int, augment: bool, labels: Sequence[str] = (),
                 point_features: int | None = None) -> None:
        self.frames, self.transform, self.seed, self.augment = frames, transform, seed, augment
        self.labels = tuple(labels)
        self.point_features = point_features

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, key):
        i, epoch = key if isinstance(key, tuple) else (key, 0)
        rng = np.random.default_rng([self.seed, int(i), int(epoch) if self.augment else 0])
        frame = self.frames[int(i)]
        if self.point_features is not None and frame.points.shape[1] != self.point_features:
            raise ValueError(f"{frame._where()}: its points have {frame.points.shape[1]} values each (x, y, z, ...), the "
                             f"model reads {self.point_features} (data.point_features)")
        return self.transform(derive_labels(frame, self.labels), rng)


class FrameDataModule(L.LightningDataModule):
    """Train/val loaders of frames, cropped (and augmented for training), voxelized in the collate;
    optionally a test split (``test_set``), held out from both, for reports that select on val.

    ``labels``: the labels the model's heads read; those a data set does not provide are
    derived by their :class:`~mtlfw.data.labels.LabelSpec` where it can (set by the train
    command from the model, or later with :meth:`request_labels`). ``density``: the evaluation
    frames (val, test) seen by a sparser sensor (:class:`~mtlfw.data.transforms.Sparsify`'s
    ``beams`` and ``drop``); training frames are never thinned.
    """

    def __init__(self, train_set, val_set, batch_size: int = 2, val_batch_size: int | None = None, num_workers: int = 0,
                 voxel_size: Sequence[float] = (0.1, 0.1, 0.1), point_cloud_range: Sequence[float] = FRONT_VIEW_RANGE,
                 max_voxels: int | None = None, max_points_per_voxel: int | None = None, augment: dict | bool = True,
                 seed: int = 0, labels: Sequence[str] = (), name: str = "data set", gt_sampling: dict | None = None,
                 min_box_points: int = 1, test_set=None, density: dict | None = None, frames_setting: str = "",
                 sem_classes: Sequence[str] | None = None, train_weights: np.ndarray | None = None,
                 point_features: int | None = None) -> None:
        """``frames_setting``: the settings that give a split its frames, for messages;
        ``sem_classes``: the semantic class list the config names (``data.sem_classes``), checked
        against the data set's own; ``train_weights``: per training frame, its probability of
        being drawn (None: every frame once per epoch); ``point_features``: the values per point
        the model reads (``data.point_features``: x, y, z, intensity[, time lag]), checked per frame."""
        super().__init__()
        self.name = name
        own = source_attr(train_set, "sem_classes")
        if sem_classes is not None and own is not None and tuple(sem_classes) != tuple(own):
            raise ValueError(f"{name}: data.sem_classes {list(sem_classes)} is not this data set's class list "
                             f"{list(own)} (its labels index that list; leave data.sem_classes as the data config sets it)")
        self.sem_classes = tuple(sem_classes) if sem_classes is not None else (tuple(own) if own is not None else None)
        self.frames_setting = frames_setting
        self.train_set, self.val_set, self.test_set = train_set, val_set, test_set
        self.batch_size = batch_size
        self.val_batch_size = val_batch_size or batch_size
        self.num_workers = num_workers
        self.point_cloud_range = tuple(point_cloud_range)
        self.voxel_size = tuple(float(v) for v in voxel_size)
        self.voxelizer = Voxelizer(voxel_size, point_cloud_range, max_voxels, max_points_per_voxel)
        aug = augment if isinstance(augment, dict) else ({} if augment else None)
        self.train_tf = build_transforms(point_cloud_range, aug is not None, **(aug or {}), min_box_points=min_box_points)
        self.gt_sampler = None
        if gt_sampling:  # pasted first, before the frame is flipped, turned and scaled (as OpenPCDet)
            self.gt_sampler = make_gt_sampler(train_set, gt_sampling)
            self.train_tf.transforms.insert(0, self.gt_sampler)
        self.val_tf = build_transforms(point_cloud_range, False, min_box_points=min_box_points, density=density)
        self.seed = seed
        self.point_features = point_features
        self._train = TransformedFrames(train_set, self.train_tf, seed, True, labels, point_features)
        self._val = TransformedFrames(val_set, self.val_tf, seed, False, labels, point_features)
        self._test = (TransformedFrames(test_set, self.val_tf, seed, False, labels, point_features)
                      if test_set is not None else None)
        self._train_sampler = EpochSampler(len(self._train), seed, shuffle=True, weights=train_weights)

    def check_fit(self) -> None:
        """Training needs training frames and validation frames (the checkpoint is chosen on
        them): none of either is an error naming the settings that give them."""
        hint = f" ({self.frames_setting})" if self.frames_setting else ""
        if len(self._train) == 0:
            raise ValueError(f"{self.description}: no training frame, nothing to train on{hint}")
        if len(self._val) == 0:
            raise ValueError(f"{self.description}: no validation frame, and the checkpoints are chosen on them{hint}")

    def request_labels(self, labels: Sequence[str]) -> None:
        """Derive these labels where a data set lacks them (the labels the model's heads read)."""
        for ds in (self._train, self._val, self._test):
            if ds is None:
                continue
            ds.labels = tuple(dict.fromkeys((*ds.labels, *labels)))

    def dataset(self, split: str) -> TransformedFrames:
        """The transformed frames of ``split`` ("train": augmented; "val", "test": cropped only)."""
        if split not in ("train", "val", "test"):
            raise ValueError(f"FrameDataModule.dataset: split must be 'train', 'val' or 'test', got {split!r}")
        if split == "test" and self._test is None:
            raise ValueError(f"{self.name} has no test split (synthetic: data.test_frames > 0; Argoverse 2: data.test_split)")
        return {"train": self._train, "val": self._val, "test": self._test}[split]

    @property
    def description(self) -> str:
        """What the data is, for messages: the data set, its size and the range."""
        test = f" / {len(self._test)} test" if self._test is not None else ""
        return (f"{self.name} ({len(self._train)} training / {len(self._val)} validation{test} frames, "
                f"point cloud range {list(self.point_cloud_range)})")

    def set_epoch(self, epoch: int) -> None:
        """The training epoch about to start: its frame order and augmentation follow from it
        (called by the LightningModule at every epoch start, also after a resume)."""
        self._train_sampler.set_epoch(epoch)

    def _loader(self, ds, batch_size, sampler):
        collate = partial(collate_frames, voxelizer=self.voxelizer)
        groups = source_attr(ds, "groups")
        if sampler is not None and not sampler.shuffle and groups is not None:  # evaluation of a mix: a set per batch
            return DataLoader(ds, batch_sampler=GroupedBatches([r for _, r in groups()], batch_size),
                              num_workers=self.num_workers, collate_fn=collate, persistent_workers=self.num_workers > 0)
        return DataLoader(ds, batch_size=batch_size, sampler=sampler, num_workers=self.num_workers, collate_fn=collate,
                          persistent_workers=self.num_workers > 0)

    def train_dataloader(self):
        if self.gt_sampler is not None:
            self.gt_sampler.database  # noqa: B018 - read or built here, once, before loader workers start
        return self._loader(self._train, self.batch_size, self._train_sampler)

    def val_dataloader(self):
        return self._loader(self._val, self.val_batch_size, EpochSampler(len(self._val), self.seed, False))

    def eval_dataloader(self, split: str = "val"):
        """The loader of an evaluation split, "val" or "test" (cropped, never augmented)."""
        if split not in ("val", "test"):
            raise ValueError(f"evaluation split must be 'val' or 'test', got {split!r}")
        ds = self.dataset(split)
        return self._loader(ds, self.val_batch_size, EpochSampler(len(ds), self.seed, False))


def make_gt_sampler(train_set, cfg: dict):
    """The ground-truth sampling transform of ``data.gt_sampling``: ``sample`` (class -> objects
    pasted per frame), ``min_points`` (objects with fewer are not in the database, default 5),
    ``database`` ("default": cached under the cache root per data set, or a path),
    ``ground_radius`` (metres)."""
    from mtlfw.data.gt_database import GTSampling, build_database, database_path

    unknown = sorted(set(cfg) - {"sample", "min_points", "database", "ground_radius", "ground_label"})
    if unknown:
        raise ValueError(f"data.gt_sampling: unknown key(s) {unknown}; known: sample, min_points, database, ground_radius, "
                         "ground_label")
    if not cfg.get("sample"):
        raise ValueError("data.gt_sampling needs `sample`: class -> objects pasted per frame, e.g. {VEHICLE: 15, PEDESTRIAN: 10}")
    min_points = int(cfg.get("min_points", 5))
    where = cfg.get("database", "default")
    path = database_path(train_set, min_points) if where in (None, "default") else Path(where)
    return GTSampling(path, dict(cfg["sample"]), cfg.get("ground_label", "gh"), float(cfg.get("ground_radius", 2.0)),
                      build=partial(build_database, train_set, min_points))


@DATASETS.register("synthetic")
def synthetic_datamodule(train_frames: int = 16, val_frames: int = 4, seed: int = 0, beams: int = 64,
                         cache_dir: str | None = "default", world: dict | None = None, test_frames: int = 0,
                         **kwargs) -> FrameDataModule:
    """Frames of fresh synthetic worlds; train, val and test (``test_frames``, 0: none) never share one."""
    from mtlfw.data.synthetic.dataset import SyntheticDataset

    return FrameDataModule(
        SyntheticDataset(train_frames, "train", seed, beams, cache_dir, world),
        SyntheticDataset(val_frames, "val", seed, beams, cache_dir, world),
        seed=seed, name="the synthetic data set", frames_setting="data.train_frames and data.val_frames set how many",
        test_set=SyntheticDataset(test_frames, "test", seed, beams, cache_dir, world) if test_frames else None, **kwargs,
    )


def source_attr(ds, name: str, default=None):
    """An attribute of a data set, also through ``Subset`` / ``TransformedFrames`` wrappers."""
    while not hasattr(ds, name):
        inner = next((getattr(ds, k) for k in ("dataset", "frames") if hasattr(ds, k)), None)
        if inner is None:
            return default
        ds = inner
    return getattr(ds, name)


def _first(ds, n: int | None):
    """``ds``, or its first ``n`` frames (None: all)."""
    from torch.utils.data import Subset

    return ds if n is None or n >= len(ds) else Subset(ds, range(n))


def _split_datamodule(make, splits, name: str, frames_setting: str, **kwargs) -> FrameDataModule:
    """The data module of a reader with named splits: ``make(split)`` reads one; ``splits``:
    (split, frames) for train, val and test (a test split of None: none), each cut to its first
    ``frames`` (None: all)."""
    (train, n_train), (val, n_val), (test, n_test) = splits
    return FrameDataModule(_first(make(train), n_train), _first(make(val), n_val), name=name,
                           frames_setting=frames_setting, test_set=_first(make(test), n_test) if test else None, **kwargs)


def _require_root(root, message: str) -> None:
    if root in (None, "", "???"):
        raise ValueError(message)


@DATASETS.register("av2")
def av2_datamodule(root: str | None = None, train_split: str | None = "val", val_split: str | None = "val",
                   class_map: dict | None = None, train_frames: int | None = None, val_frames: int | None = None,
                   cache_dir: str | None = "default", test_split: str | None = None, test_frames: int | None = None,
                   **kwargs) -> FrameDataModule:
    """Argoverse 2 sensor logs under ``root`` (``sensor/<split>/<log_id>/``, or one log folder);
    ``train_frames`` / ``val_frames`` keep only the first that many sweeps (None: all);
    ``cache_dir``: where sweeps with their derived labels are cached ("default", a path, or None);
    ``test_split`` / ``test_frames``: a held-out test split (None: none)."""
    from mtlfw.data.av2 import AV2Dataset

    _require_root(root, "data=av2 needs the folder of your Argoverse 2 sensor logs (sensor/<split>/<log_id>/, or one "
                        "log folder): data.root=/path/to/av2, or set MTLFW_AV2_ROOT")
    return _split_datamodule(lambda split: AV2Dataset(root, split, class_map, cache_dir),
                             [(train_split, train_frames), (val_split, val_frames), (test_split, test_frames)],
                             f"Argoverse 2 at {root}", "data.train_split / data.val_split name the splits, "
                             "data.train_frames / data.val_frames limit them", **kwargs)


@DATASETS.register("kitti")
def kitti_datamodule(root: str | None = None, train_split: str = "train", val_split: str = "val",
                     class_map: dict | None = None, train_frames: int | None = None, val_frames: int | None = None,
                     cache_dir: str | None = "default", sensor_height: float = 1.73, test_split: str | None = None,
                     test_frames: int | None = None, **kwargs) -> FrameDataModule:
    """KITTI 3D object detection under ``root`` (``training/{velodyne,label_2,calib}``, optional
    ``ImageSets/``): :class:`mtlfw.data.kitti.KITTIDataset` per split; ``train_frames`` /
    ``val_frames`` keep the first that many (None: all); ``sensor_height`` raises the velodyne
    frame onto the road (metres)."""
    from mtlfw.data.kitti import KITTIDataset

    _require_root(root, "data=kitti needs the folder of your KITTI object data (training/velodyne, training/label_2, "
                        "training/calib): data.root=/path/to/kitti, or set MTLFW_KITTI_ROOT")
    return _split_datamodule(lambda split: KITTIDataset(root, split, class_map, sensor_height, cache_dir),
                             [(train_split, train_frames), (val_split, val_frames), (test_split, test_frames)],
                             f"KITTI at {root}", "data.train_split / data.val_split name the splits "
                             "(ImageSets/<split>.txt; without it every fifth frame is val), data.train_frames / "
                             "data.val_frames limit them", **kwargs)


@DATASETS.register("semantickitti")
def semantickitti_datamodule(root: str | None = None, train_split="train", val_split="val", train_frames: int | None = None,
                             val_frames: int | None = None, cache_dir: str | None = "default", sensor_height: float = 1.73,
                             test_split=None, test_frames: int | None = None, **kwargs) -> FrameDataModule:
    """SemanticKITTI under ``root`` (``sequences/<NN>/{velodyne,labels}``):
    :class:`mtlfw.data.semantickitti.SemanticKITTIDataset` per split (a split name or a list of
    sequences); ``train_frames`` / ``val_frames`` keep the first that many (None: all)."""
    from mtlfw.data.semantickitti import SemanticKITTIDataset

    _require_root(root, "data=semantickitti needs the folder holding sequences/<NN>/velodyne and labels: "
                        "data.root=/path/to/semantickitti, or set MTLFW_SEMANTICKITTI_ROOT")
    return _split_datamodule(lambda split: SemanticKITTIDataset(root, split, sensor_height, cache_dir),
                             [(train_split, train_frames), (val_split, val_frames), (test_split, test_frames)],
                             f"SemanticKITTI at {root}", "data.train_split / data.val_split: train, val, test or a list "
                             "of sequences; data.train_frames / data.val_frames limit them", **kwargs)


@DATASETS.register("nuscenes")
def nuscenes_datamodule(root: str | None = None, version: str = "v1.0-trainval", train_split="train", val_split="val",
                        class_map: dict | None = None, sweeps: int = 0, lidarseg: str | bool = "auto",
                        train_frames: int | None = None, val_frames: int | None = None, cache_dir: str | None = "default",
                        test_split=None, test_frames: int | None = None, point_features: int = 5,
                        **kwargs) -> FrameDataModule:
    """nuScenes under ``root`` (``<version>/*.json``, ``samples/LIDAR_TOP``):
    :class:`mtlfw.data.nuscenes.NuScenesDataset` per split; ``sweeps``: previous sweeps merged
    into each keyframe; ``point_features`` must be 5 (x, y, z, intensity, time lag)."""
    from mtlfw.data.nuscenes import NuScenesDataset

    _require_root(root, "data=nuscenes needs the folder of your nuScenes data (<version>/*.json, samples/LIDAR_TOP): "
                        "data.root=/path/to/nuscenes, or set MTLFW_NUSCENES_ROOT")
    if int(point_features) != 5:
        raise ValueError(f"data=nuscenes: point_features={point_features}, but its points have 5 (x, y, z, intensity, "
                         "time lag)")
    return _split_datamodule(lambda split: NuScenesDataset(root, version, split, class_map, sweeps, cache_dir, lidarseg),
                             [(train_split, train_frames), (val_split, val_frames), (test_split, test_frames)],
                             f"nuScenes {version} at {root}", "data.train_split / data.val_split: official split names "
                             "or lists of scenes; data.train_frames / data.val_frames limit them",
                             point_features=point_features, **kwargs)


#: the data settings a mix gives every set it reads (the pipeline and the model's grid are one)
MIX_SHARED = ("point_features", "batch_size", "val_batch_size", "num_workers", "voxel_size", "point_cloud_range", "max_voxels",
              "max_points_per_voxel", "augment", "min_box_points", "density")


def set_config(name: str, spec: dict) -> dict:
    """The data config of one set of a mix: its data set's own config (``conf/data/<name>.yaml``,
    where mtlfw ships one) with ``spec``'s keys on top, resolved."""
    from importlib.resources import files

    from omegaconf import OmegaConf

    import mtlfw.resolvers  # noqa: F401  (the resolvers the data configs use)

    base = files("mtlfw.conf") / "data" / f"{name}.yaml"
    cfg = OmegaConf.load(str(base)) if base.is_file() else OmegaConf.create({"name": name})
    return OmegaConf.to_container(OmegaConf.merge(cfg, spec), resolve=True)  # type: ignore[return-value]


@DATASETS.register("mix")
def mix_datamodule(sets: dict | None = None, classes: Sequence[str] = ("VEHICLE", "PEDESTRIAN"),
                   sem_classes: Sequence[str] | None = None, seed: int = 0, gt_sampling: dict | None = None,
                   point_features: int = 4, **kwargs) -> FrameDataModule:
    """Frames of several data sets in one run (:class:`mtlfw.data.mix.MixedFrames`): ``sets``
    maps a set's name to its data config (``name``: the data set, default the key; ``weight``:
    its share of the training draws, default 1; any key of that data set's config, e.g.
    ``root``, ``train_frames``, ``class_map``); the pipeline and grid settings (voxel size,
    range, batch size, augmentation, ...) are the mix's. ``classes``: the run's box classes, onto
    which every set's ``class_map`` names its own; ``sem_classes``: the semantic class list of
    ``+task=sem`` (sets with another list give no ``sem``); ``point_features``: the columns
    of every point (sets with fewer get zeros: a time lag of 0 for a set without sweeps)."""
    from mtlfw.data.mix import MixedFrames

    if not sets:
        raise ValueError("data=mix needs data.sets: a set name -> its data config, e.g. {synthetic: {weight: 1}, "
                         "kitti: {root: /data/kitti, weight: 1}}")
    shared = {k: kwargs[k] for k in MIX_SHARED if k in kwargs}
    shared.pop("point_features", None)  # each set reads its own columns; the mix pads them
    parts: dict[str, list] = {"train": [], "val": [], "test": []}
    weights, own_sem, described = {}, {}, []
    for set_name, spec in sets.items():
        spec = dict(spec or {})
        weight = float(spec.pop("weight", 1.0))
        if weight < 0:
            raise ValueError(f"data.sets.{set_name}.weight must be >= 0, got {weight}")
        kind = str(spec.pop("name", set_name))
        cfg = {**set_config(kind, spec), **shared, "name": kind, "gt_sampling": None, "seed": seed}
        try:
            sub = DATASETS.build(cfg)
        except (TypeError, ValueError, FileNotFoundError) as e:
            raise type(e)(f"data.sets.{set_name} ({kind}): {e}") from e
        weights[set_name] = weight
        own_sem[set_name] = sub.sem_classes
        for split, ds in (("train", sub.train_set), ("val", sub.val_set), ("test", sub.test_set)):
            if ds is not None:
                parts[split].append((set_name, ds))
        described.append(f"{set_name}: {sub.name} x {weight:g}")

    def mixed(split):
        return MixedFrames(parts[split], classes, sem_classes, own_sem, point_features) if parts[split] else None

    train = mixed("train")
    return FrameDataModule(train, mixed("val"), test_set=mixed("test"), seed=seed, gt_sampling=gt_sampling,
                           name=f"a mix of {len(sets)} data sets ({'; '.join(described)})",
                           frames_setting="data.sets.<set>.train_frames / val_frames limit each set's",
                           sem_classes=sem_classes, train_weights=train.set_weights(weights), point_features=point_features,
                           **kwargs)
