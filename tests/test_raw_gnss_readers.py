"""Raw-GNSS readers on the bundled files, and every kind of bad record counted exactly on a corrupted copy."""

from __future__ import annotations

import csv
import io
import warnings
from pathlib import Path

import numpy as np
import pytest

from graphloc.config.raw_gnss import RawGnssConfig
from graphloc.core.rejections import LogReadError
from graphloc.frontend.base import FrontendContext
from graphloc.frontend.raw_gnss import RawGnssFrontend
from graphloc.io.raw_gnss_android import AndroidGnssLoggerRaw, GsdcDerived2021, GsdcDeviceGnss
from graphloc.io.raw_gnss_ubx import SmartLocCsv, UbxRawx
from graphloc.io.source import open_source

DATA = Path(__file__).resolve().parents[1] / "data" / "gnss_raw"
pytestmark = pytest.mark.filterwarnings("ignore")


def _rows(path: Path) -> list[dict]:
    return list(csv.DictReader(open(path, encoding="utf8")))


def test_gsdc_2022_epochs_and_a_known_satellite():
    src = open_source(DATA / "gsdc2022_device_gnss.csv")
    assert isinstance(src, GsdcDeviceGnss)
    eps = src.read_all()
    assert len(eps) == 6 and [e.n_sat for e in eps] == [39] * 6
    first = _rows(DATA / "gsdc2022_device_gnss.csv")[0]
    e = eps[0]
    assert e.t == pytest.approx(int(first["utcTimeMillis"]) / 1000.0, abs=1e-6)
    assert (e.constellation[0], e.sv_id[0], e.signal[0]) == ("gps", 2, "l1")
    assert e.pseudorange_m[0] == pytest.approx(float(first["RawPseudorangeMeters"]), abs=1e-6)
    assert e.range_rate_mps[0] == pytest.approx(float(first["PseudorangeRateMetersPerSecond"]), abs=1e-9)
    assert e.sat_pos_ecef[0, 0] == pytest.approx(float(first["SvPositionXEcefMeters"]), abs=1e-6)
    assert e.cn0_dbhz[0] == pytest.approx(43.507, abs=1e-3)
    assert e.receiver_ecef is not None and e.clock_discontinuity == 16
    assert dict(zip(*np.unique(np.concatenate([x.constellation for x in eps]), return_counts=True))) == {
        "beidou": 54, "galileo": 72, "glonass": 18, "gps": 78, "qzss": 12}


def test_gsdc_2021_derived():
    src = open_source(DATA / "gsdc2021_pixel4_derived.csv")
    assert isinstance(src, GsdcDerived2021)
    eps = src.read_all()
    assert [e.n_sat for e in eps] == [28, 29, 29, 27, 28, 29]
    assert np.all(np.isnan(eps[0].range_rate_mps)) and eps[0].receiver_ecef is None
    assert np.all(np.isfinite(eps[0].iono_m)) and np.all(np.isfinite(eps[0].sat_pos_ecef))


def test_android_raw_without_ephemeris_counts_every_satellite():
    src = open_source(DATA / "android_pixel7_gnsslogger.txt")
    assert isinstance(src, AndroidGnssLoggerRaw)
    eps = src.read_all()
    assert len(eps) == 6 and sum(e.n_sat for e in eps) == 180 - src.rejections["gnss_lib_py_measurement_filter"]
    fe = RawGnssFrontend(RawGnssConfig(), FrontendContext())
    for e in eps:
        fe.push(e)
    n = sum(e.n_sat for e in eps)
    # gnss-lib-py 1.1.0 builds GLONASS arrival times a day off here: 2.6e13 m pseudoranges, caught first
    glo = sum(int((e.constellation == "glonass").sum()) for e in eps)
    assert glo == 36 and fe.rejections["bad_pseudorange"] == glo
    assert fe.rejections["no_ephemeris"] == n - glo == 135 and fe.accepted == 0
    assert fe.rejections["epoch_too_few_satellites"] == 6


def test_gnsslogger_v2_without_code_type_is_a_clear_error(tmp_path):
    bad = tmp_path / "old.txt"
    text = (DATA / "android_pixel7_gnsslogger.txt").read_text().replace(",CodeType", ",CodeTypeX")
    bad.write_text(text)
    with pytest.raises(LogReadError, match="old.txt"):
        AndroidGnssLoggerRaw(bad).read_all()


def test_smartloc_labels_beside_the_stream():
    src = open_source(DATA / "smartloc_berlin1_rawx.csv")
    assert isinstance(src, SmartLocCsv)
    eps = src.read_all()
    assert len(eps) == 12
    e = eps[0]
    assert (e.constellation[0], e.sv_id[0]) == ("gps", 12)
    assert e.pseudorange_m[0] == pytest.approx(19834597.8712713, abs=1e-6)
    assert e.cn0_dbhz[0] == 50.0 and e.pseudorange_sigma_m[0] == pytest.approx(0.32)
    # GPS L1: range rate = -lambda * Doppler (222.1658 Hz)
    assert e.range_rate_mps[0] == pytest.approx(-222.1658 * 299792458.0 / 1575.42e6, rel=1e-9)
    assert np.all(np.isnan(e.sat_pos_ecef))  # RAWX carries no ephemeris
    assert len(src.nlos_labels[e.t]) == e.n_sat and set(np.unique(src.nlos_labels[e.t])) <= {0, 1, 2}


def test_ubx_rawx_written_by_pyubx2_reads_back(tmp_path):
    from pyubx2 import GET, UBXMessage

    def rawx(tow: float, valid2: int) -> bytes:
        return UBXMessage("RXM", "RXM-RAWX", GET, rcvTow=tow, week=2300, leapS=18, numMeas=2, recStat=1,
                          prMes_01=2.1e7, doMes_01=-1000.0, gnssId_01=0, svId_01=5, sigId_01=0, freqId_01=0,
                          cno_01=44, prStd_01=3, doStd_01=2, prValid_01=1,
                          prMes_02=2.3e7, doMes_02=500.0, gnssId_02=6, svId_02=9, sigId_02=0, freqId_02=10,
                          cno_02=31, prStd_02=5, doStd_02=2, prValid_02=valid2).serialize()

    p = tmp_path / "log.ubx"
    p.write_bytes(rawx(100.0, 1) + rawx(100.2, 0) + rawx(100.2, 1))
    src = open_source(p)
    assert isinstance(src, UbxRawx)
    eps = src.read_all()
    assert len(eps) == 2  # the third repeats the second's time
    assert src.rejections["rawx_pr_invalid"] == 1 and src.rejections["duplicate_stamp"] == 1
    e = eps[0]
    assert list(e.constellation) == ["gps", "glonass"] and list(e.signal) == ["l1", "g1"]
    assert e.pseudorange_sigma_m.tolist() == pytest.approx([0.08, 0.32])
    # GLONASS slot k = freqId - 7 = 3: 1602 MHz + 3 * 0.5625 MHz
    assert e.range_rate_mps[1] == pytest.approx(-500.0 * 299792458.0 / (1602e6 + 3 * 0.5625e6), rel=1e-12)
    assert e.gps_time_s == 2300 * 604800 + 100.0 and e.t == pytest.approx(e.gps_time_s + 315964800 - 18)


def _corrupted_copy(tmp_path: Path) -> Path:
    """GSDC 2022 with: epoch 0 GPS 12 300 km long; epoch 1 two satellites without position; epochs 3-5 all
    pseudoranges 60 km long (a 200 us receiver clock step)."""
    text = (DATA / "gsdc2022_device_gnss.csv").read_text()
    rows = list(csv.reader(io.StringIO(text)))
    head, body = rows[0], rows[1:]
    pr, sx = head.index("RawPseudorangeMeters"), head.index("SvPositionXEcefMeters")
    body[3][pr] = repr(float(body[3][pr]) + 3.0e5)
    body[39 + 0][sx] = ""
    body[39 + 13][sx] = ""
    for r in body[3 * 39:]:
        if r[pr]:
            r[pr] = repr(float(r[pr]) + 6.0e4)
    out = tmp_path / "device_gnss.csv"
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerows([head, *body])
    out.write_text(buf.getvalue())
    return out


def test_rejections_counted_exactly_on_a_corrupted_copy(tmp_path):
    from graphloc.frontend.raw_gnss import solve_raw_only

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        clean, _, _ = solve_raw_only(GsdcDeviceGnss(DATA / "gsdc2022_device_gnss.csv").read_all())
        fe, _, _ = solve_raw_only(GsdcDeviceGnss(_corrupted_copy(tmp_path)).read_all())
    assert dict(clean.rejections.counts) == {"bad_pseudorange": 80, "below_elevation_mask": 12}
    assert dict(fe.rejections.counts) == {"bad_pseudorange": 80, "below_elevation_mask": 12, "off_consensus": 1,
                                          "no_ephemeris": 2, "clock_jump": 1}
    assert len(fe.attached()) == 6


def test_rinex3_observation_file():
    from graphloc.io.raw_gnss_rinex import RinexObs3

    src = open_source(DATA / "rinex3_mixed_sample.rnx")
    assert isinstance(src, RinexObs3)
    eps = src.read_all()
    assert len(eps) == 1
    e = eps[0]
    assert list(e.constellation) == ["gps"] * 5 + ["glonass"] * 3
    assert e.sv_id.tolist() == [7, 13, 20, 31, 32, 11, 19, 23]
    # G 7's C1C (the fifth GPS observable of the header's list) and R11's C1C, as in the file
    assert e.pseudorange_m[0] == pytest.approx(25342359.370) and e.pseudorange_m[5] == pytest.approx(25116253.066)
    assert e.cn0_dbhz[5] == 38.0 and np.isnan(e.cn0_dbhz[0])  # GPS has S1P, not S1C: no C/N0 of its C1C signal
    # 2010-03-05 00:00:30 GPS time; UTC was 15 s behind then
    assert e.gps_time_s == 951782430.0 and e.t == pytest.approx(1267747215.0)
