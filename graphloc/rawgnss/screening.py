"""Per-satellite screening of one epoch: every row is kept or rejected with its reason.

Order, and why: unusable rows first (no pseudorange, no satellite state: ``bad_pseudorange``,
``no_ephemeris``), then weak signals (``low_cn0``), then a single-epoch solution with the worst
residual removed while it is kilometres off (``off_consensus``: a wrong millisecond ambiguity or
a bad ephemeris is 300 km, no kernel should see it), then the elevation mask at that position
(``below_elevation_mask``). The atmosphere models need the elevation, so the solution is redone
with them. With too few satellites for a solution an approximate position (the graph's estimate)
stands in, so a canyon epoch with two or three satellites still reaches the graph.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from ..config.raw_gnss import RawGnssConfig
from ..types import RawGnssEpoch
from .constants import C, clock_group, signal_frequency
from .corrections import earth_rotation, iono_single_layer, tropo_saastamoinen
from .frames import EnuFrame, az_el
from .wls import WlsResult, solve_wls

__all__ = ["ScreenedEpoch", "screen_epoch", "REASONS"]

REASONS = ("bad_pseudorange", "no_ephemeris", "low_cn0", "off_consensus", "below_elevation_mask")


@dataclass
class ScreenedEpoch:
    epoch: RawGnssEpoch
    keep: np.ndarray  # bool per row
    reason: np.ndarray  # '' where kept
    rho_m: np.ndarray  # corrected pseudorange: + satellite clock - ISRB - iono - tropo
    sigma_m: np.ndarray
    sat_ecef: np.ndarray  # Earth rotation applied (reception-time frame)
    sat_vel_ecef: np.ndarray
    groups: np.ndarray  # receiver clock group per row
    az_rad: np.ndarray = field(default_factory=lambda: np.zeros(0))
    el_rad: np.ndarray = field(default_factory=lambda: np.zeros(0))
    wls: Optional[WlsResult] = None
    position_ecef: Optional[np.ndarray] = None  # the solution (or the approximate position) used to screen
    ok: bool = True
    why: str = ""

    @property
    def n_kept(self) -> int:
        return int(self.keep.sum())


def _nan0(a: np.ndarray) -> np.ndarray:
    return np.where(np.isfinite(a), a, 0.0)


def screen_epoch(ep: RawGnssEpoch, cfg: RawGnssConfig, approx_ecef: Optional[np.ndarray] = None) -> ScreenedEpoch:
    n = ep.n_sat
    reason = np.array([""] * n, dtype=object)
    pr = ep.pseudorange_m
    reason[~np.isfinite(pr) | (pr <= 1e6) | (pr > 1e8)] = "bad_pseudorange"
    no_state = ~np.all(np.isfinite(ep.sat_pos_ecef), axis=1)
    reason[(reason == "") & no_state] = "no_ephemeris"
    cn0 = ep.cn0_dbhz
    reason[(reason == "") & np.isfinite(cn0) & (cn0 < cfg.cn0_min_dbhz)] = "low_cn0"
    sig = np.where(np.isfinite(ep.pseudorange_sigma_m) & (ep.pseudorange_sigma_m > 0),
                   ep.pseudorange_sigma_m * cfg.sigma_scale, cfg.sigma_default_m)
    sig = np.maximum(sig, cfg.sigma_floor_m)
    groups = clock_group(ep.constellation, ep.signal, np.isfinite(ep.isrb_m))
    rho_base = pr + _nan0(ep.sat_clock_m) - _nan0(ep.isrb_m)
    iono, tropo = ep.iono_m.copy(), ep.tropo_m.copy()
    sat = np.where(np.isfinite(ep.sat_pos_ecef), ep.sat_pos_ecef, 0.0)
    vel = np.where(np.isfinite(ep.sat_vel_ecef), ep.sat_vel_ecef, 0.0)
    out = ScreenedEpoch(ep, reason == "", reason, rho_base.copy(), sig, sat.copy(), vel, groups)

    def rho_now() -> np.ndarray:
        return rho_base - _nan0(iono) - _nan0(tropo)

    # 1. consensus: worst residual out while kilometres off
    cand = reason == ""
    pos = None
    wls = None
    while cand.sum() >= 1:
        idx = np.flatnonzero(cand)
        w = solve_wls(sat[idx], rho_now()[idx], sig[idx], groups[idx], x0=approx_ecef)
        if w.ok:
            res = np.abs(w.residuals_m)
            if len(idx) > 3 + len(w.bias_m) and res.max() > cfg.consensus_m:
                cand[idx[int(np.argmax(res))]] = False
                reason[idx[int(np.argmax(res))]] = "off_consensus"
                continue
            pos, wls = w.position_ecef, w
        elif approx_ecef is not None:
            pos = np.asarray(approx_ecef, dtype=np.float64)
            r = rho_now()[idx] - np.linalg.norm(sat[idx] - pos, axis=1)
            for g in set(groups[idx]):
                m = groups[idx] == g
                r[m] -= np.median(r[m])
            bad = np.abs(r) > cfg.consensus_m
            cand[idx[bad]] = False
            reason[idx[bad]] = "off_consensus"
        break
    if pos is None:
        out.keep, out.reason, out.ok = reason == "", reason, False
        out.why = "too_few_satellites" if (reason == "").sum() < 4 else "no_solution"
        return out
    # 2. elevation, atmosphere, Earth rotation at that position
    frame = EnuFrame.at_ecef(pos)
    tau = np.linalg.norm(sat - pos, axis=1) / C
    sat_r = earth_rotation(sat, tau)
    vel_r = earth_rotation(vel, tau)
    az, el = az_el(np.zeros(3), frame.to_enu(sat_r))
    reason[(reason == "") & (el < np.radians(cfg.elevation_mask_deg))] = "below_elevation_mask"
    no_tropo = ~np.isfinite(tropo)
    tropo[no_tropo] = tropo_saastamoinen(el[no_tropo], frame.datum.h0, math.radians(frame.datum.lat0))
    no_iono = ~np.isfinite(iono)
    iono[no_iono] = iono_single_layer(el[no_iono], signal_frequency(ep.signal[no_iono]), cfg.iono_zenith_l1_m)
    if cfg.elevation_weighting:
        sig = sig / np.sin(np.clip(el, np.radians(5.0), np.pi / 2))
    keep = reason == ""
    out.keep, out.reason, out.rho_m, out.sigma_m = keep, reason, rho_now(), sig
    out.sat_ecef, out.sat_vel_ecef, out.az_rad, out.el_rad = sat_r, vel_r, az, el
    out.position_ecef = pos
    idx = np.flatnonzero(keep)
    if len(idx):
        w2 = solve_wls(ep.sat_pos_ecef[idx], out.rho_m[idx], sig[idx], groups[idx], x0=pos)
        out.wls = w2 if w2.ok else wls
        if w2.ok:
            out.position_ecef = w2.position_ecef
    return out
