"""Physical constants and the constellation / signal tables every raw-GNSS module agrees on."""

from __future__ import annotations

import numpy as np

__all__ = ["C", "OMEGA_E", "CONSTELLATIONS", "PRIMARY_SIGNALS", "SIGNAL_FREQ_HZ", "F_L1", "signal_frequency",
           "clock_group"]

C = 299_792_458.0  # m/s
OMEGA_E = 7.2921151467e-5  # rad/s, WGS84 Earth rotation rate
F_L1 = 1575.42e6

# the order fixes each constellation's clock-key slot (graph symbols), so append only
CONSTELLATIONS: tuple[str, ...] = ("gps", "glonass", "galileo", "beidou", "qzss", "sbas", "irnss")
# signals whose constellation's clock bias is "the" bias; others need their own unless an inter-signal bias is given
PRIMARY_SIGNALS = frozenset({"l1", "l1ca", "1c", "g1", "e1", "e1c", "b1i", "b1c", "j1", "s1", "i5", ""})
SIGNAL_FREQ_HZ: dict[str, float] = {
    "l1": F_L1, "l1ca": F_L1, "1c": F_L1, "e1": F_L1, "e1c": F_L1, "j1": F_L1, "b1c": F_L1, "s1": F_L1,
    "l2": 1227.60e6, "l5": 1176.45e6, "e5a": 1176.45e6, "j5": 1176.45e6, "b2a": 1176.45e6, "e5b": 1207.14e6,
    "b1i": 1561.098e6, "g1": 1602.0e6, "g2": 1246.0e6, "i5": 1176.45e6,
}


def signal_frequency(signal: np.ndarray) -> np.ndarray:
    """Carrier frequency per row (Hz); unknown signals are taken as L1 (the usual case for phones)."""
    return np.array([SIGNAL_FREQ_HZ.get(str(s).lower(), F_L1) for s in signal], dtype=np.float64)


def clock_group(constellation: np.ndarray, signal: np.ndarray, isrb_known: np.ndarray) -> np.ndarray:
    """Receiver clock slot per row: the constellation, or constellation + band where the band has its own bias.

    A phone's L5 code carries an inter-signal bias of metres to tens of metres against L1; when the
    source gives it (GSDC ``IsrbMeters``) the row joins its constellation's bias, else it gets its own.
    """
    out = []
    for c, s, k in zip(constellation, signal, isrb_known):
        s = str(s).lower()
        out.append(str(c) if (k or s in PRIMARY_SIGNALS) else f"{c}:{s}")
    return np.array(out, dtype=object)
