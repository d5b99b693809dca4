"""bench/real_check_sues200.py on the shared SUES-200 samples and GeoTIFFs (skipped without them)."""

import json
from types import SimpleNamespace

import pytest

from tests.support.bench import load_bench_script
from tests.support.shared_data import SHARED_DATA, shared_path


@pytest.fixture(scope="module")
def script():
    return load_bench_script("real_check_sues200")


@pytest.fixture
def run(script, capsys):
    """The script's main in this process: (exit code, stdout, stderr) like a subprocess would give."""

    def call(*args: str) -> SimpleNamespace:
        try:
            code = script.main(list(args))
        except SystemExit as exc:  # argparse refusals
            code = exc.code
        out, err = capsys.readouterr()
        return SimpleNamespace(returncode=code, stdout=out, stderr=err)

    return call


def test_ranks_of_the_true_tile_among_few_distractors(run, tmp_path):
    shared_path("sues200/satellite_s0.png")
    shared_path("geotiff")
    out = tmp_path / "check.json"
    done = run("--data", str(SHARED_DATA), "--distractors", "5", "--json", str(out))
    assert done.returncode == 0, done.stderr
    result = json.loads(out.read_text())
    assert (result["distractors"], result["gallery_size"]) == (5, 6)
    assert sum(result["distractor_sources"].values()) == 5
    assert [p["photo"] for p in result["photos"]][:3] == ["150-0.jpg", "150-1.jpg", "150-2.jpg"]
    assert len(result["photos"]) == 8 and {p["altitude_m"] for p in result["photos"]} == {150, 200, 250, 300}
    for photo in result["photos"]:
        assert 1 <= photo["rank"] <= 6
        true, *others = photo["scores"]
        assert photo["rank"] == 1 + sum(s >= true for s in others)  # ties count against the true tile
    ranks = sorted(p["rank"] for p in result["photos"])
    assert result["median_rank"] == (ranks[3] + ranks[4]) / 2
    assert all(1 <= r <= 6 for r in result["control"]["photos"].values())
    assert f"/{6}" in done.stdout and "median rank" in done.stdout  # the printed table
    # Deterministic: a second run gives the same ranks and, up to float32 rounding (oneDNN may pick
    # another kernel for a differently aligned buffer), the same scores.
    again = run("--data", str(SHARED_DATA), "--distractors", "5", "--json", str(tmp_path / "again.json"))
    repeated = json.loads((tmp_path / "again.json").read_text())["photos"]
    assert [p["rank"] for p in repeated] == [p["rank"] for p in result["photos"]], again.stderr
    for first, second in zip(result["photos"], repeated, strict=True):
        assert second["scores"] == pytest.approx(first["scores"], abs=1e-6)


def test_without_the_shared_data_it_says_so_in_one_line(run, tmp_path):
    done = run("--data", str(tmp_path / "absent"))
    assert done.returncode == 0
    assert done.stdout.count("\n") == 1 and "skipped" in done.stdout and "ASA_SHARED_DATA" in done.stdout


def test_more_distractors_than_the_rasters_hold_is_a_one_line_error(run):
    shared_path("sues200/satellite_s0.png")
    shared_path("geotiff")
    done = run("--data", str(SHARED_DATA), "--distractors", "100000")
    assert done.returncode == 2 and "distractor tiles" in done.stderr and "Traceback" not in done.stderr


@pytest.mark.parametrize("bad", [["--distractors", "0"], ["--tile-size-m", "-5"]])
def test_bad_arguments_are_refused(run, bad):
    done = run(*bad)
    assert done.returncode == 2 and "must be" in done.stderr


def test_the_colour_baseline_ranks_without_a_model(run, tmp_path):
    shared_path("sues200/satellite_s0.png")
    shared_path("geotiff")
    out = tmp_path / "hsv.json"
    assert (
        run(
            "--data", str(SHARED_DATA), "--distractors", "3", "--baseline", "hsv", "--json", str(out)
        ).returncode
        == 0
    )
    result = json.loads(out.read_text())
    assert result["checkpoint"] is None and result["descriptor"] == "baseline hsv"
    assert all(1 <= p["rank"] <= 4 for p in result["photos"])
