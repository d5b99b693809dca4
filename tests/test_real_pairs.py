"""bench/real_pairs.py on the shared real imagery (skipped without it): the learned matcher verifies real
SUES-200 photos on their own tile and refuses distractors; rendered orthophoto queries are placed where
they were cut."""

from __future__ import annotations

import json

import pytest

from tests.support.bench import load_bench_script
from tests.support.matchers import learned
from tests.support.shared_data import SHARED_DATA, shared_path


@pytest.fixture(scope="module")
def script():
    shared_path("sues200/satellite_s0.png")
    shared_path("geotiff/lausanne_1091-322_00.tif")
    return load_bench_script("real_pairs")


@learned
def test_real_sues200_photos_verify_on_their_own_tile_only(script, tmp_path):
    out = tmp_path / "pairs.json"
    args = ["--section", "sues", "--matchers", "aliked", "--photos", "250-0,300-1", "--distractors", "3"]
    assert script.main([*args, "--data", str(SHARED_DATA), "--json", str(out)]) == 0
    (result,) = json.loads(out.read_text())["sues"]["matchers"]
    assert [p["photo"] for p in result["photos"]] == ["250-0", "300-1"]
    assert result["own_verified"] == 2 and result["false_verifications"] == 0, result["photos"]
    for photo in result["photos"]:
        assert photo["own_inliers"] >= 2 * photo["best_negative_inliers"], photo  # a margin, not a tie


def test_rendered_queries_are_placed_where_they_were_cut(script, tmp_path):
    out = tmp_path / "orthos.json"
    args = ["--section", "orthos", "--matchers", "sift", "--per-raster", "2", "--seed", "1"]
    assert script.main([*args, "--data", str(SHARED_DATA), "--json", str(out)]) == 0
    (result,) = json.loads(out.read_text())["orthos"]["matchers"]
    assert result["queries"] == 6 and result["negative_pairs"] == 12
    placed = [r for r in result["rows"] if r["verified"]]
    assert placed, result["rows"]  # SIFT places some of the easy ones
    assert all(r["error_m"] < 5 for r in placed), placed  # where they were cut, in metres
    assert all(0 <= r["tilt_deg"] <= 45 and 0.3 < r["scale"] < 3 for r in result["rows"])


def test_an_unknown_matcher_or_photo_is_refused(script, capsys):
    for args in (["--matchers", "orb"], ["--photos", "999-0"]):
        with pytest.raises(SystemExit) as refused:
            script.main(args)
        assert refused.value.code == 2
    assert "unknown" in capsys.readouterr().err
