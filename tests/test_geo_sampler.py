"""Geographic hard negatives: GeoNeighbourSampler groups nearby places, deterministically and DDP-safely."""

import numpy as np
import pytest

from model.data import GeoNeighbourSampler, SatelliteRepeatSampler

REPEATS, GROUP = 2, 4


def city(seed: int = 0, places: int = 40) -> np.ndarray:
    """Places in four far-apart towns of ten (about 50 km apart), shuffled: a neighbourhood of four must
    never span two towns."""
    rng = np.random.default_rng(seed)
    towns = np.repeat(np.array([[47.0, 8.0], [47.5, 8.0], [47.0, 8.7], [47.5, 8.7]]), places // 4, axis=0)
    return rng.permutation(towns + rng.normal(0, 0.003, towns.shape))


def town_of(positions: np.ndarray) -> np.ndarray:
    return (positions[:, 0] > 47.25).astype(int) * 2 + (positions[:, 1] > 8.35).astype(int)


def indices(sampler) -> list[int]:
    return [s.index for s in sampler]


def test_neighbourhoods_are_nearby_places_each_repeated_k_times():
    positions = city()
    sampler = GeoNeighbourSampler(positions, GROUP, REPEATS, seed=3)
    order = indices(sampler)
    assert sorted(order) == sorted(list(range(40)) * REPEATS) and len(order) == len(sampler)
    assert all(order[i] == order[i + 1] for i in range(0, len(order), REPEATS))  # k copies in a row
    places = order[::REPEATS]
    towns = town_of(positions)
    # Ten places per town and groups of four: the greedy grouping leaves at most a remainder per town.
    within = [len(set(towns[places[i : i + GROUP]])) == 1 for i in range(0, 40, GROUP)]
    assert sum(within) >= 7
    # The groups are tight: the mean distance inside a group is far below that of a random group.
    spread = np.mean([positions[places[i : i + GROUP]].std(axis=0).sum() for i in range(0, 40, GROUP)])
    plain = indices(SatelliteRepeatSampler(40, REPEATS, seed=3))[::REPEATS]
    random_spread = np.mean([positions[plain[i : i + GROUP]].std(axis=0).sum() for i in range(0, 40, GROUP)])
    assert spread < 0.3 * random_spread


def test_order_depends_only_on_seed_and_epoch():
    positions = city()
    a, b = (
        GeoNeighbourSampler(positions, GROUP, REPEATS, seed=5),
        GeoNeighbourSampler(positions, GROUP, REPEATS, seed=5),
    )
    assert a.epoch_order() == b.epoch_order()
    a.set_epoch(1)
    assert a.epoch_order() != b.epoch_order()  # another epoch, other neighbourhoods and seeds
    b.set_epoch(1)
    assert a.epoch_order() == b.epoch_order()
    other = GeoNeighbourSampler(positions, GROUP, REPEATS, seed=6)
    other.set_epoch(1)
    assert indices(other) != indices(a)


def test_ranks_share_the_epoch_order_and_take_disjoint_shards():
    positions = city()
    ranks = [GeoNeighbourSampler(positions, GROUP, REPEATS, seed=1, num_replicas=2, rank=r) for r in (0, 1)]
    for sampler in ranks:
        sampler.set_epoch(4)
    shards = [list(sampler) for sampler in ranks]
    assert ranks[0].epoch_order() == ranks[1].epoch_order()
    assert len(shards[0]) == len(shards[1]) == len(ranks[0]) == 40
    assert not {(s.index, s.seed) for s in shards[0]} & {(s.index, s.seed) for s in shards[1]}
    assert sorted(s.index for s in shards[0] + shards[1]) == sorted(list(range(40)) * REPEATS)


def test_state_round_trip_and_bad_arguments():
    sampler = GeoNeighbourSampler(city(), GROUP, REPEATS, seed=2)
    sampler.set_epoch(7)
    resumed = GeoNeighbourSampler(city(), GROUP, REPEATS, seed=0)
    resumed.load_state_dict(sampler.state_dict())
    assert resumed.epoch_order() == sampler.epoch_order()
    with pytest.raises(ValueError, match="positions"):
        GeoNeighbourSampler(np.zeros((5, 3)), GROUP)
    with pytest.raises(ValueError, match="group"):
        GeoNeighbourSampler(city(), 0)
