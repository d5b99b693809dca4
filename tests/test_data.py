"""Tests for model.data on a tiny University-1652-shaped tree (CPU)."""

from __future__ import annotations

import itertools
import pickle
import shutil
from pathlib import Path

import pytest
import torch
from PIL import Image
from torch.utils.data import DataLoader

from model.data import (
    TEST_SPLITS,
    DatasetError,
    SatelliteRepeatSampler,
    TrainSample,
    University1652Test,
    University1652Train,
)
from model.transforms import IMAGENET_MEAN, IMAGENET_STD

SIZE = 16
TRAIN_IDS = ("0001", "0002", "0005", "0010")
DRONES_PER_BUILDING = 3
TEST_IDS = ("0003", "0017", "0420")
# Well-separated solid colours so the loaded file can be told from a pixel;
# no black, which is also the fill colour of rotated corners.
PALETTE = [c for c in itertools.product((0, 128, 255), repeat=3) if any(c)]

Colour = tuple[int, int, int]


def _write(path: Path, colour: Colour) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.new("RGB", (20, 20), colour).save(path)


def _make_train(root: Path) -> dict[str, dict[str, object]]:
    """Write train/{satellite,drone,google}; return colours per building id."""
    colours = iter(PALETTE)
    layout: dict[str, dict[str, object]] = {}
    for building in TRAIN_IDS:
        satellite = next(colours)
        _write(root / "train" / "satellite" / building / f"{building}.jpg", satellite)
        drones = [next(colours) for _ in range(DRONES_PER_BUILDING)]
        for n, colour in enumerate(drones, start=1):
            _write(root / "train" / "drone" / building / f"image-{n:02d}.jpeg", colour)
        layout[building] = {"satellite": satellite, "drones": drones}
    (root / "train" / "google" / TRAIN_IDS[0]).mkdir(parents=True)  # empty, tolerated
    return layout


def _make_test(root: Path) -> dict[str, dict[str, list[Colour]]]:
    """Write test/<split>/<id>/...; return the colours per split and id, in file order."""
    colours = iter(reversed(PALETTE))
    layout: dict[str, dict[str, list[Colour]]] = {}
    for split in TEST_SPLITS:
        layout[split] = {}
        for building in TEST_IDS:
            names = [f"{building}.jpg"] if "satellite" in split else ["image-01.jpeg", "image-02.jpeg"]
            layout[split][building] = []
            for name in names:
                colour = next(colours)
                _write(root / "test" / split / building / name, colour)
                layout[split][building].append(colour)
    return layout


def _centre_colour(tensor: torch.Tensor) -> Colour:
    """Nearest palette colour of the centre pixel of a normalised CHW tensor."""
    mean, std = torch.tensor(IMAGENET_MEAN), torch.tensor(IMAGENET_STD)
    h, w = tensor.shape[1:]
    rgb = (tensor[:, h // 2, w // 2] * std + mean) * 255
    return min(PALETTE, key=lambda c: float(((torch.tensor(c) - rgb) ** 2).sum()))


@pytest.fixture
def train_root(tmp_path: Path) -> Path:
    _make_train(tmp_path)
    return tmp_path


@pytest.fixture
def test_root(tmp_path: Path) -> Path:
    _make_test(tmp_path)
    return tmp_path


# --------------------------------------------------------------------------- train dataset


def test_train_labels_sorted_and_contiguous(train_root: Path) -> None:
    dataset = University1652Train(train_root, size=SIZE)
    assert dataset.classes == sorted(TRAIN_IDS)
    assert dataset.num_classes == len(dataset) == len(TRAIN_IDS)
    labels = [dataset[i][2] for i in range(len(dataset))]
    assert labels == list(range(len(TRAIN_IDS)))
    assert [p.parent.name for p in dataset.satellite_paths] == list(TRAIN_IDS)
    assert all(len(paths) == DRONES_PER_BUILDING for paths in dataset.drone_paths)
    assert [p.name for p in dataset.drone_paths[0]] == [
        "image-01.jpeg",
        "image-02.jpeg",
        "image-03.jpeg",
    ]


def test_train_item_shapes_and_images(tmp_path: Path) -> None:
    layout = _make_train(tmp_path)
    dataset = University1652Train(tmp_path, size=SIZE)
    for index, building in enumerate(dataset.classes):
        satellite, drone, label = dataset[TrainSample(index, seed=11)]
        assert satellite.shape == drone.shape == (3, SIZE, SIZE)
        assert satellite.dtype == drone.dtype == torch.float32
        assert label == index
        assert _centre_colour(satellite) == layout[building]["satellite"]
        assert _centre_colour(drone) in layout[building]["drones"]


def test_drone_choice_depends_on_seed(tmp_path: Path) -> None:
    layout = _make_train(tmp_path)
    dataset = University1652Train(tmp_path, size=SIZE)
    chosen = [_centre_colour(dataset[TrainSample(2, seed)][1]) for seed in range(30)]
    assert set(chosen) <= set(layout[dataset.classes[2]]["drones"])  # type: ignore[arg-type]
    assert len(set(chosen)) == DRONES_PER_BUILDING
    again = [_centre_colour(dataset[TrainSample(2, seed)][1]) for seed in range(30)]
    assert chosen == again


def test_same_sample_same_tensors(train_root: Path) -> None:
    dataset = University1652Train(train_root, size=SIZE, pad=2, color_jitter=0.2)
    first, second = dataset[TrainSample(1, 42)], dataset[TrainSample(1, 42)]
    assert torch.equal(first[0], second[0])
    assert torch.equal(first[1], second[1])
    other = dataset[TrainSample(1, 43)]
    assert not torch.equal(first[0], other[0])


def test_int_key_means_seed_equal_index(train_root: Path) -> None:
    dataset = University1652Train(train_root, size=SIZE)
    by_int, by_sample = dataset[3], dataset[TrainSample(3, 3)]
    assert by_int[2] == 3
    assert torch.equal(by_int[0], by_sample[0])
    assert torch.equal(by_int[1], by_sample[1])
    with pytest.raises(IndexError):
        dataset[len(dataset)]


def test_custom_transforms_are_used(train_root: Path) -> None:
    calls: list[str] = []

    def satellite(image: Image.Image, generator: torch.Generator) -> torch.Tensor:
        calls.append("satellite")
        return torch.zeros(1)

    def drone(image: Image.Image, generator: torch.Generator) -> torch.Tensor:
        calls.append("drone")
        return torch.ones(1)

    dataset = University1652Train(train_root, satellite_transform=satellite, drone_transform=drone)
    sat, dro, _ = dataset[0]
    assert calls == ["satellite", "drone"]
    assert sat.item() == 0
    assert dro.item() == 1


def test_train_accepts_train_folder_as_root(train_root: Path) -> None:
    dataset = University1652Train(train_root / "train", size=SIZE)
    assert dataset.classes == sorted(TRAIN_IDS)


def test_optional_views_absent_ok(train_root: Path) -> None:
    shutil.rmtree(train_root / "train" / "google")
    assert not (train_root / "train" / "street").exists()
    assert University1652Train(train_root, size=SIZE).num_classes == len(TRAIN_IDS)


def test_extension_filter_is_case_insensitive(train_root: Path) -> None:
    folder = train_root / "train" / "drone" / TRAIN_IDS[0]
    (folder / "notes.txt").write_text("not an image")
    (folder / "._image-00.jpeg").write_bytes(b"mac resource fork")
    _write(folder / "image-04.PNG", (1, 2, 3))
    dataset = University1652Train(train_root, size=SIZE)
    names = [p.name for p in dataset.drone_paths[0]]
    assert names == ["image-01.jpeg", "image-02.jpeg", "image-03.jpeg", "image-04.PNG"]


def test_missing_root_raises(tmp_path: Path) -> None:
    missing = tmp_path / "nope"
    with pytest.raises(DatasetError, match=str(missing)):
        University1652Train(missing)


def test_missing_satellite_folder_raises(train_root: Path) -> None:
    shutil.rmtree(train_root / "train" / "satellite")
    with pytest.raises(DatasetError, match="train/satellite") as info:
        University1652Train(train_root)
    assert "missing folder" in str(info.value)
    assert str(train_root) in str(info.value)


def test_missing_drone_folder_raises(train_root: Path) -> None:
    shutil.rmtree(train_root / "train" / "drone")
    with pytest.raises(DatasetError, match="train/drone"):
        University1652Train(train_root)


def test_missing_satellite_image_raises(train_root: Path) -> None:
    folder = train_root / "train" / "satellite" / "0005"
    (folder / "0005.jpg").unlink()
    with pytest.raises(DatasetError, match=str(folder)):
        University1652Train(train_root)


def test_two_satellite_images_raise(train_root: Path) -> None:
    folder = train_root / "train" / "satellite" / "0002"
    _write(folder / "extra.png", (9, 9, 9))
    with pytest.raises(DatasetError, match="exactly one satellite image"):
        University1652Train(train_root)


def test_droneless_class_raises(train_root: Path) -> None:
    folder = train_root / "train" / "drone" / "0010"
    for image in folder.iterdir():
        image.unlink()
    with pytest.raises(DatasetError, match=str(folder)):
        University1652Train(train_root)
    folder.rmdir()
    with pytest.raises(DatasetError, match=str(folder)):
        University1652Train(train_root)


def test_drone_class_without_satellite_raises(train_root: Path) -> None:
    folder = train_root / "train" / "drone" / "0777"
    _write(folder / "image-01.jpeg", (3, 3, 3))
    with pytest.raises(DatasetError, match=str(folder)):
        University1652Train(train_root)


def test_train_dataset_is_picklable(train_root: Path) -> None:
    dataset = University1652Train(train_root, size=SIZE, pad=1)
    clone = pickle.loads(pickle.dumps(dataset))
    assert torch.equal(clone[TrainSample(0, 5)][0], dataset[TrainSample(0, 5)][0])


# --------------------------------------------------------------------------- test dataset


def test_test_labels_are_folder_ints(tmp_path: Path) -> None:
    layout = _make_test(tmp_path)
    dataset = University1652Test(tmp_path, "query_drone", size=SIZE)
    assert dataset.labels == [3, 3, 17, 17, 420, 420]
    assert [p.name for p in dataset.paths[:2]] == ["image-01.jpeg", "image-02.jpeg"]
    image, label = dataset[4]
    assert image.shape == (3, SIZE, SIZE)
    assert label == 420
    assert _centre_colour(image) == layout["query_drone"]["0420"][0]


@pytest.mark.parametrize("split", TEST_SPLITS)
def test_both_root_forms_give_same_split(test_root: Path, split: str) -> None:
    from_root = University1652Test(test_root, split, size=SIZE)
    from_test = University1652Test(test_root / "test", split, size=SIZE)
    assert from_root.paths == from_test.paths
    assert from_root.labels == from_test.labels
    assert sorted(set(from_root.labels)) == [3, 17, 420]


def test_eval_reader_is_deterministic(test_root: Path) -> None:
    dataset = University1652Test(test_root, "gallery_satellite", size=SIZE)
    assert torch.equal(dataset[1][0], dataset[1][0])


def test_unknown_split_lists_valid_ones(test_root: Path) -> None:
    with pytest.raises(DatasetError) as info:
        University1652Test(test_root, "query_street")
    assert "query_street" in str(info.value)
    assert all(split in str(info.value) for split in TEST_SPLITS)


def test_missing_split_folder_raises(test_root: Path) -> None:
    shutil.rmtree(test_root / "test" / "gallery_drone")
    with pytest.raises(DatasetError, match="gallery_drone"):
        University1652Test(test_root, "gallery_drone")


def test_non_integer_folder_raises(test_root: Path) -> None:
    bad = test_root / "test" / "query_satellite" / "building_x"
    _write(bad / "x.jpg", (0, 0, 0))
    with pytest.raises(DatasetError, match="building_x"):
        University1652Test(test_root, "query_satellite")


def test_empty_split_raises(tmp_path: Path) -> None:
    (tmp_path / "test" / "query_drone").mkdir(parents=True)
    with pytest.raises(DatasetError, match="empty split"):
        University1652Test(tmp_path, "query_drone")


def test_empty_building_folder_in_split_is_skipped(test_root: Path) -> None:
    before = University1652Test(test_root, "gallery_satellite")
    (test_root / "test" / "gallery_satellite" / "0999").mkdir()
    after = University1652Test(test_root, "gallery_satellite")
    assert after.paths == before.paths and 999 not in after.labels


# --------------------------------------------------------------------------- sampler


def _indices(sampler: SatelliteRepeatSampler) -> list[int]:
    return [sample.index for sample in sampler]


@pytest.mark.parametrize("repeats", [1, 3, 4])
def test_each_building_k_times_in_a_row(repeats: int) -> None:
    sampler = SatelliteRepeatSampler(10, repeats=repeats, seed=1)
    indices = _indices(sampler)
    assert len(indices) == len(sampler) == 10 * repeats
    runs = [indices[i : i + repeats] for i in range(0, len(indices), repeats)]
    assert all(len(set(run)) == 1 for run in runs)
    assert sorted(run[0] for run in runs) == list(range(10))


def test_default_repeats_is_three() -> None:
    assert SatelliteRepeatSampler(5).repeats == 3
    assert len(SatelliteRepeatSampler(5)) == 15


def test_every_copy_gets_its_own_seed() -> None:
    samples = list(SatelliteRepeatSampler(10, repeats=3))
    assert len({s.seed for s in samples}) == len(samples)
    assert all(isinstance(s, TrainSample) for s in samples)


def test_order_changes_with_epoch_and_is_deterministic() -> None:
    sampler = SatelliteRepeatSampler(10, seed=4)
    epoch0 = list(sampler)
    assert list(sampler) == epoch0  # iterating again does not advance anything
    sampler.set_epoch(1)
    epoch1 = list(sampler)
    assert _indices(sampler) != [s.index for s in epoch0]
    assert {s.seed for s in epoch0}.isdisjoint({s.seed for s in epoch1})
    twin = SatelliteRepeatSampler(10, seed=4)
    twin.set_epoch(1)
    assert list(twin) == epoch1
    assert list(SatelliteRepeatSampler(10, seed=5)) != epoch0


def test_no_shuffle_keeps_building_order() -> None:
    assert _indices(SatelliteRepeatSampler(3, repeats=2, shuffle=False)) == [0, 0, 1, 1, 2, 2]


def test_two_ranks_partition_the_epoch() -> None:
    full = SatelliteRepeatSampler(7, repeats=3, seed=2)
    ranks = [SatelliteRepeatSampler(7, repeats=3, seed=2, num_replicas=2, rank=r) for r in (0, 1)]
    for sampler in (full, *ranks):
        sampler.set_epoch(3)
    parts = [list(r) for r in ranks]
    assert len(parts[0]) == len(parts[1]) == len(ranks[0]) == 10  # 21 items -> 20 usable
    assert set(parts[0]).isdisjoint(parts[1])
    interleaved = [s for pair in zip(*parts, strict=True) for s in pair]
    assert interleaved == list(full)[:20]


def test_invalid_sampler_arguments() -> None:
    with pytest.raises(ValueError, match="num_classes"):
        SatelliteRepeatSampler(0)
    with pytest.raises(ValueError, match="repeats"):
        SatelliteRepeatSampler(5, repeats=0)
    with pytest.raises(ValueError, match="rank"):
        SatelliteRepeatSampler(5, num_replicas=2, rank=2)


def test_state_dict_round_trip() -> None:
    sampler = SatelliteRepeatSampler(10, repeats=2, seed=9)
    sampler.set_epoch(5)
    state = sampler.state_dict()
    assert state == {"epoch": 5, "seed": 9, "repeats": 2}
    resumed = SatelliteRepeatSampler(10)
    resumed.load_state_dict(state)
    assert resumed.state_dict() == state
    assert list(resumed) == list(sampler)
    with pytest.raises(KeyError):
        resumed.load_state_dict({"epoch": 1})


def test_sampler_is_picklable() -> None:
    sampler = SatelliteRepeatSampler(6, seed=3)
    assert list(pickle.loads(pickle.dumps(sampler))) == list(sampler)


# --------------------------------------------------------------------------- loader


def _batches(dataset: University1652Train, workers: int) -> list[list[torch.Tensor]]:
    sampler = SatelliteRepeatSampler(dataset.num_classes, repeats=3, seed=7)
    sampler.set_epoch(2)
    loader = DataLoader(dataset, batch_size=5, sampler=sampler, num_workers=workers, drop_last=True)
    return [list(batch) for batch in loader]


def test_dataloader_workers_do_not_change_batches(train_root: Path) -> None:
    dataset = University1652Train(train_root, size=SIZE, pad=2, color_jitter=0.1)
    single = _batches(dataset, workers=0)
    multi = _batches(dataset, workers=2)
    assert len(single) == len(multi) == (len(TRAIN_IDS) * 3) // 5  # incomplete batch dropped
    for a, b in zip(single, multi, strict=True):
        assert all(torch.equal(x, y) for x, y in zip(a, b, strict=True))
    labels = single[0][2]
    assert labels[0] == labels[1] == labels[2]  # k=3 copies of one building in a row


def test_repeated_copies_are_augmented_differently(train_root: Path) -> None:
    dataset = University1652Train(train_root, size=SIZE)
    samples = list(SatelliteRepeatSampler(dataset.num_classes, repeats=3, seed=0))[:3]
    satellites = [dataset[s][0] for s in samples]
    assert len({t.numpy().tobytes() for t in satellites}) == 3


def test_bmp_images_are_read(train_root: Path) -> None:
    # .bmp joined the one table of image suffixes (model.images), which gallery folders already accepted.
    folder = train_root / "train" / "drone" / TRAIN_IDS[0]
    _write(folder / "image-04.bmp", (1, 2, 3))
    dataset = University1652Train(train_root, size=SIZE)
    assert [p.name for p in dataset.drone_paths[0]][-1] == "image-04.bmp"


def test_train_transforms_use_the_given_normalisation(train_root: Path) -> None:
    mean, std = (0.5, 0.5, 0.5), (0.5, 0.5, 0.5)
    dataset = University1652Train(train_root, size=SIZE, mean=mean, std=std)
    for transform in (dataset.satellite_transform, dataset.drone_transform):
        assert (transform.mean, transform.std) == (mean, std)
    satellite, _, _ = dataset[TrainSample(0, 0)]
    default, _, _ = University1652Train(train_root, size=SIZE)[TrainSample(0, 0)]
    pixels = default * torch.tensor(IMAGENET_STD).view(3, 1, 1) + torch.tensor(IMAGENET_MEAN).view(3, 1, 1)
    assert torch.allclose(satellite, (pixels - 0.5) / 0.5, atol=1e-5)  # same draw, other normalisation
