"""service.nmea: GGA and RMC sentences of a fix, with NMEA 0183 checksums."""

from __future__ import annotations

from datetime import UTC, datetime

import pytest

from service.nmea import NmeaFix, checksum, sentence, sentences

T0 = datetime(2026, 12, 15, 6, 30, 1, 250000, tzinfo=UTC)


def test_the_checksum_of_a_textbook_sentence():
    body = "GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,"
    assert checksum(body) == "47"  # the example every NMEA reference quotes
    assert sentence(body) == f"${body}*47\r\n"


def test_gga_and_rmc_of_a_fix_west_and_south():
    fix = NmeaFix(T0, -33.8567844, -151.2152967, 9.8, True, 120.0)
    before = NmeaFix(T0.replace(second=0), -33.8568744, -151.2152967, 9.8, False)  # 10 m south, 1 s earlier
    gga, rmc, end = sentences(fix, before).split("\r\n")
    assert end == ""
    fields = gga.split("*")[0].split(",")
    assert fields[:6] == ["$GPGGA", "063001.25", "3351.40706", "S", "15112.91780", "W"]
    assert fields[6:12] == ["1", "00", "2.0", "120.0", "M", ""]  # verified: quality 1; HDOP radius / 5 m
    assert len(fields) == 15
    rmc_fields = rmc.split("*")[0].split(",")
    assert rmc_fields[:7] == ["$GPRMC", "063001.25", "A", "3351.40706", "S", "15112.91780", "W"]
    assert float(rmc_fields[7]) == pytest.approx(10.0 * 3600 / 1852, rel=0.01)  # ~10 m/s in knots
    assert float(rmc_fields[8]) == pytest.approx(0.0, abs=0.5)  # due north
    assert rmc_fields[9] == "151226" and rmc_fields[-1] == "A" and len(rmc_fields) == 13
    for line in (gga, rmc):
        body, check = line[1:].split("*")
        assert checksum(body) == check


def test_an_estimated_fix_and_edge_values():
    fix = NmeaFix(T0, 10.9999999999, 20.0, 1000.0, False)  # unverified, a huge radius, no altitude
    gga, rmc = sentences(fix).split("\r\n")[:2]
    fields = gga.split(",")
    assert fields[2] == "1100.00000" and fields[6] == "6" and fields[8] == "99.9" and fields[9:11] == ["", ""]
    assert rmc.split(",")[7:9] == ["", ""] and rmc.split("*")[0].endswith(",E")
    with pytest.raises(ValueError, match="finite"):
        sentences(NmeaFix(T0, float("nan"), 0.0, 1.0, True))
