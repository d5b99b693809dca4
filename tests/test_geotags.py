"""The geotag table and metre-level localisation errors."""

import math

import numpy as np
import pytest
import torch

from model.evaluate import localization_errors
from model.geotags import GeotagError, is_polygon, read_geotag_table, read_geotags

METRES_PER_DEGREE_LAT = 110_574.0  # meridian degree at the equator; the check below allows 1%


def write_table(path, rows, header="id,split,lat,lon,footprint"):
    path.write_text(header + "\n" + "\n".join(rows) + "\n")
    return path


def test_reads_rows_keyed_by_label(tmp_path):
    footprint = '"{""type"": ""Polygon"", ""coordinates"": [[[0, 0], [1, 0], [1, 1], [0, 0]]]}"'
    tags = read_geotags(
        write_table(tmp_path / "g.csv", [f"0042,test,1.5,2.5,{footprint}", "0007,train,3,4,"])
    )
    assert set(tags) == {42, 7}
    assert (tags[42].lat, tags[42].lon, tags[42].split) == (1.5, 2.5, "test")
    assert tags[42].footprint["type"] == "Polygon" and tags[7].footprint is None


def test_rejects_bad_tables(tmp_path):
    with pytest.raises(GeotagError, match="not found"):
        read_geotags(tmp_path / "absent.csv")
    with pytest.raises(GeotagError, match="missing column"):
        read_geotags(write_table(tmp_path / "a.csv", ["0001,1"], header="id,lat"))
    with pytest.raises(GeotagError, match=":2:"):
        read_geotags(write_table(tmp_path / "b.csv", ["0001,test,north,4,"]))
    with pytest.raises(GeotagError, match="out of range"):
        read_geotags(write_table(tmp_path / "c.csv", ["0001,test,95,4,"]))


def test_metre_errors_of_top1(tmp_path):
    # Three locations on one meridian, 0.001 degrees (~110 m) apart. Query 2's best match is location 3.
    rows = [f"000{i},test,{0.001 * i:.6f},10.0," for i in (1, 2, 3)]
    tags = read_geotags(write_table(tmp_path / "g.csv", rows))
    gallery = torch.eye(3)
    queries = torch.tensor([[1.0, 0, 0], [0, 0.3, 0.9], [0, 0, 1.0]])
    errors = localization_errors(queries, torch.tensor([1, 2, 3]), gallery, torch.tensor([1, 2, 3]), tags)
    step = 0.001 * METRES_PER_DEGREE_LAT
    assert errors["mean_m"] == pytest.approx(step / 3, rel=0.01)
    assert errors["median_m"] == pytest.approx(0.0, abs=1e-6)
    assert errors["MA@5m"] == pytest.approx(200 / 3) and errors["MA@100m"] == pytest.approx(200 / 3)
    assert step > 100  # so the wrong match is outside MA@100m
    assert math.isclose(errors["MA@25m"], errors["MA@5m"])


def test_missing_geotag_is_named(tmp_path):
    tags = read_geotags(write_table(tmp_path / "g.csv", ["0001,test,1,1,"]))
    with pytest.raises(GeotagError, match=r"\[2\]"):
        localization_errors(torch.eye(2), torch.tensor([1, 2]), torch.eye(2), np.array([1, 2]), tags)


SQUARE = '"{""type"": ""Polygon"", ""coordinates"": [[[0, 0], [1, 0], [1, 1], [0, 0]]]}"'


def test_index_table_keys_by_id_or_path_as_strings(tmp_path):
    by_id = read_geotag_table(
        write_table(tmp_path / "i.csv", [f" north-gate ,,1.5,2.5,{SQUARE}", "0007,,3,4,"])
    )
    assert set(by_id) == {"north-gate", "0007"}
    assert (by_id["north-gate"].lat, by_id["north-gate"].lon) == (1.5, 2.5)
    assert by_id["north-gate"].footprint["type"] == "Polygon" and by_id["0007"].footprint is None
    by_path = read_geotag_table(write_table(tmp_path / "p.csv", ["a/b.jpg,1,2"], header="path,lat,lon"))
    assert list(by_path) == ["a/b.jpg"] and by_path["a/b.jpg"].split == ""


def test_one_set_of_row_checks_for_both_readers(tmp_path):
    open_ring = '"{""type"": ""Polygon"", ""coordinates"": [[[0, 0], [1, 0], [1, 1], [0, 1]]]}"'
    point = '"{""type"": ""Point"", ""coordinates"": [0, 0]}"'
    for n, footprint in enumerate((open_ring, point, '"not json"')):
        table = write_table(tmp_path / f"f{n}.csv", ["0001,test,1,1,", f"0002,test,1,1,{footprint}"])
        for read in (read_geotags, read_geotag_table):
            with pytest.raises(GeotagError, match=":3:"):
                read(table)
    with pytest.raises(GeotagError, match="GeoJSON Polygon"):
        read_geotag_table(write_table(tmp_path / "g.csv", [f"0001,test,1,1,{point}"]))
    for read in (read_geotags, read_geotag_table):
        with pytest.raises(GeotagError, match="out of range"):
            read(write_table(tmp_path / "r.csv", ["0001,test,1,181,"]))


def test_label_and_key_columns(tmp_path):
    with pytest.raises(GeotagError, match=r":2: id 'north-gate' is not an integer"):
        read_geotags(write_table(tmp_path / "a.csv", ["north-gate,test,1,1,"]))
    by_path = write_table(tmp_path / "b.csv", ["a.jpg,1,2"], header="path,lat,lon")
    with pytest.raises(GeotagError, match=r"missing column\(s\) \['id'\]"):
        read_geotags(by_path)  # labels need the id column
    with pytest.raises(GeotagError, match=r"missing column\(s\) \['id or path', 'lon'\]"):
        read_geotag_table(write_table(tmp_path / "c.csv", ["x,1"], header="name,lat"))
    with pytest.raises(GeotagError, match="not found"):
        read_geotag_table(tmp_path / "absent.csv")


def test_is_polygon():
    ring = [[0, 0], [1, 0], [1, 1], [0, 0]]
    assert is_polygon({"type": "Polygon", "coordinates": [ring]})
    assert not is_polygon({"type": "Polygon", "coordinates": [ring[:3]]})  # fewer than 4 positions
    assert not is_polygon({"type": "Polygon", "coordinates": [[*ring[:3], [0, 1]]]})  # not closed
    assert not is_polygon({"type": "Polygon", "coordinates": [[[0, 0], [200, 0], [1, 1], [0, 0]]]})
    assert not is_polygon({"type": "Polygon", "coordinates": [[["a", 0], [1, 0], [1, 1], ["a", 0]]]})
    assert not is_polygon({"type": "MultiPolygon", "coordinates": [[ring]]}) and not is_polygon([ring])
