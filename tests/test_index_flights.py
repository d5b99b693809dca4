"""Flight records: EXIF GPS and capture time of real drone photos, the pose-table merge, and folders with
images that have no EXIF, a known written GPS block, or a corrupt file."""

import csv
import os
import warnings
from datetime import datetime, timedelta
from fractions import Fraction
from pathlib import Path

import pytest
from PIL import Image, ImageFile
from PIL.TiffImagePlugin import IFDRational

from index.flights import FlightRecordError, FlightRecordWarning, read_flight
from tests.support.shared_data import shared_path

GPS_IFD, EXIF_IFD = 0x8825, 0x8769


def shared_flight(name: str) -> Path:
    return shared_path(f"drone/{name}")


def keio_table(folder: Path) -> dict[str, dict[str, float]]:
    lines = [line for line in (folder / "geoinfo_2014_07_16.txt").read_text().splitlines() if line[:1] != "#"]
    return {row["fileName"]: row for row in csv.DictReader(lines, delimiter="\t")}


def linked_photos(source: Path, target: Path, pattern: str) -> Path:
    """A folder of symlinks to the real photos, without their pose table (no 4 MB copies)."""
    target.mkdir()
    for photo in sorted(source.glob(pattern)):
        (target / photo.name).symlink_to(photo)
    return target


@pytest.fixture
def no_pixel_decoding(monkeypatch):
    def refuse(self):
        raise AssertionError(f"{self.filename}: pixels decoded")

    monkeypatch.setattr(ImageFile.ImageFile, "load", refuse)


def test_keio_exif_gps_agrees_with_the_pose_table(tmp_path, no_pixel_decoding):
    keio = shared_flight("keio")
    table = keio_table(keio)
    records = read_flight(linked_photos(keio, tmp_path / "keio_exif", "*.JPG"))
    assert [r.name for r in records] == ["IMG_2312.JPG", "IMG_2314.JPG", "IMG_2323.JPG", "IMG_2326.JPG"]
    for record in records:
        row = table[record.name]
        assert record.extra["position_source"] == "exif" and "pose_table" not in record.extra
        assert record.lat == pytest.approx(float(row["latitude"]), abs=1e-5)
        assert record.lon == pytest.approx(float(row["longitude"]), abs=1e-5)
        assert record.altitude == pytest.approx(float(row["altitude_wgs84"]), abs=0.01)  # the altitude choice
        assert 150 < record.altitude < 260  # ~150 m above a campus near sea level
        moment = datetime.fromisoformat(record.timestamp)
        assert moment.tzinfo is None and moment.date().isoformat() == "2014-07-16"  # naive camera time
        # keio writes no GPSImgDirection, but GPSTrack and senseFly's XMP Yaw: the heading is the yaw
        assert record.heading == pytest.approx(float(row["heading"]) % 360, abs=1e-4)
        assert record.extra["gps_track"] == pytest.approx(float(row["heading"]) % 360, abs=1e-4)
        assert (record.extra["width"], record.extra["height"]) == (4608, 3456)
        assert record.path == str(tmp_path / "keio_exif" / record.name)
    assert records[0].timestamp == "2014-07-16T07:59:42"


def test_keio_pose_table_supplies_heading_pitch_roll(no_pixel_decoding):
    keio = shared_flight("keio")
    table = keio_table(keio)
    records = read_flight(keio)
    assert len(records) == 4 and all(r.flight == "keio" and r.source == "flight" for r in records)
    for record in records:
        row = table[record.name]
        assert record.extra["position_source"] == "pose_table"
        assert record.extra["altitude_source"] == "pose_table:altitude_wgs84"
        assert (record.lat, record.lon) == (float(row["latitude"]), float(row["longitude"]))
        assert record.heading == pytest.approx(float(row["heading"]) % 360)
        assert record.extra["altitude_amsl"] == float(row["altitude_amsl"])
        assert record.extra["pitch"] == float(row["pitch"]) and record.extra["roll"] == float(row["roll"])
        assert Path(record.path).is_absolute() and Path(record.path).is_file() and record.footprint is None


def test_caliterra_west_longitude_and_gps_time(no_pixel_decoding):
    records = read_flight(shared_flight("caliterra"))
    assert [r.name for r in records] == ["IMG_9354.jpg", "IMG_9380.jpg", "IMG_9400.jpg"]
    for record in records:
        assert 30.17 < record.lat < 30.18 and -98.10 < record.lon < -98.08  # Texas: W is negative
        assert 250 < record.altitude < 500
        local = datetime.fromisoformat(record.timestamp)
        utc = datetime.fromisoformat(record.extra["gps_time_utc"])
        # The camera clock was on US Central Daylight Time (UTC-5), to within the GPS fix's rounding.
        assert abs(local + timedelta(hours=5) - utc.replace(tzinfo=None)) <= timedelta(seconds=2)
    times = [datetime.fromisoformat(r.timestamp) for r in records]
    assert times == sorted(times) and times[0] == datetime(2014, 10, 19, 13, 20, 51)


def dms(degrees: int, minutes: int, seconds: Fraction):
    return (
        IFDRational(degrees, 1),
        IFDRational(minutes, 1),
        IFDRational(seconds.numerator, seconds.denominator),
    )


def write_gps_jpeg(
    path: Path, gps: dict, exif_ifd: dict | None = None, datetime_tag: str | None = None
) -> Path:
    exif = Image.Exif()
    exif.get_ifd(GPS_IFD).update(gps)
    exif.get_ifd(EXIF_IFD).update(exif_ifd or {})
    if datetime_tag:
        exif[0x0132] = datetime_tag
    Image.new("RGB", (32, 24), (90, 120, 30)).save(path, exif=exif)
    return path


def test_written_gps_exif_round_trips(tmp_path):
    folder = tmp_path / "flight_7"
    folder.mkdir()
    write_gps_jpeg(
        folder / "b.jpg",
        {
            1: "S",
            2: dms(33, 51, Fraction(54321, 1000)),
            3: "W",
            4: dms(151, 12, Fraction(7, 4)),
            5: b"\x01",  # below sea level
            6: IFDRational(125, 10),
            16: "T",
            17: IFDRational(7234, 10),  # 723.4° normalises to 3.4°
        },
        {0x9003: "2023:05:06 07:08:09", 0x9291: "25", 0x9011: "-03:30"},
    )
    write_gps_jpeg(
        folder / "a.JPEG", {1: "N", 2: dms(10, 0, Fraction(0)), 3: "E", 4: dms(20, 30, Fraction(0))}
    )
    a, b = read_flight(folder)
    assert (a.name, b.name, a.flight) == ("a.JPEG", "b.jpg", "flight_7")
    assert b.lat == pytest.approx(-float(33 + Fraction(51, 60) + Fraction(54321, 3_600_000)), abs=1e-12)
    assert b.lon == pytest.approx(-float(151 + Fraction(12, 60) + Fraction(7, 4 * 3600)), abs=1e-12)
    assert b.altitude == -12.5 and b.heading == pytest.approx(3.4)
    assert b.timestamp == "2023-05-06T07:08:09.250000-03:30"
    assert datetime.fromisoformat(b.timestamp).utcoffset() == -timedelta(hours=3, minutes=30)
    assert (a.lat, a.lon, a.altitude, a.heading, a.timestamp) == (10.0, 20.5, None, None, None)


def test_datetime_fallback_and_gps_without_fix(tmp_path):
    folder = tmp_path / "f"
    folder.mkdir()
    zeros = {1: "N", 2: dms(0, 0, Fraction(0)), 3: "E", 4: dms(0, 0, Fraction(0))}
    write_gps_jpeg(folder / "x.jpg", zeros, datetime_tag="2021:01:02 03:04:05")
    write_gps_jpeg(folder / "y.jpg", {}, {0x9003: "    :  :     :  :  "}, datetime_tag="2021:01:02 03:04:06")
    x, y = read_flight(folder)
    assert not x.has_position and x.timestamp == "2021-01-02T03:04:05"
    assert y.timestamp == "2021-01-02T03:04:06"  # a blank DateTimeOriginal falls back to DateTime


def test_images_without_exif_are_kept(tmp_path, no_pixel_decoding):
    folder = tmp_path / "plain"
    folder.mkdir()
    Image.new("RGB", (8, 8)).save(folder / "one.png")
    Image.new("RGB", (8, 8)).save(folder / "two.WEBP")
    Image.new("RGB", (8, 8)).save(folder / "three.tif")
    with Image.open(folder / "one.png") as image, pytest.raises(AssertionError, match="pixels decoded"):
        image.load()  # the guard works: reading metadata below would fail the same way if it decoded
    (folder / "notes.md").write_text("not an image, not a table")
    (folder / "readme.txt").write_text("a text file that is not a pose table\n")
    records = read_flight(folder)
    assert [r.name for r in records] == ["one.png", "three.tif", "two.WEBP"]
    for record in records:
        assert not record.has_position and record.lat is None and record.lon is None
        assert record.timestamp is None and record.heading is None and record.altitude is None


def test_corrupt_files_are_skipped_with_a_warning(tmp_path):
    folder = tmp_path / "mixed"
    folder.mkdir()
    write_gps_jpeg(
        folder / "good.jpg", {1: "N", 2: dms(1, 0, Fraction(0)), 3: "E", 4: dms(2, 0, Fraction(0))}
    )
    (folder / "garbage.jpg").write_bytes(os.urandom(2048))
    (folder / "empty.png").write_bytes(b"")
    (folder / "._good.jpg").write_bytes(b"\x00\x05\x16\x07")  # macOS side file: ignored, not warned about
    with pytest.warns(FlightRecordWarning, match="skipped 2") as caught:
        records = read_flight(folder)
    message = str(caught[0].message)
    assert "garbage.jpg" in message and "empty.png" in message and "._good" not in message
    assert [r.name for r in records] == ["good.jpg"] and records[0].lat == 1.0


def test_pose_table_merge_rules(tmp_path):
    folder = tmp_path / "f"
    folder.mkdir()
    write_gps_jpeg(folder / "p1.jpg", {1: "N", 2: dms(5, 0, Fraction(0)), 3: "E", 4: dms(6, 0, Fraction(0))})
    write_gps_jpeg(folder / "p2.jpg", {1: "N", 2: dms(7, 0, Fraction(0)), 3: "E", 4: dms(8, 0, Fraction(0))})
    Image.new("RGB", (8, 8)).save(folder / "p3.png")
    (folder / "poses.csv").write_text(
        "# exported by hand\n"
        "fileName,latitude,longitude,altitude_amsl,heading\n"
        "DIR\\P1.JPG,-1.5,-2.5,88,-90\n"  # a Windows path and another case still match p1.jpg
        "p2.jpg,,,12,\n"  # empty cells keep the EXIF values
        "p3.png,3.25,4.75,,\n"
        "absent.jpg,1,1,1,1\n"
    )
    p1, p2, p3 = read_flight(folder)
    assert (p1.lat, p1.lon, p1.altitude, p1.heading) == (-1.5, -2.5, 88.0, 270.0)
    assert p1.extra["altitude_source"] == "pose_table:altitude_amsl" and p1.extra["pose_table"] == "poses.csv"
    assert (p2.lat, p2.lon, p2.altitude, p2.extra["position_source"]) == (7.0, 8.0, 12.0, "exif")
    assert (p3.lat, p3.lon, p3.extra["position_source"]) == (3.25, 4.75, "pose_table")


def test_bad_folders_and_tables_are_refused(tmp_path):
    with pytest.raises(FlightRecordError, match="not a directory"):
        read_flight(tmp_path / "absent")
    folder = tmp_path / "f"
    folder.mkdir()
    Image.new("RGB", (8, 8)).save(folder / "a.jpg")
    table = folder / "geoinfo.txt"
    table.write_text("fileName\tlatitude\tlongitude\na.jpg\tnorth\t4\n")
    with pytest.raises(FlightRecordError, match=r"geoinfo.txt:2: latitude is not a number"):
        read_flight(folder)
    table.write_text("fileName\tlatitude\tlongitude\na.jpg\t95\t4\n")
    with pytest.raises(FlightRecordError, match="out of range"):
        read_flight(folder)
    table.write_text("fileName\tlatitude\tlongitude\na.jpg\t1\t4\nA.JPG\t2\t4\n")
    with pytest.raises(FlightRecordError, match="also in"):
        read_flight(folder)


def test_a_bmp_in_a_flight_folder_is_a_record_without_position(tmp_path, no_pixel_decoding):
    # .bmp joined the one table of image suffixes (model.images), which image folders already accepted.
    folder = tmp_path / "bmp"
    folder.mkdir()
    Image.new("RGB", (8, 8)).save(folder / "frame.BMP")
    records = read_flight(folder)
    assert [r.name for r in records] == ["frame.BMP"] and not records[0].has_position


def test_photos_without_a_position_are_counted_in_one_warning(tmp_path):
    folder = tmp_path / "unplaced"
    folder.mkdir()
    write_gps_jpeg(folder / "a.jpg", {1: "N", 2: dms(1, 0, Fraction(0)), 3: "E", 4: dms(2, 0, Fraction(0))})
    Image.new("RGB", (8, 8)).save(folder / "b.jpg")
    Image.new("RGB", (8, 8)).save(folder / "c.jpg")
    with pytest.warns(FlightRecordWarning, match=r"2 of 3 photo\(s\) have no position") as caught:
        read_flight(folder)
    assert len(caught) == 1
    write_gps_jpeg(folder / "b.jpg", {1: "N", 2: dms(1, 0, Fraction(0)), 3: "E", 4: dms(2, 0, Fraction(1))})
    write_gps_jpeg(folder / "c.jpg", {1: "N", 2: dms(1, 0, Fraction(0)), 3: "E", 4: dms(2, 0, Fraction(2))})
    with warnings.catch_warnings():
        warnings.simplefilter("error", FlightRecordWarning)  # all placed: no warning
        assert all(r.has_position for r in read_flight(folder))


@pytest.mark.parametrize(
    ("exif_direction", "xmp", "expected"),
    [
        (None, b'<rdf:Description drone-dji:GimbalYawDegree="-93.5" drone-dji:FlightYawDegree="10"/>', 266.5),
        (None, b'<rdf:Description drone-dji:FlightYawDegree="+10.25"/>', 10.25),
        (None, b"<sensefly:Yaw>370.5</sensefly:Yaw>", 10.5),
        (45.0, b'<rdf:Description drone-dji:GimbalYawDegree="-93.5"/>', 45.0),  # GPSImgDirection first
        (None, b'<rdf:Description drone-dji:GimbalYawDegree="n/a"/>', None),
        (None, None, None),
    ],
)
def test_a_photo_heading_comes_from_exif_else_the_xmp_yaw(tmp_path, exif_direction, xmp, expected):
    from PIL import Image

    from index.flights import photo_heading

    path = tmp_path / "frame.jpg"
    exif = Image.Exif()
    if exif_direction is not None:
        exif.get_ifd(0x8825)[17] = exif_direction
    Image.new("RGB", (16, 16)).save(path, "JPEG", exif=exif, **({"xmp": xmp} if xmp else {}))
    with Image.open(path) as image:
        found = photo_heading(image)
    assert found == (pytest.approx(expected) if expected is not None else None)
