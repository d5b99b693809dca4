"""University-1652 readers and the k-times satellite sampler.

Training items are keyed by :class:`TrainSample` ``(index, seed)``: the seed
alone decides the drone image and both augmentations, so the batches do not
depend on the number of DataLoader workers and an epoch can be replayed
exactly from ``(sampler seed, epoch)``.
"""

from __future__ import annotations

import operator
import re
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from torch.utils.data import Dataset, Sampler

from model.errors import DatasetError
from model.images import IMAGE_SUFFIXES, is_image_name, open_rgb
from model.transforms import IMAGENET_MEAN, IMAGENET_STD, Augment, EvalTransform, TrainTransform, Triple

TEST_SPLITS = ("query_drone", "gallery_satellite", "query_satellite", "gallery_drone")

TrainImageTransform = Callable[[Image.Image, torch.Generator], torch.Tensor]
EvalImageTransform = Callable[[Image.Image], torch.Tensor]

_BUILDING_ID = re.compile(r"[0-9]+")


@dataclass(frozen=True)
class TrainSample:
    """Sampler key: building ``index`` plus the ``seed`` of this draw."""

    index: int
    seed: int


# --------------------------------------------------------------------------- files


def _list_images(folder: Path) -> list[Path]:
    """Image files in ``folder`` (by extension, any case; no dot-files), sorted by name."""
    images = (p for p in folder.iterdir() if is_image_name(p.name) and p.is_file())
    return sorted(images, key=lambda p: p.name)


def _class_folders(folder: Path) -> list[Path]:
    """Sub-folders of ``folder`` (one per building), sorted by name."""
    return sorted(
        (p for p in folder.iterdir() if p.is_dir() and not p.name.startswith(".")),
        key=lambda p: p.name,
    )


def _require_dir(path: Path, root: Path, expected: str) -> Path:
    if not path.is_dir():
        raise DatasetError(f"University-1652 root {root}: missing folder {path} ({expected})")
    return path


def _require_root(root: Path, expected: str) -> None:
    if not root.is_dir():
        raise DatasetError(f"University-1652 root {root}: not a directory ({expected})")


# --------------------------------------------------------------------------- train


def _train_folder(root: Path) -> Path:
    """``root/train``, or ``root`` itself when it already is the train folder."""
    _require_root(root, "expected a folder containing train/satellite and train/drone")
    if not (root / "train").is_dir() and (root / "satellite").is_dir():
        return root
    return root / "train"


def _satellite_image(folder: Path) -> Path:
    images = _list_images(folder)
    if len(images) != 1:
        found = ", ".join(p.name for p in images) or "none"
        raise DatasetError(
            f"{folder}: expected exactly one satellite image "
            f"({'/'.join(sorted(IMAGE_SUFFIXES))}), found {found}"
        )
    return images[0]


def _drone_images(folder: Path, satellite_folder: Path) -> list[Path]:
    if not folder.is_dir():
        raise DatasetError(
            f"{folder}: missing drone folder for building {folder.name} "
            f"(it has a satellite folder {satellite_folder})"
        )
    images = _list_images(folder)
    if not images:
        raise DatasetError(f"{folder}: no drone images (expected e.g. image-01.jpeg)")
    return images


def _pair_views(satellite_root: Path, drone_root: Path) -> tuple[list[str], list[Path], list[list[Path]]]:
    """Match satellite and drone building folders; both views are mandatory."""
    classes = [p.name for p in _class_folders(satellite_root)]
    if not classes:
        raise DatasetError(f"{satellite_root}: no building folders (expected e.g. 0001/0001.jpg)")
    orphans = sorted({p.name for p in _class_folders(drone_root)} - set(classes))
    if orphans:
        raise DatasetError(
            f"{drone_root / orphans[0]}: drone folder without satellite folder "
            f"{satellite_root / orphans[0]} ({len(orphans)} such building(s))"
        )
    satellites = [_satellite_image(satellite_root / c) for c in classes]
    drones = [_drone_images(drone_root / c, satellite_root / c) for c in classes]
    return classes, satellites, drones


class University1652Train(Dataset):
    """One item per building: (augmented satellite, one random drone view, label).

    Labels are the positions of the sorted ``train/satellite`` folder names.
    Optional views (``street``, ``google``) are neither required nor read.
    """

    def __init__(
        self,
        root: str | Path,
        size: int = 256,
        satellite_transform: TrainImageTransform | None = None,
        drone_transform: TrainImageTransform | None = None,
        pad: int = 0,
        color_jitter: float = 0.0,
        mean: Triple = IMAGENET_MEAN,
        std: Triple = IMAGENET_STD,
        augment: Augment | None = None,
    ) -> None:
        self.root = Path(root)
        train = _train_folder(self.root)
        satellite_root = _require_dir(
            train / "satellite",
            self.root,
            "expected one sub-folder per building with its satellite image",
        )
        drone_root = _require_dir(
            train / "drone",
            self.root,
            "expected one sub-folder per building with its drone images",
        )
        self.classes, self.satellite_paths, self.drone_paths = _pair_views(satellite_root, drone_root)
        self.num_classes = len(self.classes)
        make = partial(
            TrainTransform, size, pad=pad, color_jitter=color_jitter, mean=mean, std=std, augment=augment
        )
        self.satellite_transform = satellite_transform or make("satellite")
        self.drone_transform = drone_transform or make("drone")

    def __len__(self) -> int:
        return self.num_classes

    def __getitem__(self, key: TrainSample | int) -> tuple[torch.Tensor, torch.Tensor, int]:
        """Load a pair; a plain int ``i`` means ``TrainSample(i, seed=i)``."""
        if not isinstance(key, TrainSample):
            index = operator.index(key)
            key = TrainSample(index, index)
        if not 0 <= key.index < self.num_classes:
            raise IndexError(f"building index {key.index} out of range [0, {self.num_classes})")
        # Fixed draw order (drone choice, satellite aug, drone aug) keeps a
        # seed's result stable.
        generator = torch.Generator().manual_seed(key.seed)
        drones = self.drone_paths[key.index]
        drone_path = drones[int(torch.randint(len(drones), (), generator=generator))]
        satellite = self.satellite_transform(open_rgb(self.satellite_paths[key.index]), generator)
        drone = self.drone_transform(open_rgb(drone_path), generator)
        return satellite, drone, key.index


# --------------------------------------------------------------------------- sampler


class SatelliteRepeatSampler(Sampler[TrainSample]):
    """k-times satellite sampling: shuffled buildings, each repeated k times in a row.

    Every copy gets its own seed, so it is re-augmented and paired with another
    random drone image. One epoch has ``num_classes * repeats`` items before
    sharding; use ``DataLoader(drop_last=True)`` to drop the incomplete batch.
    For distributed training all ranks build the same order, truncate it to a
    multiple of ``num_replicas`` and rank ``r`` takes positions r, r+R, ...
    """

    def __init__(
        self,
        num_classes: int,
        repeats: int = 3,
        seed: int = 0,
        shuffle: bool = True,
        num_replicas: int = 1,
        rank: int = 0,
    ) -> None:
        super().__init__()
        if num_classes < 1 or repeats < 1 or num_replicas < 1:
            raise ValueError(
                f"need num_classes, repeats, num_replicas >= 1; "
                f"got {num_classes=}, {repeats=}, {num_replicas=}"
            )
        if not 0 <= rank < num_replicas:
            raise ValueError(f"rank must be in [0, {num_replicas}), got {rank}")
        self.num_classes = num_classes
        self.repeats = repeats
        self.seed = seed
        self.shuffle = shuffle
        self.num_replicas = num_replicas
        self.rank = rank
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        if epoch < 0:
            raise ValueError(f"epoch must be >= 0, got {epoch}")
        self.epoch = epoch

    def epoch_order(self) -> list[TrainSample]:
        """The full (unsharded) order of the current epoch; same on every rank."""
        # Wrap to the 64-bit range torch accepts for any user seed.
        mixed = (self.seed * 1_000_003 + self.epoch) % (1 << 64)
        generator = torch.Generator().manual_seed(mixed)
        indices = self.building_order(generator).repeat_interleave(self.repeats).tolist()
        seeds = torch.randint(0, 2**63 - 1, (len(indices),), generator=generator, dtype=torch.int64).tolist()
        return [TrainSample(i, s) for i, s in zip(indices, seeds, strict=True)]

    def building_order(self, generator: torch.Generator) -> torch.Tensor:
        """The epoch's order of buildings (each then repeated k times in a row)."""
        if self.shuffle:
            return torch.randperm(self.num_classes, generator=generator)
        return torch.arange(self.num_classes)

    def __iter__(self) -> Iterator[TrainSample]:
        order = self.epoch_order()
        usable = len(order) - len(order) % self.num_replicas
        return iter(order[self.rank : usable : self.num_replicas])

    def __len__(self) -> int:
        return self.num_classes * self.repeats // self.num_replicas

    def state_dict(self) -> dict[str, int]:
        return {"epoch": self.epoch, "seed": self.seed, "repeats": self.repeats}

    def load_state_dict(self, state: Mapping[str, int]) -> None:
        """Adopt a checkpoint's epoch, seed and repeats (the checkpoint wins)."""
        missing = {"epoch", "seed", "repeats"} - set(state)
        if missing:
            raise KeyError(f"sampler state lacks {sorted(missing)}")
        if int(state["repeats"]) < 1:
            raise ValueError(f"repeats must be >= 1, got {state['repeats']}")
        self.set_epoch(int(state["epoch"]))
        self.seed = int(state["seed"])
        self.repeats = int(state["repeats"])


class GeoNeighbourSampler(SatelliteRepeatSampler):
    """k-times satellite sampling with geographic hard negatives: the epoch is a sequence of neighbourhoods,
    each `group` places near each other (a random unused place and its nearest unused places), so that one
    batch holds nearby places, the hardest negatives of a real gallery.

    Positions are (lat, lon) per building. Everything else is SatelliteRepeatSampler's: same epoch length,
    per-copy seeds, one order per (seed, epoch) on every rank and the strided shards. Use
    `group = batch_size * num_replicas // repeats`: a global batch of the DataLoader then covers about one
    neighbourhood, and rank r's share of it holds nearby places too.
    """

    def __init__(self, positions: np.ndarray, group: int, repeats: int = 3, seed: int = 0,
                 num_replicas: int = 1, rank: int = 0) -> None:  # fmt: skip
        positions = np.asarray(positions, dtype=np.float64)
        if positions.ndim != 2 or positions.shape[1] != 2:
            raise ValueError(f"positions must be [num_classes, 2] (lat, lon), got shape {positions.shape}")
        if group < 1:
            raise ValueError(f"group must be >= 1, got {group}")
        super().__init__(len(positions), repeats, seed, True, num_replicas, rank)
        self.group = group
        # Local metres (equirectangular about the mean latitude): exact enough to rank neighbours.
        lat0 = np.radians(positions[:, 0].mean())
        self.metres = np.radians(positions) * 6_371_000.0 * np.array([1.0, np.cos(lat0)])

    def building_order(self, generator: torch.Generator) -> torch.Tensor:
        seeds = torch.randperm(self.num_classes, generator=generator).tolist()
        unused = np.ones(self.num_classes, dtype=bool)
        order: list[int] = []
        for start in seeds:  # one vectorised distance pass per neighbourhood, not per place
            if not unused[start]:
                continue
            distance = np.linalg.norm(self.metres - self.metres[start], axis=1)
            distance[~unused] = np.inf
            take = min(self.group, int(unused.sum()))
            members = np.argpartition(distance, take - 1)[:take] if take < len(distance) else np.arange(take)
            unused[members] = False
            order += members.tolist()
        return torch.tensor(order, dtype=torch.int64)


# --------------------------------------------------------------------------- test


def _test_split_folder(root: Path, split: str) -> Path:
    """Find ``split`` under ``root/test`` or directly under ``root``."""
    if split not in TEST_SPLITS:
        raise DatasetError(f"unknown University-1652 test split {split!r}; valid: {', '.join(TEST_SPLITS)}")
    _require_root(root, "expected the dataset root or its test/ folder")
    candidates = (root / "test" / split, root / split)
    for folder in candidates:
        if folder.is_dir():
            return folder
    raise DatasetError(
        f"University-1652 root {root}: missing folder {candidates[0]} "
        f"(or {candidates[1]} when the root is the test/ folder itself)"
    )


def _building_label(folder: Path) -> int:
    if not _BUILDING_ID.fullmatch(folder.name):
        raise DatasetError(f"{folder}: folder name {folder.name!r} is not an integer building id (e.g. 0003)")
    return int(folder.name)


def _read_split(folder: Path) -> tuple[list[Path], list[int]]:
    paths: list[Path] = []
    labels: list[int] = []
    for building in _class_folders(folder):
        label = _building_label(building)
        images = _list_images(building)  # an empty folder adds no query or gallery item
        paths += images
        labels += [label] * len(images)
    if not paths:
        raise DatasetError(f"{folder}: empty split (expected building folders such as 0003/)")
    return paths, labels


class University1652Test(Dataset):
    """Images of one test split with label ``int(building folder)``."""

    def __init__(
        self,
        root: str | Path,
        split: str,
        size: int = 256,
        transform: EvalImageTransform | None = None,
    ) -> None:
        self.root = Path(root)
        self.split = split
        self.folder = _test_split_folder(self.root, split)
        self.paths, self.labels = _read_split(self.folder)
        self.transform = EvalTransform(size) if transform is None else transform

    def __len__(self) -> int:
        return len(self.paths)

    def __getitem__(self, index: int) -> tuple[torch.Tensor, int]:
        return self.transform(open_rgb(self.paths[index])), self.labels[index]
