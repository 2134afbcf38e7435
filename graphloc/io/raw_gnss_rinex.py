"""RINEX 3 observation files (georinex): one RawGnssEpoch per epoch, one row per satellite.

Per satellite the first available code of the constellation's primary band (``CODE_PRIORITY``) is
its pseudorange, with that signal's Doppler (``D..``, range rate = -lambda * Doppler) and C/N0
(``S..``). The observation file carries no satellite states: they come from local RINEX navigation
files of the same day (``nav=``, ``rawgnss.ephemeris``: GPS, Galileo, BeiDou, QZSS) or stay NaN, and
the frontend counts each such satellite ``no_ephemeris``. Satellites with no usable code are
counted ``rinex_no_code``.

Clock: RINEX epochs are GPS time (``TIME OF FIRST OBS ... GPS``): ``t`` is UTC POSIX seconds through
gnss-lib-py's leap-second table, ``gps_time_s`` the GPS seconds. GLONASS FDMA channels are not in a
RINEX 3 observation file's header for every writer: GLONASS range rates use the centre frequency
unless ``GLONASS SLOT / FRQ #`` is present.
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Iterator

import numpy as np

from ..core.ordering import StampOrder
from ..core.rejections import LogReadError
from ..rawgnss.constants import SIGNAL_FREQ_HZ, C
from ..types import RawGnssEpoch, Stamped
from .raw_gnss_common import EphemerisSource, gps_millis_to_unix_s
from .source import register_source

__all__ = ["RinexObs3", "CODE_PRIORITY"]

_SYS = {"G": "gps", "R": "glonass", "E": "galileo", "C": "beidou", "J": "qzss", "S": "sbas", "I": "irnss"}
# (observation code, signal name) in order of preference, primary band only; carriers from SIGNAL_FREQ_HZ
CODE_PRIORITY: dict[str, tuple[tuple[str, str], ...]] = {
    "G": (("C1C", "l1"), ("C1W", "l1"), ("C1P", "l1"), ("C1X", "l1")),
    "R": (("C1C", "g1"), ("C1P", "g1")),
    "E": (("C1C", "e1"), ("C1X", "e1"), ("C1B", "e1")),
    "C": (("C2I", "b1i"), ("C1P", "b1c"), ("C1X", "b1c")),
    "J": (("C1C", "j1"), ("C1X", "j1")),
    "S": (("C1C", "l1"),),
    "I": (("C5A", "i5"),),
}
_GPS_EPOCH = np.datetime64("1980-01-06T00:00:00", "ns")


@register_source("rinex_obs")
class RinexObs3(EphemerisSource):
    """A RINEX 3 observation file (``.rnx``, ``.??o``) through georinex."""

    @classmethod
    def can_open(cls, path: Path) -> bool:
        p = Path(path)
        if not p.is_file():
            return False
        try:
            with open(p, encoding="ascii", errors="replace") as fh:
                first = fh.readline()
        except OSError:
            return False
        return "OBSERVATION DATA" in first and first[:9].strip().startswith("3")

    def _messages(self) -> Iterator[Stamped]:
        import georinex

        self.rejections = self._new_rejections()
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                ds = georinex.load(self.path)
        except Exception as exc:  # georinex raises plain ValueError/KeyError/IndexError on bad files
            raise LogReadError(self.path, f"georinex cannot read it: {exc}") from exc
        if ds.attrs.get("rinextype") != "obs":
            raise LogReadError(self.path, f"not an observation file (georinex says {ds.attrs.get('rinextype')!r})")
        svs = [str(s) for s in ds["sv"].values]
        obs = {str(v): np.asarray(ds[v].values) for v in ds.data_vars}  # (time, sv) each, read out of xarray once
        codes = [a for v, a in obs.items() if v.startswith("C")]
        order = StampOrder()
        for k, tt in enumerate(ds["time"].values):
            gps_s = float((np.datetime64(tt, "ns") - _GPS_EPOCH) / np.timedelta64(1, "ns")) * 1e-9
            where = f"{self.path.name}:epoch{k}"
            rows = []
            for j, sv in enumerate(svs):
                sys_ = sv[0]
                for code, sig in CODE_PRIORITY.get(sys_, ()):
                    if code in obs and np.isfinite(obs[code][k, j]):
                        dop = "D" + code[1:]
                        snr = "S" + code[1:]
                        d = float(obs[dop][k, j]) if dop in obs else float("nan")
                        s = float(obs[snr][k, j]) if snr in obs else float("nan")
                        rows.append((_SYS.get(sys_, "unknown"), int(sv[1:]), sig, float(obs[code][k, j]),
                                     -d * C / SIGNAL_FREQ_HZ[sig], s))
                        break
                else:
                    if any(np.isfinite(a[k, j]) for a in codes):
                        self.rejections.add("rinex_no_code", f"{where}:{sv}")
            if not rows:
                continue
            why = order.check(gps_s)
            if why is not None:
                self.rejections.add(why, where)
                continue
            n = len(rows)
            cons, sv_id, sig, pr, rr, cn0 = (np.array(c) for c in zip(*rows))
            nan = np.full(n, np.nan)
            ep = RawGnssEpoch(
                t=float(gps_millis_to_unix_s(np.array([gps_s * 1000.0]))[0]), origin=where, gps_time_s=gps_s,
                constellation=cons.astype(object), sv_id=sv_id, signal=sig.astype(object), pseudorange_m=pr,
                pseudorange_sigma_m=nan, range_rate_mps=rr, range_rate_sigma_mps=nan, cn0_dbhz=cn0,
                sat_pos_ecef=np.full((n, 3), np.nan), sat_vel_ecef=np.full((n, 3), np.nan), sat_clock_m=nan,
                sat_clock_drift_mps=nan, iono_m=nan, tropo_m=nan, isrb_m=nan)
            yield ep if self.ephemeris is None else self.ephemeris.fill(ep)
