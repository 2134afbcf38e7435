"""NMEA 0183 reader: GGA-anchored GNSS fixes with RMC speed/course, GSA DOPs and GST covariance.

Accepted line forms: plain sentences (``$GPGGA,...*hh``, any talker: GP, GN, GL, BD, ...), with or
without leading garbage before the ``$`` (gpsd captures have binary noise), and Android GnssLogger's
``NMEA,<sentence>,<unix_ms>``. ``#`` lines are comments.

Why it is written out here rather than through pynmea2/pynmeagps: framing and the XOR checksum are
a few lines, while what this reader needs is per-field validation that names the field of a bad
sentence (pynmea2 hands back the raw string when a conversion fails) and control over epochs,
clock and checksum policy.

Epochs. Sentences with the same UTC time of day form one epoch; GGA is the anchor: an epoch yields
one :class:`NmeaFix` when it has an accepted GGA, with the RMC speed/course, the GSA DOPs/fix mode
and the GST standard deviations of that time of day attached. GSA carries no time and joins the
epoch being collected. ZDA gives the date only (ac12's ZDA runs 2 s ahead of its GGA/RMC; a ZDA
whose time of day is not the epoch's is counted in ``stats["zda_time_mismatch"]``).

Fields.
- ``alt`` is the **ellipsoidal height**: GGA altitude above MSL + geoid separation, when the
  separation is given (``alt_msl`` and ``geoid_sep`` keep both parts); without a separation ``alt``
  is the MSL altitude and ``stats["alt_without_geoid_sep"]`` counts such fixes.
- GGA quality -> ``GnssStatus``: 1 SINGLE, 2 SBAS (DGPS), 3 (PPS) SINGLE, 4 RTK_FIXED, 5 RTK_FLOAT,
  9 SBAS. 0 or empty is rejected ``no_fix``, 6 ``dead_reckoning``, 7 ``manual_input``,
  8 ``simulated``: the GNSS frontend wants measurements only.
- ``covariance_enu``: GST lat/lon/alt standard deviations -> diag(lon², lat², alt²) (E, N, U). Without
  a usable GST: HDOP x ``uere_m`` (default 3 m) as the horizontal 1-sigma radius, split equally on
  E and N (each variance (HDOP·UERE)²/2), and VDOP·UERE vertically (GSA), else
  ``vertical_factor`` (default 1.5) x HDOP·UERE; no HDOP at all gives ``None``. ``cov_source`` says
  which ("gst", "dop" or "").
- RMC: speed (knots -> m/s), course (deg -> rad), date. Status ``V`` is rejected ``rmc_void``
  (its date is not used either).

Clock (``clock = "utc"``): POSIX seconds, the epoch's UTC time of day on the date from RMC/ZDA (or
the Android host time). The first date in the file also stamps the epochs before it, on whichever
day (date - 1, date, date + 1) puts them closest to that date's own time; later epochs take the
nearest day to the latest date sentence, so midnight rollovers are handled. A file with no date
at all is stamped with seconds of the UTC day only, ``date_known`` is False and
``stats["no_date"]`` counts those fixes.

Checksums (``checksum=``): ``"auto"`` (default) verifies every checksum and accepts sentences
without one only when the whole file carries none (a converted file such as gnss_lib_py's
``nmea_no_checksum.nmea``); in a file that has checksums a missing one means a damaged or truncated
line and is rejected ``no_checksum``. ``"require"`` rejects every sentence without a checksum,
``"optional"`` accepts them all. Accepted checksum-less sentences are counted in
``stats["no_checksum_accepted"]``.

Rejection reasons (per sentence unless said): ``bad_checksum``, ``no_checksum``, ``not_a_sentence``
(a line with no ``$``: a collision fragment), ``bad_field_count``, ``bad_field`` (the example names
the field; a NaN, infinite or negative DOP, GST standard deviation, satellite count or speed is
one: HDOP -1 is some receivers' "unknown", never a measurement), ``no_fix``, ``dead_reckoning``,
``manual_input``, ``simulated``, ``missing_position`` (a fix quality with empty lat/lon), ``missing_time``,
``rmc_void``, ``epoch_without_gga`` (per epoch: RMC/GST/GSA of a time of day with no GGA at all), ``duplicate_gga`` (a second GGA in one
epoch), and per fix ``time_backwards`` / ``duplicate_stamp`` (a fix not later than the previous
one). Verified sentences are counted by type in ``sentences`` (GSV, VTG, GLL ... are verified and
counted, not decoded).
"""

from __future__ import annotations

import calendar
import math
import re
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Literal, Optional, Union

import numpy as np

from ..core.ordering import StampOrder
from ..core.rejections import LogReadError
from ..types import GnssFix, GnssStatus, Stamped
from .source import LogSource, register_source

__all__ = ["NmeaLog", "NmeaFix", "nmea_checksum", "GGA_QUALITY"]

KNOT = 1852.0 / 3600.0
_SUFFIXES = (".nmea", ".nma", ".gps")
_ANDROID = re.compile(r"^NMEA,(?P<s>[$!].*?),(?P<ms>[0-9]{1,16})\s*$")  # ms since 1970: 13 digits until 2286
_SENTENCE_TAIL = re.compile(r"\*([0-9A-Fa-f]{2})$")
_TIME = re.compile(r"^[0-9]{6}(\.[0-9]+)?$")
_SNIFF = re.compile(rb"(^|\n)[^\n$]{0,64}\$[A-Z]{2}(GGA|RMC|GSA|GSV|GLL|VTG|ZDA|GST),")

#: GGA quality -> status, or the rejection reason for qualities that are not measurements.
GGA_QUALITY: dict[int, Union[GnssStatus, str]] = {
    0: "no_fix",
    1: GnssStatus.SINGLE,
    2: GnssStatus.SBAS,
    3: GnssStatus.SINGLE,  # PPS fix
    4: GnssStatus.RTK_FIXED,
    5: GnssStatus.RTK_FLOAT,
    6: "dead_reckoning",
    7: "manual_input",
    8: "simulated",
    9: GnssStatus.SBAS,  # WAAS on some receivers (NMEA 2.3 era)
}


@dataclass(frozen=True)
class NmeaFix(GnssFix):
    """A GnssFix with what NMEA adds: both altitude parts, DOPs, GSA fix mode, covariance source."""

    alt_msl: float = float("nan")
    geoid_sep: Optional[float] = None
    pdop: Optional[float] = None
    vdop: Optional[float] = None
    fix_mode: Optional[int] = None  # GSA: 1 none, 2 2D, 3 3D
    time_of_day: float = float("nan")  # UTC seconds of day as the GGA gave it
    cov_source: str = ""


def nmea_checksum(body: str) -> int:
    """XOR of the characters between ``$`` and ``*`` (latin-1 code points = the bytes on the wire)."""
    cs = 0
    for ch in body.encode("latin-1", "replace"):
        cs ^= ch
    return cs


class _FieldError(ValueError):
    def __init__(self, name: str, value: str) -> None:
        super().__init__(f"{name}={value!r}")


def _num(fields: list[str], i: int, name: str, empty_ok: bool = True) -> Optional[float]:
    if i >= len(fields) or fields[i].strip() == "":
        if empty_ok:
            return None
        raise _FieldError(name, "")
    try:
        x = float(fields[i])
    except ValueError:
        raise _FieldError(name, fields[i]) from None
    if not math.isfinite(x):
        raise _FieldError(name, fields[i])
    return x


def _nonneg(fields: list[str], i: int, name: str) -> Optional[float]:
    """A quantity that cannot be negative (a DOP, a standard deviation, a count, a speed): a negative
    value is a receiver's "unknown" (HDOP -1) or damage, never a measurement, so it is a bad field."""
    x = _num(fields, i, name)
    if x is not None and x < 0:
        raise _FieldError(name, fields[i])
    return x


def _tod(fields: list[str], i: int) -> Optional[float]:
    """hhmmss[.sss] -> UTC seconds of day (ASCII digits only: str.isdigit also takes '²', which int() refuses)."""
    s = fields[i].strip() if i < len(fields) else ""
    if s == "":
        return None
    if not _TIME.match(s):
        raise _FieldError("time", s)
    h, m = int(s[0:2]), int(s[2:4])
    sec = float(s[4:])
    if h > 23 or m > 59 or not 0 <= sec < 61:
        raise _FieldError("time", s)
    return round(h * 3600 + m * 60 + sec, 6)


def _angle(fields: list[str], i: int, hemi_i: int, name: str, pos: str, neg: str, limit: float) -> Optional[float]:
    """(d)ddmm.mmmm + hemisphere -> signed degrees; both empty -> None."""
    s = fields[i].strip() if i < len(fields) else ""
    h = fields[hemi_i].strip().upper() if hemi_i < len(fields) else ""
    if s == "" and h == "":
        return None
    try:
        x = float(s)
    except ValueError:
        raise _FieldError(name, s) from None
    if not math.isfinite(x):  # 'nan' / 'inf' parse as floats; math.floor would raise on them
        raise _FieldError(name, s)
    deg = math.floor(x / 100.0)
    minutes = x - 100.0 * deg
    if not (0 <= minutes < 60) or x < 0:
        raise _FieldError(name, s)
    val = deg + minutes / 60.0
    if val > limit:
        raise _FieldError(name, s)
    if h == neg:
        return -val
    if h != pos:
        raise _FieldError(f"{name}_dir", h)
    return val


@dataclass
class _Epoch:
    tod: Optional[float] = None
    first_origin: str = ""
    gga: Optional[dict] = None
    gga_seen: bool = False  # a GGA arrived (accepted or rejected)
    rmc: Optional[dict] = None
    gsa: Optional[dict] = None
    gst: Optional[dict] = None


@register_source("nmea")
class NmeaLog(LogSource):
    """An NMEA 0183 capture as a stream of NmeaFix, one per GGA epoch (see the module doc)."""

    clock = "utc"

    def __init__(
        self,
        path: Union[str, Path],
        checksum: Literal["auto", "require", "optional"] = "auto",
        uere_m: float = 3.0,
        vertical_factor: float = 1.5,
    ) -> None:
        super().__init__(path)
        if checksum not in ("auto", "require", "optional"):
            raise ValueError(f"checksum must be auto, require or optional, got {checksum!r}")
        if uere_m <= 0 or vertical_factor <= 0:
            raise ValueError("uere_m and vertical_factor must be positive")
        self.checksum = checksum
        self.uere_m = float(uere_m)
        self.vertical_factor = float(vertical_factor)
        self._reset()

    def _reset(self) -> None:
        self.rejections = self._new_rejections()
        self.counts = Counter()
        self.sentences: Counter = Counter()
        self.stats: Counter = Counter()
        self.date_known = False

    @classmethod
    def can_open(cls, path: Path) -> bool:
        p = Path(path)
        if p.name.lower().endswith(_SUFFIXES):
            return True
        if not p.is_file():
            return False
        try:
            with open(p, "rb") as fh:
                head = fh.read(8192)
        except OSError:
            return False
        return bool(_SNIFF.search(head)) or head.startswith(b"NMEA,$")

    # -- lines to sentences ------------------------------------------------------------------

    def _lines(self) -> list[str]:
        try:
            raw = self.path.read_bytes()
        except OSError as exc:
            raise LogReadError(self.path, f"cannot read: {exc}") from exc
        return raw.decode("latin-1").splitlines()

    @staticmethod
    def _split(line: str) -> Optional[tuple[str, Optional[str], Optional[int], bool]]:
        """-> (body between $ and *, checksum hex or None, android unix ms or None, had leading garbage)."""
        s = line.strip()
        host_ms = None
        m = _ANDROID.match(s)
        if m:
            s, host_ms = m.group("s"), int(m.group("ms"))
        start = min((i for i in (s.find("$"), s.find("!")) if i >= 0), default=-1)
        if start < 0:
            return None
        garbage = start > 0
        s = s[start + 1 :]
        tail = _SENTENCE_TAIL.search(s)
        if tail:
            return s[: tail.start()], tail.group(1), host_ms, garbage
        return s, None, host_ms, garbage

    def _where(self, lineno: int) -> str:
        return f"{self.path.name}:{lineno}"

    def _sentences(self, lines: list[str]) -> Iterator[tuple[int, str, list[str], Optional[int]]]:
        """Checksum-verified sentences as (line number, type, fields, android ms); rejects the rest."""
        split = [(i, self._split(ln)) for i, ln in enumerate(lines, start=1) if ln.strip() and not ln.lstrip().startswith("#")]
        any_checksum = any(sp is not None and sp[1] is not None for _, sp in split)
        for lineno, sp in split:
            where = self._where(lineno)
            if sp is None:
                self.rejections.add("not_a_sentence", where)
                continue
            body, cs, host_ms, garbage = sp
            if cs is None:
                if self.checksum == "require" or (self.checksum == "auto" and any_checksum):
                    self.rejections.add("no_checksum", where)
                    continue
                self.stats["no_checksum_accepted"] += 1
            elif int(cs, 16) != nmea_checksum(body):
                self.rejections.add("bad_checksum", where)
                continue
            if garbage:
                self.stats["leading_garbage"] += 1
            fields = body.split(",")
            addr = fields[0]
            stype = addr[2:5] if len(addr) >= 5 and not addr.startswith("P") else addr
            self.sentences[stype] += 1
            yield lineno, stype, fields[1:], host_ms

    # -- sentence decoding -------------------------------------------------------------------

    def _gga(self, f: list[str], where: str) -> Optional[dict]:
        if len(f) < 9:
            self.rejections.add("bad_field_count", f"{where} GGA")
            return None
        q = f[5].strip()
        if q == "":
            self.rejections.add("no_fix", where)
            return None
        if not (q.isascii() and q.isdigit()) or int(q) not in GGA_QUALITY:
            raise _FieldError("quality", q)
        status = GGA_QUALITY[int(q)]
        if isinstance(status, str):
            self.rejections.add(status, where)
            return None
        lat = _angle(f, 1, 2, "lat", "N", "S", 90.0)
        lon = _angle(f, 3, 4, "lon", "E", "W", 180.0)
        if lat is None or lon is None:
            self.rejections.add("missing_position", where)
            return None
        nsat = _nonneg(f, 6, "num_satellites")
        return {
            "lat": lat, "lon": lon, "status": status,
            "nsat": None if nsat is None else int(nsat),
            "hdop": _nonneg(f, 7, "hdop"),
            "alt_msl": _num(f, 8, "alt"),
            "sep": _num(f, 10, "geoid_sep"),
            "origin": where,
        }

    def _rmc(self, f: list[str], where: str) -> Optional[dict]:
        if len(f) < 9:
            self.rejections.add("bad_field_count", f"{where} RMC")
            return None
        status = f[1].strip().upper()
        if status == "V":
            self.rejections.add("rmc_void", where)
            return None
        if status != "A":
            raise _FieldError("status", status)
        speed = _nonneg(f, 6, "speed")
        course = _num(f, 7, "course")
        return {
            "speed": None if speed is None else speed * KNOT,
            "course": None if course is None else math.radians(course % 360.0),
            "date": _ddmmyy(f[8].strip()),
        }

    def _gsa(self, f: list[str], where: str) -> Optional[dict]:
        if len(f) < 17:
            self.rejections.add("bad_field_count", f"{where} GSA")
            return None
        mode = f[1].strip()
        if mode not in ("", "1", "2", "3"):
            raise _FieldError("fix_mode", mode)
        return {"mode": int(mode) if mode else None, "pdop": _nonneg(f, 14, "pdop"), "hdop": _nonneg(f, 15, "hdop"),
                "vdop": _nonneg(f, 16, "vdop")}

    def _gst(self, f: list[str], where: str) -> Optional[dict]:
        if len(f) < 8:
            self.rejections.add("bad_field_count", f"{where} GST")
            return None
        return {"lat_std": _nonneg(f, 5, "lat_std"), "lon_std": _nonneg(f, 6, "lon_std"),
                "alt_std": _nonneg(f, 7, "alt_std")}

    def _zda(self, f: list[str]) -> Optional[tuple[float, int]]:
        if len(f) < 4:
            raise _FieldError("date", ",".join(f))
        tod = _tod(f, 0)
        if tod is None or not all(x.strip() for x in f[1:4]):
            return None
        try:
            d, mo, y = int(f[1]), int(f[2]), int(f[3])
            midnight = calendar.timegm((y, mo, d, 0, 0, 0))
            if not (1 <= d <= 31 and 1 <= mo <= 12 and y >= 1980):
                raise ValueError
        except (ValueError, OverflowError):
            raise _FieldError("date", ",".join(f[1:4])) from None
        return tod, midnight

    # -- clock ---------------------------------------------------------------------------------

    @staticmethod
    def _stamp(tod: float, anchor: tuple[float, int]) -> float:
        """Put ``tod`` on the day (anchor day -1/0/+1) nearest to the anchor's own time."""
        a_tod, a_mid = anchor
        ref = a_mid + a_tod
        return min((a_mid + k * 86400 + tod for k in (-1, 0, 1)), key=lambda t: abs(t - ref))

    def _first_anchor(self, lines: list[str]) -> Optional[tuple[float, int]]:
        for ln in lines:
            sp = self._split(ln)
            if sp is None or ln.lstrip().startswith("#"):
                continue
            if sp[1] is None and self.checksum == "require":
                continue
            if sp[1] is not None and int(sp[1], 16) != nmea_checksum(sp[0]):
                continue
            body, _cs, host_ms, _g = sp
            if host_ms is not None:
                sec = host_ms / 1000.0
                mid = int(sec // 86400) * 86400
                return sec - mid, mid
            f = body.split(",")
            try:
                if f[0][2:5] == "RMC" and len(f) > 9 and f[2].strip().upper() == "A":
                    tod, date = _tod(f, 1), _ddmmyy(f[9].strip())
                    if tod is not None and date is not None:
                        return tod, date
                if f[0][2:5] == "ZDA":
                    z = self._zda(f[1:])
                    if z is not None:
                        return z
            except _FieldError:
                continue
        return None

    # -- epochs to fixes -------------------------------------------------------------------------

    def _covariance(self, gga: dict, gsa: Optional[dict], gst: Optional[dict]) -> tuple[Optional[np.ndarray], str]:
        if gst and all(gst[k] is not None and gst[k] > 0 for k in ("lat_std", "lon_std", "alt_std")):
            return np.diag([gst["lon_std"] ** 2, gst["lat_std"] ** 2, gst["alt_std"] ** 2]), "gst"
        hdop = gga["hdop"] if gga["hdop"] is not None else (gsa or {}).get("hdop")
        if hdop is None or hdop <= 0:
            return None, ""
        h2 = (hdop * self.uere_m) ** 2 / 2.0
        vdop = (gsa or {}).get("vdop")
        sig_u = vdop * self.uere_m if vdop is not None and vdop > 0 else self.vertical_factor * hdop * self.uere_m
        return np.diag([h2, h2, sig_u**2]), "dop"

    def _fix(self, ep: _Epoch, anchor: Optional[tuple[float, int]]) -> NmeaFix:
        g = ep.gga
        assert g is not None and ep.tod is not None
        if anchor is not None:
            t = self._stamp(ep.tod, anchor)
        else:
            t = ep.tod
            self.stats["no_date"] += 1
        alt_msl = g["alt_msl"] if g["alt_msl"] is not None else float("nan")
        if g["sep"] is not None:
            alt = alt_msl + g["sep"]
        else:
            alt = alt_msl
            self.stats["alt_without_geoid_sep"] += 1
        cov, src = self._covariance(g, ep.gsa, ep.gst)
        rmc = ep.rmc or {}
        gsa = ep.gsa or {}
        return NmeaFix(
            t=float(t), frame_id="gnss", origin=g["origin"], lat=g["lat"], lon=g["lon"], alt=float(alt),
            status=g["status"], covariance_enu=cov, num_satellites=g["nsat"],
            hdop=g["hdop"] if g["hdop"] is not None else gsa.get("hdop"),
            speed_mps=rmc.get("speed"), course_rad=rmc.get("course"),
            alt_msl=float(alt_msl), geoid_sep=g["sep"], pdop=gsa.get("pdop"), vdop=gsa.get("vdop"),
            fix_mode=gsa.get("mode"), time_of_day=float(ep.tod), cov_source=src,
        )

    def _messages(self) -> Iterator[Stamped]:
        self._reset()
        lines = self._lines()
        anchor = self._first_anchor(lines)
        self.date_known = anchor is not None
        order = StampOrder()
        ep = _Epoch()

        def flush(e: _Epoch) -> Iterator[NmeaFix]:
            if e.gga is None:
                if not e.gga_seen and e.tod is not None:
                    self.rejections.add("epoch_without_gga", e.first_origin)
                return
            fix = self._fix(e, anchor)
            why = order.check(fix.t)
            if why is not None:
                self.rejections.add(why, fix.origin)
                return
            yield fix

        for lineno, stype, f, host_ms in self._sentences(lines):
            where = self._where(lineno)
            try:
                if stype in ("GGA", "RMC", "GST"):
                    tod = _tod(f, 0)
                    if tod is None:
                        self.rejections.add("missing_time", f"{where} {stype}")
                        continue
                    if ep.tod is None:
                        ep.tod, ep.first_origin = tod, ep.first_origin or where
                    elif tod != ep.tod:
                        yield from flush(ep)
                        ep = _Epoch(tod=tod, first_origin=where)
                    if host_ms is not None:
                        sec = host_ms / 1000.0
                        mid = int(sec // 86400) * 86400
                        anchor = (sec - mid, mid)
                    if stype == "GGA":
                        if ep.gga_seen:
                            self.rejections.add("duplicate_gga", where)
                            continue
                        ep.gga_seen = True
                        ep.gga = self._gga(f, where)
                    elif stype == "RMC":
                        rmc = self._rmc(f, where)
                        if rmc is not None:
                            if ep.rmc is None:
                                ep.rmc = rmc
                            if rmc["date"] is not None:
                                anchor = (tod, rmc["date"])
                    else:
                        ep.gst = self._gst(f, where) or ep.gst
                elif stype == "GSA":
                    gsa = self._gsa(f, where)
                    if gsa is not None and ep.gsa is None:
                        ep.gsa = gsa
                    if not ep.first_origin:
                        ep.first_origin = where
                elif stype == "ZDA":
                    z = self._zda(f)
                    if z is not None:
                        if ep.tod is not None and abs(z[0] - ep.tod) > 1e-3:
                            self.stats["zda_time_mismatch"] += 1
                        anchor = z
            except _FieldError as exc:
                self.rejections.add("bad_field", f"{where} {stype}.{exc}")
        yield from flush(ep)


def _ddmmyy(s: str) -> Optional[int]:
    """RMC date -> POSIX seconds of that UTC midnight (two-digit years: 80-99 -> 19xx, else 20xx)."""
    if s == "":
        return None
    if len(s) != 6 or not (s.isascii() and s.isdigit()):
        raise _FieldError("date", s)
    d, m, y = int(s[0:2]), int(s[2:4]), int(s[4:6])
    if not (1 <= d <= 31 and 1 <= m <= 12):
        raise _FieldError("date", s)
    y += 1900 if y >= 80 else 2000
    return calendar.timegm((y, m, d, 0, 0, 0))
