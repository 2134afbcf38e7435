"""What every raw-GNSS reader shares: gnss_lib_py NavData rows -> one RawGnssEpoch per receive time.

gnss_lib_py names its rows in one convention across parsers (``raw_pr_m``, ``x_sv_m``, ``gnss_id``,
``cn0_dbhz``, ...), so one function turns any of its parsed files into epochs; each reader says
only which file and parser. Rows a source does not carry come back NaN (see ``RawGnssEpoch``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Iterator, Optional, Sequence

import numpy as np

from ..core.ordering import StampOrder
from ..core.rejections import LogReadError, Rejections
from ..types import RawGnssEpoch
from .source import LogSource

__all__ = ["EphemerisSource", "epochs_from_navdata", "gps_millis_to_unix_s", "load_ephemeris"]


def load_ephemeris(nav: Optional[Sequence[str | Path]]):
    """Broadcast ephemeris from the user's local RINEX navigation files (None: none given); a bad one is a clear
    error naming it."""
    if not nav:
        return None
    from ..rawgnss.ephemeris import BroadcastEphemeris

    for p in nav:
        if not Path(p).is_file():
            raise LogReadError(p, "navigation file not found")
    try:
        return BroadcastEphemeris(nav)
    except (KeyError, ValueError, IndexError, TypeError, AttributeError) as exc:
        raise LogReadError(str(nav[0]), f"gnss_lib_py RinexNav cannot read it: {exc}") from exc


def gps_millis_to_unix_s(gps_millis: np.ndarray) -> np.ndarray:
    """GPS milliseconds -> UTC POSIX seconds, leap seconds from gnss_lib_py's table."""
    from gnss_lib_py.utils.time_conversions import gps_to_unix_millis

    ms = np.atleast_1d(np.asarray(gps_millis, dtype=np.float64))
    return np.atleast_1d(np.asarray(gps_to_unix_millis(ms), dtype=np.float64)) / 1000.0


def _row(nav, name: str, n: int, default: float = np.nan) -> np.ndarray:
    if name in nav.rows:
        return np.asarray(nav[name], dtype=np.float64).reshape(-1)
    return np.full(n, default)


def _row_str(nav, name: str, n: int) -> np.ndarray:
    if name in nav.rows:
        return np.array([str(v).lower() for v in np.atleast_1d(nav[name])], dtype=object)
    return np.array([""] * n, dtype=object)


def epochs_from_navdata(nav, path: Path, rejections: Rejections, *, unix_s: Optional[np.ndarray] = None,
                        range_rate: str = "", range_rate_sigma: str = "", sat_clock_sign: float = 1.0,
                        receiver_rows: tuple[str, str, str] = ("x_rx_m", "y_rx_m", "z_rx_m"),
                        discontinuity: str = "", extra: Optional[Callable[[np.ndarray], dict]] = None
                        ) -> Iterator[RawGnssEpoch]:
    """Group the NavData columns by ``gps_millis`` (file order of first appearance) into epochs.

    An epoch whose time is not after the previous one is rejected (``time_backwards`` /
    ``duplicate_stamp``), as the house's one ordering rule says.
    """
    n = len(nav)
    gms = _row(nav, "gps_millis", n)
    t_unix = gps_millis_to_unix_s(gms) if unix_s is None else np.asarray(unix_s, dtype=np.float64)
    cols = {
        "constellation": _row_str(nav, "gnss_id", n),
        "sv_id": np.nan_to_num(_row(nav, "sv_id", n, -1), nan=-1).astype(np.int64),
        "signal": _row_str(nav, "signal_type", n),
        "pseudorange_m": _row(nav, "raw_pr_m", n),
        "pseudorange_sigma_m": _row(nav, "raw_pr_sigma_m", n),
        "range_rate_mps": _row(nav, range_rate, n) if range_rate else np.full(n, np.nan),
        "range_rate_sigma_mps": _row(nav, range_rate_sigma, n) if range_rate_sigma else np.full(n, np.nan),
        "cn0_dbhz": _row(nav, "cn0_dbhz", n),
        "sat_pos_ecef": np.stack([_row(nav, f"{a}_sv_m", n) for a in "xyz"], axis=1),
        "sat_vel_ecef": np.stack([_row(nav, f"v{a}_sv_mps", n) for a in "xyz"], axis=1),
        "sat_clock_m": sat_clock_sign * _row(nav, "b_sv_m", n),
        "sat_clock_drift_mps": sat_clock_sign * _row(nav, "b_dot_sv_mps", n),
        "iono_m": _row(nav, "iono_delay_m", n),
        "tropo_m": _row(nav, "tropo_delay_m", n),
        "isrb_m": _row(nav, "intersignal_bias_m", n),
    }
    rx = np.stack([_row(nav, r, n) for r in receiver_rows], axis=1)
    disc = _row(nav, discontinuity, n) if discontinuity else np.full(n, np.nan)
    order = StampOrder()
    _, first, inverse, counts = np.unique(gms, return_index=True, return_inverse=True, return_counts=True)
    rows_of = np.split(np.argsort(inverse.reshape(-1), kind="stable"), np.cumsum(counts)[:-1])  # per time, file order
    for k, u in enumerate(np.argsort(first)):
        i0, sel = first[u], rows_of[u]
        g = gms[i0]
        where = f"{path.name}:epoch{k}@gps_ms={g:.0f}"
        if not np.isfinite(g) or not np.isfinite(t_unix[i0]):
            rejections.add("bad_time", where)
            continue
        why = order.check(float(t_unix[i0]))
        if why is not None:
            rejections.add(why, where)
            continue
        r = rx[sel[0]]
        d = disc[sel[0]]
        kw = {name: a[sel] for name, a in cols.items()}
        if extra is not None:
            kw.update(extra(sel))
        yield RawGnssEpoch(t=float(t_unix[i0]), origin=where, gps_time_s=float(g) / 1000.0,
                           receiver_ecef=r if np.all(np.isfinite(r)) else None,
                           clock_discontinuity=int(d) if np.isfinite(d) else None, **kw)


class EphemerisSource(LogSource):
    """A raw-GNSS log whose records carry no satellite states: they come from RINEX navigation files
    beside it (or ``nav``), read once when the log is opened."""

    clock = "utc"

    def __init__(self, path: str | Path, nav: Optional[Sequence[str | Path]] = None) -> None:
        super().__init__(path)
        self.ephemeris = load_ephemeris(nav)
