"""Satellite states from a local broadcast-ephemeris file, checked against the states GSDC ships."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from graphloc.config.raw_gnss import RawGnssConfig
from graphloc.core.rejections import LogReadError
from graphloc.frontend.raw_gnss import solve_raw_only
from graphloc.io.raw_gnss_android import AndroidGnssLoggerRaw, GsdcDeviceGnss
from graphloc.rawgnss.ephemeris import BroadcastEphemeris

DATA = Path(__file__).resolve().parents[1] / "data" / "gnss_raw"
pytestmark = pytest.mark.filterwarnings("ignore")


def _stripped(ep):
    """The epoch as a raw log has it: no satellite position, velocity or clock."""
    n = ep.n_sat
    return dataclasses.replace(ep, sat_pos_ecef=np.full((n, 3), np.nan), sat_vel_ecef=np.full((n, 3), np.nan),
                               sat_clock_m=np.full(n, np.nan), sat_clock_drift_mps=np.full(n, np.nan))


def test_broadcast_states_match_the_files_own():
    eph = BroadcastEphemeris([DATA / "brdc1190.21n"])
    ep = GsdcDeviceGnss(DATA / "gsdc2022_device_gnss.csv").read_all()[0]
    got = eph.fill(_stripped(ep))
    filled = np.all(np.isfinite(got.sat_pos_ecef), axis=1)
    gps = (ep.constellation == "gps") & np.isfinite(ep.pseudorange_m)
    assert np.array_equal(filled, gps) and filled.sum() == 10  # the file is GPS only
    # same orbits: metres along track (the transmit-time estimate), velocity and L1 clock to the mm
    assert np.linalg.norm(got.sat_pos_ecef[filled] - ep.sat_pos_ecef[filled], axis=1).max() < 4.0
    assert np.linalg.norm(got.sat_vel_ecef[filled] - ep.sat_vel_ecef[filled], axis=1).max() < 0.01
    l1 = filled & (ep.signal == "l1")
    assert np.abs(got.sat_clock_m[l1] - ep.sat_clock_m[l1]).max() < 0.01


def test_gps_only_solution_from_ephemeris_is_as_good_as_from_the_files_states():
    from test_raw_gnss_solve import _horizontal_errors, _truth_2022

    eph = BroadcastEphemeris([DATA / "brdc1190.21n"])
    eps = GsdcDeviceGnss(DATA / "gsdc2022_device_gnss.csv").read_all()
    ours = [eph.fill(_stripped(e)) for e in eps]
    theirs = [e.subset(e.constellation == "gps") for e in eps]
    fe_o, _, v_o = solve_raw_only(ours, RawGnssConfig())
    fe_t, _, v_t = solve_raw_only(theirs, RawGnssConfig())
    assert fe_o.rejections["no_ephemeris"] == 94  # every non-GPS row with a pseudorange
    g_o, _ = _horizontal_errors(fe_o, v_o, *_truth_2022())
    g_t, _ = _horizontal_errors(fe_t, v_t, *_truth_2022())
    # measured: 5.78 m (ephemeris) and 5.15 m (the file's states), nine GPS satellites an epoch, its iono/tropo kept
    assert g_o.mean() < 6.0 and abs(g_o.mean() - g_t.mean()) < 1.5


def test_ephemeris_of_another_day_fills_nothing():
    src = AndroidGnssLoggerRaw(DATA / "android_pixel7_gnsslogger.txt", nav=[DATA / "brdc1190.21n"])
    eps = src.read_all()
    assert eps and all(not np.isfinite(e.sat_pos_ecef).any() for e in eps)  # 2023 log, 2021 ephemeris


def test_missing_navigation_file_is_a_clear_error(tmp_path):
    with pytest.raises(LogReadError, match="nope.21n"):
        AndroidGnssLoggerRaw(DATA / "android_pixel7_gnsslogger.txt", nav=[tmp_path / "nope.21n"])
