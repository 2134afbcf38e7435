"""NMEA reader against gpsd's regression logs (decoded independently from their .chk files) and gnss_lib_py files."""

from __future__ import annotations

import calendar
import json
import math
from pathlib import Path

import numpy as np
import pytest

from graphloc.io.nmea import NmeaFix, NmeaLog, nmea_checksum
from graphloc.io.source import open_source
from graphloc.types import GnssStatus

DATA = Path(__file__).resolve().parents[1] / "data" / "real"
GPSD = DATA / "gnss_nmea_gpsd_testlogs"
LIB = DATA / "gnss_logs_gnss_lib_py"

# sentences ok / bad checksum, from the SOURCE.md table of gnss_nmea_gpsd_testlogs
SENTENCES = {
    "garmin-10x": (84, 0),
    "ublox-zed-f9p-nmea": (1015, 0),
    "skytraq-dgps": (1024, 0),
    "haicom-305N": (325, 0),
    "ac12": (51, 0),
    "triton400": (27, 1),
    "isync": (133, 1),
}


def gpsd_tpv(name: str) -> dict[float, dict]:
    """gpsd's TPV reports that carry a time and a position, keyed by UTC time of day (last one wins)."""
    out: dict[float, dict] = {}
    with open(GPSD / f"{name}.log.chk", encoding="latin-1") as fh:
        for line in fh:
            if not line.startswith('{"class":"TPV"'):
                continue
            rep = json.loads(line)
            if "time" not in rep or "lat" not in rep:
                continue
            hh, mm, ss = rep["time"][11:].rstrip("Z").split(":")
            out[round(int(hh) * 3600 + int(mm) * 60 + float(ss), 3)] = rep
    return out


@pytest.mark.parametrize("name", sorted(SENTENCES))
def test_gpsd_logs_agree_with_gpsd_decoding(name):
    src = NmeaLog(GPSD / f"{name}.log")
    fixes = src.read_all()
    ref = gpsd_tpv(name)
    pairs = [(f, ref[round(f.time_of_day, 3)]) for f in fixes if round(f.time_of_day, 3) in ref]
    assert len(fixes) > 0 and len(pairs) >= 0.9 * len(ref)
    for fix, rep in pairs:
        assert abs(fix.lat - rep["lat"]) < 1e-6 and abs(fix.lon - rep["lon"]) < 1e-6, fix.origin
        if fix.geoid_sep is not None and "altHAE" in rep:
            assert abs(fix.alt - rep["altHAE"]) < 1e-3, fix.origin  # ellipsoidal height
            assert abs(fix.alt_msl - rep["altMSL"]) < 1e-3
        if fix.speed_mps is not None and "speed" in rep:
            assert abs(fix.speed_mps - rep["speed"]) < 1e-3
        if fix.course_rad is not None and "track" in rep:
            assert abs(math.degrees(fix.course_rad) - rep["track"]) < 1e-3
    t = np.array([f.t for f in fixes])
    assert np.all(np.diff(t) > 0)


@pytest.mark.parametrize("name", sorted(SENTENCES))
def test_sentence_and_checksum_counts(name):
    src = NmeaLog(GPSD / f"{name}.log")
    src.read_all()
    ok, bad = SENTENCES[name]
    assert sum(src.sentences.values()) == ok
    assert src.rejections["bad_checksum"] == bad


def test_triton400_malformed_gga_and_isync_collision():
    tri = NmeaLog(GPSD / "triton400.log")
    assert len(tri.read_all()) == 4
    assert tri.rejections.counts == {"bad_checksum": 1}
    assert tri.rejections.examples["bad_checksum"] == ["triton400.log:19"]  # `$GPGGA,030130$GPGLL,...`
    isy = NmeaLog(GPSD / "isync.log")
    fixes = isy.read_all()
    assert len(fixes) == 12 and all(f.status == GnssStatus.SBAS for f in fixes)
    assert isy.rejections.counts == {"bad_checksum": 1, "not_a_sentence": 1}
    assert isy.rejections.examples["bad_checksum"] == ["isync.log:54"]  # GSV with a PTNTA injected
    assert isy.rejections.examples["not_a_sentence"] == ["isync.log:55"]  # the GSV's tail


def test_garmin_fix_loss_and_dead_reckoning_are_counted():
    src = NmeaLog(GPSD / "garmin-10x.log")
    fixes = src.read_all()
    # GGA qualities {1: 9, 6: 1, 0: 4} (SOURCE.md); RMC void on the 5 epochs without a fix
    assert len(fixes) == 9 and {f.status for f in fixes} == {GnssStatus.SINGLE}
    assert src.rejections.counts == {"no_fix": 4, "dead_reckoning": 1, "rmc_void": 5}
    f0 = fixes[0]
    assert f0.origin == "garmin-10x.log:10"
    # 165007.000 on 180710, 4143.6058 N 08338.0778 W, 204.3 m MSL, geoid -33.7 m
    assert f0.t == calendar.timegm((2010, 7, 18, 16, 50, 7))
    assert f0.lat == pytest.approx(41 + 43.6058 / 60, abs=1e-12)
    assert f0.lon == pytest.approx(-(83 + 38.0778 / 60), abs=1e-12)
    assert f0.alt == pytest.approx(204.3 - 33.7) and f0.alt_msl == 204.3 and f0.geoid_sep == -33.7
    assert f0.num_satellites == 6 and f0.hdop == 1.5 and f0.vdop == 2.4 and f0.pdop == 2.8 and f0.fix_mode == 3
    assert f0.speed_mps == pytest.approx(0.55 * 1852 / 3600) and f0.course_rad == pytest.approx(math.radians(36.58))
    # no GST: covariance from DOPs x UERE 3 m, horizontal split on E and N
    assert f0.cov_source == "dop"
    np.testing.assert_allclose(f0.covariance_enu, np.diag([(1.5 * 3) ** 2 / 2, (1.5 * 3) ** 2 / 2, (2.4 * 3) ** 2]))
    f5 = NmeaLog(GPSD / "garmin-10x.log", uere_m=5.0).read_all()[0]
    assert f5.covariance_enu[0, 0] == pytest.approx((1.5 * 5) ** 2 / 2)


def test_gst_gives_the_covariance_and_dgps_status():
    fixes = NmeaLog(GPSD / "skytraq-dgps.log").read_all()
    assert len(fixes) == 96 and all(f.status == GnssStatus.SBAS for f in fixes)
    f0 = fixes[0]
    # $GPGST,213121.000,16.1,22.2,10.2,2.0,0.4,0.6,1.4: lat 0.4, lon 0.6, alt 1.4 m
    assert f0.cov_source == "gst"
    np.testing.assert_allclose(f0.covariance_enu, np.diag([0.6**2, 0.4**2, 1.4**2]))
    assert f0.t == calendar.timegm((2016, 4, 7, 21, 31, 21))
    assert all(f.cov_source == "gst" for f in fixes)


def test_ac12_crazy_zda_times_do_not_move_the_fixes():
    src = NmeaLog(GPSD / "ac12.log")
    fixes = src.read_all()
    # GGA/RMC run 193221..193227 in order; only ZDA is 2 s ahead: it lends its date, not its time
    assert [f.time_of_day for f in fixes] == [19 * 3600 + 32 * 60 + s for s in range(21, 28)]
    assert np.all(np.diff([f.t for f in fixes]) == 1.0)
    assert src.stats["zda_time_mismatch"] == 6 and src.rejections.total() == 0


def test_time_backwards_and_midnight_rollover(tmp_path):
    def s(body: str) -> str:
        return f"${body}*{nmea_checksum(body):02X}"

    gga = "GPGGA,{},4143.6058,N,08338.0778,W,1,06,1.5,204.3,M,-33.7,M,,"
    lines = [
        s("GPRMC,235958.00,A,4143.6058,N,08338.0778,W,0.0,0.0,311220,,,A"),
        s(gga.format("235958.00")),
        s(gga.format("235959.00")),
        s(gga.format("235957.00")),  # goes back: rejected
        s(gga.format("000000.00")),  # next day, before any new date sentence
        s(gga.format("000001.00")).replace("*", "0*"),  # damaged: bad checksum
    ]
    p = tmp_path / "cut.nmea"
    p.write_text("\n".join(lines) + "\n")
    src = open_source(p)
    assert isinstance(src, NmeaLog)
    fixes = src.read_all()
    t0 = calendar.timegm((2020, 12, 31, 23, 59, 58))
    assert [f.t - t0 for f in fixes] == [0.0, 1.0, 2.0]
    assert src.rejections.counts == {"time_backwards": 1, "bad_checksum": 1}
    assert src.rejections.examples["time_backwards"] == ["cut.nmea:4"]


def test_bad_fields_are_named(tmp_path):
    def s(body: str) -> str:
        return f"${body}*{nmea_checksum(body):02X}"

    lines = [
        s("GPGGA,120000.00,41x3.6058,N,08338.0778,W,1,06,1.5,204.3,M,-33.7,M,,"),
        s("GPGGA,120001.00,4143.6058,Q,08338.0778,W,1,06,1.5,204.3,M,-33.7,M,,"),
        s("GPGGA,120002.00,4143.6058,N,08338.0778,W,X,06,1.5,204.3,M,-33.7,M,,"),
        s("GPGGA,120003.00,,,,,1,06,1.5,204.3,M,-33.7,M,,"),
        s("GPGGA,120004.00,4143.6058,N"),
        s("GPGGA,120005.00,4143.6058,N,08338.0778,W,5,06,1.5,204.3,M,,M,,"),
    ]
    p = tmp_path / "bad.nmea"
    p.write_text("\n".join(lines) + "\n")
    src = NmeaLog(p)
    fixes = src.read_all()
    assert len(fixes) == 1 and fixes[0].status == GnssStatus.RTK_FLOAT and fixes[0].alt == 204.3
    assert src.stats["alt_without_geoid_sep"] == 1
    assert src.rejections.counts == {"bad_field": 3, "missing_position": 1, "bad_field_count": 1}
    assert src.rejections.examples["bad_field"] == [
        "bad.nmea:1 GGA.lat='41x3.6058'", "bad.nmea:2 GGA.lat_dir='Q'", "bad.nmea:3 GGA.quality='X'",
    ]


def test_gnss_lib_py_checksum_files():
    good = NmeaLog(LIB / "nmea" / "nmea_w_correct_checksum.nmea")
    gf = good.read_all()
    assert len(gf) == 2 and good.rejections.total() == 0 and good.date_known
    assert gf[0].t == calendar.timegm((2020, 5, 14, 22, 1, 34)) and gf[1].t - gf[0].t == pytest.approx(0.1)
    assert gf[0].speed_mps == 0.0 and gf[0].course_rad == pytest.approx(math.radians(192.8))

    wrong = NmeaLog(LIB / "nmea" / "nmea_w_wrong_checksum.nmea")
    wf = wrong.read_all()
    assert wrong.rejections.counts == {"bad_checksum": 2}  # both RMCs
    assert len(wf) == 2 and all(f.speed_mps is None for f in wf)
    assert not wrong.date_known and wf[0].t == 22 * 3600 + 1 * 60 + 34.0  # seconds of the UTC day only
    assert wrong.stats["no_date"] == 2

    none = NmeaLog(LIB / "nmea" / "nmea_no_checksum.nmea")  # default "auto": a file with no checksums at all
    nf = none.read_all()
    assert len(nf) == 2 and none.stats["no_checksum_accepted"] == 4 and none.rejections.total() == 0
    assert [f.lat for f in nf] == [f.lat for f in gf]
    strict = NmeaLog(LIB / "nmea" / "nmea_no_checksum.nmea", checksum="require")
    assert strict.read_all() == [] and strict.rejections.counts == {"no_checksum": 4}


def test_missing_checksum_in_a_checksummed_file_is_rejected(tmp_path):
    body = "GPGGA,120000.00,4143.6058,N,08338.0778,W,1,06,1.5,204.3,M,-33.7,M,,"
    p = tmp_path / "mixed.nmea"
    p.write_text(f"${body}*{nmea_checksum(body):02X}\n" + "$" + body.replace("120000", "120001") + "\n")
    src = NmeaLog(p)
    assert len(src.read_all()) == 1 and src.rejections.counts == {"no_checksum": 1}
    opt = NmeaLog(p, checksum="optional")
    assert len(opt.read_all()) == 2 and opt.stats["no_checksum_accepted"] == 1


def test_android_nmea_lines():
    path = LIB / "android" / "nmea" / "pixel6.nmea"
    src = NmeaLog(path)
    fixes = src.read_all()
    assert len(fixes) == 48 and src.rejections.total() == 0
    assert all(isinstance(f, NmeaFix) for f in fixes)
    host = [int(ln.rsplit(",", 1)[1]) / 1000 for ln in path.read_text().splitlines() if ln.startswith("NMEA,$GPGGA")]
    assert len(host) == 48
    # the GGA UTC time against the phone's clock at reception: within a second
    assert max(abs(f.t - h) for f, h in zip(fixes, host)) < 1.0
    f0 = fixes[0]
    assert f0.t == calendar.timegm((2023, 11, 7, 23, 42, 57)) and f0.num_satellites == 24
    assert f0.alt == pytest.approx(51.9 - 28.4) and f0.speed_mps == 0.0 and f0.course_rad is None


def test_open_source_picks_nmea_for_gpsd_logs():
    src = open_source(GPSD / "haicom-305N.log")
    assert isinstance(src, NmeaLog)
    assert not NmeaLog.can_open(DATA / "radish_2d_laser" / "aces.clf.bz2")
