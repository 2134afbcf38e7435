"""Satellite states from broadcast ephemeris in local RINEX navigation files (gnss-lib-py's Keplerian model).

Raw logs without satellite states (GnssLogger ``Raw``, u-blox RAWX, RINEX observations) need them
from ephemeris. gnss-lib-py would download the day's file; here only files the user gives are read
(no network), and a satellite with no ephemeris near its epoch keeps NaN states: the frontend counts
it ``no_ephemeris``. GPS, Galileo, BeiDou and QZSS records (Keplerian) are propagated; GLONASS
(a state-vector integration) is not.

Transmit time is the receive time minus pseudorange / c: a receiver clock bias b moves every
satellite along its track by v * b / c (0.8 m of range rate error per millisecond of bias at most),
which the epoch's clock bias absorbs almost entirely; phones and u-blox receivers steer theirs
below a millisecond.
"""

from __future__ import annotations

import dataclasses
import warnings
from pathlib import Path
from typing import Sequence

import numpy as np

from ..types import RawGnssEpoch
from .constants import C

__all__ = ["BroadcastEphemeris", "KEPLERIAN"]

KEPLERIAN = {"gps": "G", "galileo": "E", "beidou": "C", "qzss": "J"}
_MAX_AGE_MS = 2 * 3600 * 1000.0  # GPS fit interval is 4 h around t_oe


class BroadcastEphemeris:
    """Every Keplerian record of the given navigation files, queried per epoch."""

    def __init__(self, paths: Sequence[str | Path]) -> None:
        from gnss_lib_py.parsers.rinex_nav import RinexNav

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self.nav = RinexNav([str(p) for p in paths])
        self.ids = np.asarray(self.nav["gnss_sv_id"]).astype(str)
        self.toc_ms = np.asarray(self.nav["gps_millis"], dtype=np.float64)
        self.drift = np.asarray(self.nav["SVclockDrift"], dtype=np.float64)

    def fill(self, ep: RawGnssEpoch) -> RawGnssEpoch:
        """The epoch with NaN satellite states filled where an ephemeris within 2 h of it exists."""
        from gnss_lib_py.utils.sv_models import find_sv_states

        need = ~np.all(np.isfinite(ep.sat_pos_ecef), axis=1) & np.isfinite(ep.pseudorange_m)
        rows, recs = [], []
        t_ms = ep.gps_time_s * 1000.0
        for i in np.flatnonzero(need):
            ch = KEPLERIAN.get(str(ep.constellation[i]))
            if ch is None:
                continue
            m = np.flatnonzero(self.ids == f"{ch}{int(ep.sv_id[i]):02d}")
            if len(m) == 0:
                continue
            j = m[np.argmin(np.abs(self.toc_ms[m] - t_ms))]
            if abs(self.toc_ms[j] - t_ms) > _MAX_AGE_MS:
                continue
            rows.append(i)
            recs.append(j)
        if not rows:
            return ep
        rows_a = np.asarray(rows)
        tx_ms = t_ms - ep.pseudorange_m[rows_a] / C * 1000.0
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            st = find_sv_states(tx_ms, self.nav.copy(cols=recs))
        pos, vel = ep.sat_pos_ecef.copy(), ep.sat_vel_ecef.copy()
        clk, dft = ep.sat_clock_m.copy(), ep.sat_clock_drift_mps.copy()
        pos[rows_a] = np.stack([np.asarray(st[f"{a}_sv_m"], float) for a in "xyz"], axis=1)
        vel[rows_a] = np.stack([np.asarray(st[f"v{a}_sv_mps"], float) for a in "xyz"], axis=1)
        clk[rows_a] = np.asarray(st["b_sv_m"], float)
        dft[rows_a] = C * self.drift[np.asarray(recs)]
        return dataclasses.replace(ep, sat_pos_ecef=pos, sat_vel_ecef=vel, sat_clock_m=clk, sat_clock_drift_mps=dft)
