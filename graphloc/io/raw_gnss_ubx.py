"""u-blox raw measurements: UBX ``RXM-RAWX`` (pyubx2) and the smartLoc CSV export of the same records.

``RXM-RAWX`` gives per signal the pseudorange, its standard deviation (0.01 m * 2^prStd), Doppler
(Hz, positive approaching: range rate = -lambda * Doppler), C/N0 and tracking flags. It carries
no satellite states: broadcast ephemeris lives in ``RXM-SFRBX`` subframes, which would need a
navigation-message decoder per constellation, not written here; so the states come from local RINEX
navigation files of the same day (``nav=``, ``rawgnss.ephemeris``) or stay NaN, and the frontend
counts each such satellite ``no_ephemeris``. Rows whose ``prValid`` flag is off are counted
``rawx_pr_invalid`` and dropped.

smartLoc (TU Chemnitz) ships RAWX as ``;``-separated CSV with ground truth and a per-satellite NLOS
label per row; gnss-lib-py's ``SmartLocRaw`` parses it. The labels are kept beside the stream
(``nlos_labels``: per epoch stamp, 0 LOS, 1 NLOS, 2 unknown), never inside a message, so no
estimate can read them.

Clock: UTC POSIX seconds from GPS week and receive time of week, minus the leap seconds.
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Iterator, Optional, Sequence

import numpy as np

from ..core.ordering import StampOrder
from ..core.rejections import LogReadError
from ..rawgnss.constants import C, signal_frequency
from ..types import RawGnssEpoch, Stamped
from .raw_gnss_common import EphemerisSource, epochs_from_navdata, gps_millis_to_unix_s
from .source import register_source

__all__ = ["UbxRawx", "SmartLocCsv", "UBX_GNSS", "ubx_signal"]

UBX_GNSS = {0: "gps", 1: "sbas", 2: "galileo", 3: "beidou", 5: "qzss", 6: "glonass", 7: "irnss"}
_SIG = {("gps", 0): "l1", ("gps", 3): "l2", ("gps", 4): "l2", ("gps", 6): "l5", ("gps", 7): "l5",
        ("sbas", 0): "l1", ("galileo", 0): "e1", ("galileo", 1): "e1", ("galileo", 3): "e5a", ("galileo", 4): "e5a",
        ("galileo", 5): "e5b", ("galileo", 6): "e5b", ("beidou", 0): "b1i", ("beidou", 1): "b1i",
        ("beidou", 2): "b2i", ("beidou", 3): "b2i", ("beidou", 5): "b1c", ("beidou", 6): "b1c",
        ("beidou", 7): "b2a", ("beidou", 8): "b2a", ("qzss", 0): "j1", ("qzss", 1): "j1", ("qzss", 4): "l2",
        ("qzss", 5): "l2", ("qzss", 8): "j5", ("qzss", 9): "j5", ("glonass", 0): "g1", ("glonass", 2): "g2",
        ("irnss", 0): "i5"}
_GLO_STEP = {"g1": 0.5625e6, "g2": 0.4375e6}
_WEEK_S = 604800.0


def ubx_signal(constellation: str, sig_id: int) -> str:
    return _SIG.get((constellation, int(sig_id)), f"sig{int(sig_id)}")


def _range_rate(doppler_hz: np.ndarray, signal: np.ndarray, glo_slot: np.ndarray) -> np.ndarray:
    """-lambda * Doppler, with each GLONASS FDMA channel's own frequency (slot k = freqId - 7)."""
    f = signal_frequency(signal)
    for s, step in _GLO_STEP.items():
        m = signal == s
        f[m] = f[m] + step * glo_slot[m]
    return -doppler_hz * C / f


@register_source("ubx")
class UbxRawx(EphemerisSource):
    """A u-blox binary log: one RawGnssEpoch per ``RXM-RAWX`` (other UBX/NMEA messages are skipped, counted)."""

    def __init__(self, path: str | Path, nav: Optional[Sequence[str | Path]] = None) -> None:
        super().__init__(path, nav)
        self.skipped: dict[str, int] = {}

    @classmethod
    def can_open(cls, path: Path) -> bool:
        return Path(path).is_file() and Path(path).suffix.lower() == ".ubx"

    def _messages(self) -> Iterator[Stamped]:
        from pyubx2 import UBX_PROTOCOL, UBXReader
        from pyubx2.exceptions import UBXParseError

        self.rejections = self._new_rejections()
        self.skipped = {}
        order = StampOrder()
        with open(self.path, "rb") as fh:
            rdr = UBXReader(fh, protfilter=UBX_PROTOCOL, quitonerror=0)
            k = 0
            while True:
                try:
                    raw, msg = rdr.read()
                except (UBXParseError, ValueError) as exc:
                    self.rejections.add("ubx_parse_error", f"{self.path.name}: {exc}")
                    continue
                if raw is None:
                    break
                if msg is None or msg.identity != "RXM-RAWX":
                    name = getattr(msg, "identity", "unparsed")
                    self.skipped[name] = self.skipped.get(name, 0) + 1
                    continue
                where = f"{self.path.name}:rawx{k}"
                k += 1
                ep = self._epoch(msg, where)
                if ep is None:
                    continue
                why = order.check(ep.t)
                if why is not None:
                    self.rejections.add(why, where)
                    continue
                yield ep if self.ephemeris is None else self.ephemeris.fill(ep)

    def _epoch(self, msg, where: str) -> Optional[RawGnssEpoch]:
        n = int(msg.numMeas)
        get = lambda f, i: getattr(msg, f"{f}_{i:02d}")  # noqa: E731
        rows = range(1, n + 1)
        valid = np.array([int(get("prValid", i)) == 1 for i in rows], dtype=bool)
        self.rejections.add("rawx_pr_invalid", where, int((~valid).sum()))
        cons = np.array([UBX_GNSS.get(int(get("gnssId", i)), "unknown") for i in rows], dtype=object)
        sig = np.array([ubx_signal(c, get("sigId", i)) for c, i in zip(cons, rows)], dtype=object)
        slot = np.array([int(get("freqId", i)) - 7 for i in rows], dtype=np.float64)
        dop = np.array([float(get("doMes", i)) for i in rows])
        gps_s = float(msg.week) * _WEEK_S + float(msg.rcvTow)
        unix = float(gps_millis_to_unix_s(np.array([gps_s * 1000.0]))[0])
        nan = np.full(n, np.nan)
        ep = RawGnssEpoch(
            t=unix, origin=where, gps_time_s=gps_s, constellation=cons,
            sv_id=np.array([int(get("svId", i)) for i in rows]), signal=sig,
            pseudorange_m=np.array([float(get("prMes", i)) for i in rows]),
            pseudorange_sigma_m=np.array([0.01 * 2.0 ** int(get("prStd", i)) for i in rows]),
            range_rate_mps=_range_rate(dop, sig, slot),
            range_rate_sigma_mps=np.abs(_range_rate(np.array([0.002 * 2.0 ** int(get("doStd", i)) for i in rows]),
                                                    sig, slot)),
            cn0_dbhz=np.array([float(get("cno", i)) for i in rows]),
            sat_pos_ecef=np.full((n, 3), np.nan), sat_vel_ecef=np.full((n, 3), np.nan),
            sat_clock_m=nan, sat_clock_drift_mps=nan, iono_m=nan, tropo_m=nan, isrb_m=nan)
        return ep.subset(valid)


@register_source("smartloc")
class SmartLocCsv(EphemerisSource):
    """smartLoc RAWX CSV (gnss-lib-py ``SmartLocRaw``), NLOS labels kept in ``nlos_labels``."""

    def __init__(self, path: str | Path, nav: Optional[Sequence[str | Path]] = None) -> None:
        super().__init__(path, nav)
        self.nlos_labels: dict[float, np.ndarray] = {}
        self.ground_truth: dict[float, tuple[float, float, float]] = {}  # t -> lat, lon, h (bench use only)

    @classmethod
    def can_open(cls, path: Path) -> bool:
        p = Path(path)
        if not (p.is_file() and p.suffix == ".csv"):
            return False
        with open(p, encoding="utf8", errors="replace") as fh:
            return "(prMes)" in fh.readline()

    def _messages(self) -> Iterator[Stamped]:
        from gnss_lib_py.parsers.smartloc import SmartLocRaw

        self.rejections = self._new_rejections()
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                nav = SmartLocRaw(str(self.path))
        except (KeyError, ValueError, IndexError, TypeError) as exc:
            raise LogReadError(self.path, f"gnss_lib_py SmartLocRaw cannot parse it: {exc}") from exc
        n = len(nav)
        label_row = "NLOS (0 == no, 1 == yes, 2 == No Information)"
        labels = np.asarray(nav[label_row], dtype=np.int64) if label_row in nav.rows else np.full(n, 2)
        slot = np.asarray(nav["Frequency slot - only Glonass (freqId) []"], dtype=np.float64) - 7.0
        cons = np.array([str(c).lower() for c in nav["gnss_id"]], dtype=object)
        sig = np.array([{"gps": "l1", "glonass": "g1", "galileo": "e1", "beidou": "b1i", "qzss": "j1",
                         "sbas": "l1"}.get(c, "") for c in cons], dtype=object)
        nav["signal_type"] = sig
        rr = _range_rate(np.asarray(nav["doppler_hz"], dtype=np.float64), sig, slot)
        rr_sig = np.abs(_range_rate(np.asarray(nav["doppler_sigma_hz"], dtype=np.float64), sig, slot))
        gt = np.stack([np.asarray(nav[r], dtype=np.float64) for r in ("lat_rx_gt_deg", "lon_rx_gt_deg", "alt_rx_gt_m")], 1)
        rows: list[np.ndarray] = []  # the rows of the epoch being yielded, as epochs_from_navdata grouped them

        def extra(sel: np.ndarray) -> dict:
            rows[:] = [sel]
            return {"range_rate_mps": rr[sel], "range_rate_sigma_mps": rr_sig[sel]}

        for ep in epochs_from_navdata(nav, self.path, self.rejections, extra=extra):
            sel = rows[0]
            self.nlos_labels[ep.t] = labels[sel]
            self.ground_truth[ep.t] = tuple(float(v) for v in gt[sel[0]])
            yield ep if self.ephemeris is None else self.ephemeris.fill(ep)
