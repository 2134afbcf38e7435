"""Propagation corrections where the source gives none: Earth rotation, troposphere, ionosphere.

The sources differ: GSDC derived files carry their own iono/tropo/satellite clock per row, a u-blox
RAWX or a RINEX observation carries none. The models here are standard and small:

* Earth rotation (Sagnac): a satellite position at transmit time, in the ECEF frame of that time, is
  rotated about z by omega_e * tau into the frame of reception (up to 30 m of range otherwise).
* Troposphere: Saastamoinen's zenith delay with a standard atmosphere at the receiver height and
  the 1/sin(el) mapping with Black & Eisner's low-elevation term (decimetres at 15 deg).
* Ionosphere: a single-layer model (350 km shell) with a configured vertical delay at L1, scaled by
  1/f^2 to the signal: a Klobuchar-free default that takes the elevation-dependent part (the common
  part goes into the clock bias anyway).
"""

from __future__ import annotations

import numpy as np

from .constants import F_L1, OMEGA_E

__all__ = ["earth_rotation", "tropo_saastamoinen", "iono_single_layer"]

_RE = 6371e3
_SHELL = 350e3


def earth_rotation(sat_ecef: np.ndarray, travel_time_s: np.ndarray) -> np.ndarray:
    """Rotate transmit-time ECEF positions (or velocities) into the reception-time frame."""
    th = OMEGA_E * np.asarray(travel_time_s, dtype=np.float64)
    c, s = np.cos(th), np.sin(th)
    p = np.asarray(sat_ecef, dtype=np.float64)
    out = p.copy()
    out[:, 0] = c * p[:, 0] + s * p[:, 1]
    out[:, 1] = -s * p[:, 0] + c * p[:, 1]
    return out


def tropo_saastamoinen(el_rad: np.ndarray, height_m: float, lat_rad: float, humidity: float = 0.5) -> np.ndarray:
    """Slant tropospheric delay (m): Saastamoinen zenith delays, standard atmosphere, simple mapping."""
    h = float(np.clip(height_m, -500.0, 9000.0))
    p = 1013.25 * (1.0 - 2.2557e-5 * h) ** 5.2568  # hPa
    T = 15.0 - 6.5e-3 * h + 273.15  # K
    e = 6.108 * humidity * np.exp((17.15 * T - 4684.0) / (T - 38.45))  # hPa water vapour
    f = 1.0 - 0.00266 * np.cos(2 * lat_rad) - 0.00028 * h / 1000.0
    zhd = 0.0022768 * p / f
    zwd = 0.002277 * (1255.0 / T + 0.05) * e
    el = np.clip(np.asarray(el_rad, dtype=np.float64), np.radians(2.0), np.pi / 2)
    m = 1.001 / np.sqrt(0.002001 + np.sin(el) ** 2)  # Black & Eisner
    return (zhd + zwd) * m


def iono_single_layer(el_rad: np.ndarray, freq_hz: np.ndarray, zenith_l1_m: float) -> np.ndarray:
    """Slant ionospheric code delay (m): the thin-shell obliquity factor times a vertical delay at L1."""
    el = np.asarray(el_rad, dtype=np.float64)
    obliq = 1.0 / np.sqrt(1.0 - (_RE * np.cos(el) / (_RE + _SHELL)) ** 2)
    return zenith_l1_m * obliq * (F_L1 / np.asarray(freq_hz, dtype=np.float64)) ** 2

