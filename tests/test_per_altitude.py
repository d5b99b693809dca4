"""bench/per_altitude.py: drone -> satellite metrics per altitude ring of an asa-synth test set."""

from pathlib import Path

import pytest

from model.checkpoint import DEMO_CHECKPOINT
from model.evaluate import evaluate_checkpoint
from synth.camera import RINGS, drone_views
from synth.scene import Location
from tests.support.bench import load_bench_script


@pytest.fixture(scope="module")
def script():
    return load_bench_script("per_altitude")


@pytest.mark.parametrize("views", [1, 2, 3, 12, 16])
def test_the_ring_of_each_file_is_the_altitude_synth_rendered_it_at(script, views):
    location = Location("0007", "test", 10.0, -20.0, 12.0)
    altitudes = [view.camera.position[2] for view in drone_views(5, location, views, 64)]
    paths = [Path(f"0007/image-{k + 1:02d}.jpeg") for k in range(views)]
    for altitude, ring in zip(altitudes, script.view_ring_of_files(paths, views), strict=True):
        assert altitude == pytest.approx(RINGS[ring][0], rel=0.06)


def test_the_rings_partition_the_queries_and_their_total_is_asa_evals(script, synth):
    rows = script.per_ring_metrics(DEMO_CHECKPOINT, synth, "full")
    assert set(rows) == {"150 m", "70 m", "all"}  # 2 views per place: the highest and the lowest ring
    assert rows["150 m"]["queries"] + rows["70 m"]["queries"] == rows["all"]["queries"] == 8 * 2
    expected = evaluate_checkpoint(DEMO_CHECKPOINT, synth, device="cpu")["drone->satellite"]
    assert rows["all"]["R@1"] == pytest.approx(expected["R@1"])
    assert rows["all"]["AP"] == pytest.approx(expected["AP"])
    mean_of_rings = (rows["150 m"]["R@1"] + rows["70 m"]["R@1"]) / 2  # equal query counts per ring
    assert rows["all"]["R@1"] == pytest.approx(mean_of_rings)
