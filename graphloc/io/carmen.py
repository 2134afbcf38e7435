"""CARMEN log reader (``.clf``, ``.clf.bz2``, ``.clf.gz``): FLASER, ODOM, ROBOTLASER1 and PARAM lines.

The Freiburg/Radish 2D laser SLAM benchmarks (ACES, Intel, fr-clinic, ...) ship in this format, one
message per line, whitespace separated, ending ``ipc_timestamp ipc_hostname logger_timestamp``:

- ``FLASER n r_1..r_n x y theta odom_x odom_y odom_theta`` -> :class:`CarmenScan` (a ``LidarScan``)
  with the odometry pose attached (``odom_pose``); beam ``i`` is at ``-pi/2 + i * inc`` where ``inc``
  is CARMEN's own guess from the beam count (``carmen_laser_guess_angle_increment``: 1 deg for 180/181
  beams, 0.5 deg for 360/361, 0.25 deg for 400/401, else 180 deg / (n - 1)). So a 180-beam scan spans
  -90..+89 deg, as CARMEN's tools read it.
- ``ODOM x y theta tv rv accel`` -> ``WheelOdometry`` (planar 4x4 ``odom_T_body``, twist [tv,0,0,0,0,rv]).
- ``ROBOTLASER1 type start fov res max_range accuracy remission_mode n r.. m rem.. laser_pose(3)
  robot_pose(3) tv rv forward_safety side_safety turn_axis`` -> ``CarmenScan`` with its own angles and
  max range, ``odom_pose`` = robot pose and ``laser_pose`` the logged laser pose.
- ``PARAM name value`` -> ``CarmenLog.params`` (strings, as logged).

Why these choices:

- Time is ``ipc_timestamp`` (``clock = "ipc"``): the ground-truth relations (``aces.relations``)
  key on it. Messages are yielded in **file order**: Intel has 631 FLASER (and 602 ODOM) stamps
  that jump back by up to 0.9 s while the file order is the true order, so reordering by stamp
  would scramble the motion. Backward and equal stamps per message type are counted in
  ``time_backwards`` / ``duplicate_stamps`` (not rejections: the messages are yielded). Pass
  ``time_order="reject"`` to drop them instead (counted rejections ``time_backwards`` /
  ``duplicate_stamp`` through :class:`~graphloc.io.source.TimeOrderGuard`).
- The odometry pose logged with each scan is what a scan matcher needs as its motion prior, at
  exactly the scan time: it is yielded as a ``ScanOdometry`` message just before its scan (and kept on
  the record as ``CarmenScan.odom_pose``). It is also yielded as a
  ``WheelOdometry`` just before the scan when ``scan_odometry`` says so: ``"auto"`` (default) does
  that only for logs without ODOM lines (fr-clinic), so the wheel-odometry stream of ACES/Intel is the
  ODOM lines alone and stays in order; ``"always"`` / ``"never"`` force it.
- No-return beams saturate at the sensor's maximum (ACES 50.00 m, Intel 81.83 m, fr-clinic 81.83 and
  81.91 m with max 81.9 m). Beams with ``r >= max_range - no_return_margin`` are dropped from
  ``points`` but kept in ``ranges``; they are counted in ``beams_no_return`` (a per-beam figure, kept
  out of the per-record rejections so it does not swamp them). Non-finite or non-positive ranges are
  likewise dropped and counted in ``beams_invalid``. For FLASER, ``max_range`` comes from the
  constructor, else PARAM ``robot_front_laser_max``, else it is inferred from the log: the largest
  reading counts as the saturation value when it is a spike at the top of the histogram (at least 10
  occurrences and 5x as many as all readings in the metre below it); else infinity.
  ROBOTLASER1 scans use the constructor's value, else the maximum range on their own line.
  ``max_range_source`` says which rule applied ("option", "param", "inferred", "line", "none").
- Malformed lines are counted rejections: ``wrong_field_count``, ``non_numeric``, ``non_finite``,
  ``unsupported_message`` (RLASER, TRUEPOS, SYNC, ... are not read), ``truncated_line`` (the last,
  unterminated line of a truncated stream) and ``truncated_stream`` (a compressed stream that ends
  early or is corrupt: what was read is yielded, ``stream_error`` holds the message).
"""

from __future__ import annotations

import bz2
import gzip
import math
import zlib
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Literal, Optional, Union

import numpy as np

from ..core.rejections import LogReadError
from ..types import LidarScan, ScanOdometry, Stamped, WheelOdometry
from .relations import Relations, read_relations  # re-exported: the one reader is in io.relations
from .source import LogSource, TimeOrderGuard, register_source

__all__ = ["CarmenLog", "CarmenScan", "Relations", "read_relations", "planar_pose", "carmen_angle_increment"]

_SUFFIXES = (".clf", ".clf.bz2", ".clf.gz")
_CHUNK = 1 << 20


@dataclass(frozen=True)
class CarmenScan(LidarScan):
    """A planar scan with the poses CARMEN logs alongside it.

    ``odom_pose`` is 4x4 ``odom_T_body`` at ``t`` (FLASER ``odom_*``, ROBOTLASER1 robot pose);
    ``laser_pose`` is 4x4 ``odom_T_laser`` as logged (FLASER ``x y theta``, ROBOTLASER1 laser pose).
    """

    odom_pose: Optional[np.ndarray] = None
    laser_pose: Optional[np.ndarray] = None


def planar_pose(x: float, y: float, theta: float) -> np.ndarray:
    """4x4 homogeneous transform of a planar pose (rotation about z)."""
    c, s = math.cos(theta), math.sin(theta)
    T = np.eye(4)
    T[0, 0], T[0, 1], T[1, 0], T[1, 1] = c, -s, s, c
    T[0, 3], T[1, 3] = x, y
    return T


def carmen_angle_increment(num_beams: int) -> float:
    """CARMEN's beam spacing for FLASER lines, which carry no angles (carmen_laser_guess_angle_increment)."""
    if num_beams in (180, 181):
        return math.pi / 180.0
    if num_beams in (360, 361):
        return math.pi / 360.0
    if num_beams in (400, 401):
        return math.pi / 720.0
    return math.pi / max(num_beams - 1, 1)


def _open_binary(path: Path):
    name = path.name.lower()
    if name.endswith(".bz2"):
        return bz2.open(path, "rb")
    if name.endswith(".gz"):
        return gzip.open(path, "rb")
    return open(path, "rb")


@dataclass
class _Rec:
    """One parsed line, held until the max range is known."""

    name: str
    lineno: int
    t: float
    values: np.ndarray  # the numeric payload, layout per message name
    n: int = 0  # number of ranges (scans)
    m: int = 0  # number of remissions (ROBOTLASER1)


@register_source("carmen")
class CarmenLog(LogSource):
    """A CARMEN log as a stream of CarmenScan / WheelOdometry in file order (see the module doc)."""

    clock = "ipc"

    def __init__(
        self,
        path: Union[str, Path],
        max_range: Optional[float] = None,
        no_return_margin: float = 0.1,
        scan_odometry: Literal["auto", "always", "never"] = "auto",
        time_order: Literal["file", "reject"] = "file",
        odom_lines: bool = True,
    ) -> None:
        """``odom_lines=False`` with ``scan_odometry="always"`` gives one odometry stream, at the scan stamps
        (the benchmark relations are keyed on them), instead of the ODOM lines' own clock."""
        super().__init__(path)
        self.odom_lines = bool(odom_lines)
        if scan_odometry not in ("auto", "always", "never"):
            raise ValueError(f"scan_odometry must be auto, always or never, got {scan_odometry!r}")
        if time_order not in ("file", "reject"):
            raise ValueError(f"time_order must be file or reject, got {time_order!r}")
        self.max_range_option = max_range
        self.no_return_margin = float(no_return_margin)
        self.scan_odometry = scan_odometry
        self.time_order = time_order
        self._reset()

    def _reset(self) -> None:
        self.rejections = self._new_rejections()
        self.counts = Counter()
        self.params: dict[str, str] = {}
        self.time_backwards: Counter = Counter()
        self.duplicate_stamps: Counter = Counter()
        self.lines: Counter = Counter()  # parsed records per message name
        self.beams_no_return = 0
        self.beams_invalid = 0
        self.max_range: float = math.inf
        self.max_range_source = "none"
        self.stream_error: Optional[str] = None

    @classmethod
    def can_open(cls, path: Path) -> bool:
        name = Path(path).name.lower()
        if name.endswith(_SUFFIXES):
            return True
        if not Path(path).is_file():
            return False
        try:
            with _open_binary(Path(path)) as fh:
                head = fh.read(4096)
        except (OSError, EOFError, zlib.error):
            return False
        words = {ln.split(maxsplit=1)[0] for ln in head.splitlines() if ln.strip() and not ln.startswith(b"#")}
        return bool(words & {b"FLASER", b"ODOM", b"ROBOTLASER1"})

    # -- reading -----------------------------------------------------------------------------

    def _where(self, lineno: int) -> str:
        return f"{self.path.name}:{lineno}"

    def _raw_lines(self) -> Iterator[tuple[int, bytes, bool]]:
        """(line number, line, is an unterminated tail of a truncated stream); a broken stream ends it."""
        pending = b""
        lineno = 0
        truncated = False
        try:
            with _open_binary(self.path) as fh:
                while True:
                    try:
                        chunk = fh.read(_CHUNK)
                    except (EOFError, OSError, zlib.error) as exc:
                        truncated = True
                        self.stream_error = f"{self.path.name}: {type(exc).__name__}: {exc}"
                        break
                    if not chunk:
                        break
                    parts = (pending + chunk).split(b"\n")
                    pending = parts.pop()
                    for part in parts:
                        lineno += 1
                        yield lineno, part, False
        except OSError as exc:  # cannot open at all
            raise LogReadError(self.path, f"cannot read: {exc}") from exc
        if truncated:
            self.rejections.add("truncated_stream", self.stream_error or self.path.name)
        if pending:
            lineno += 1
            yield lineno, pending, truncated

    def _parse(self, lineno: int, tok: list[bytes]) -> Optional[_Rec]:
        name = tok[0].decode("ascii", "replace")
        where = self._where(lineno)
        try:
            if name == "FLASER":
                n = int(tok[1])
                if n < 0 or len(tok) != 2 + n + 6 + 3:
                    self.rejections.add("wrong_field_count", where)
                    return None
                vals = np.array(tok[2 : 2 + n + 6] + [tok[-3], tok[-1]], dtype=np.float64)
                fixed = vals[n:]
                rec = _Rec(name, lineno, float(tok[-3]), vals, n=n)
            elif name == "ODOM":
                if len(tok) != 10:
                    self.rejections.add("wrong_field_count", where)
                    return None
                vals = np.array(tok[1:7] + [tok[7], tok[9]], dtype=np.float64)
                fixed = vals
                rec = _Rec(name, lineno, float(tok[7]), vals)
            elif name == "ROBOTLASER1":
                if len(tok) < 10:
                    self.rejections.add("wrong_field_count", where)
                    return None
                n = int(tok[8])
                if n < 0 or len(tok) < 10 + n:
                    self.rejections.add("wrong_field_count", where)
                    return None
                m = int(tok[9 + n])
                if m < 0 or len(tok) != 24 + n + m:
                    self.rejections.add("wrong_field_count", where)
                    return None
                # config(6: start fov res max accuracy remission_mode) ranges remissions poses(6) tv rv fs ss ta ipc logger
                vals = np.array(
                    tok[2:8] + tok[9 : 9 + n] + tok[10 + n : 10 + n + m] + tok[10 + n + m : 21 + n + m] + [tok[-3], tok[-1]],
                    dtype=np.float64,
                )
                fixed = np.concatenate([vals[:6], vals[6 + n + m :]])
                rec = _Rec(name, lineno, float(tok[-3]), vals, n=n, m=m)
            else:
                self.rejections.add("unsupported_message", f"{where} {name}")
                return None
        except (ValueError, IndexError):
            self.rejections.add("non_numeric", where)
            return None
        if not np.all(np.isfinite(fixed)):
            self.rejections.add("non_finite", where)
            return None
        return rec

    def _param(self, lineno: int, tok: list[bytes]) -> None:
        words = [w.decode("utf-8", "replace") for w in tok]
        if len(words) < 3:
            self.rejections.add("wrong_field_count", self._where(lineno))
            return
        # `PARAM name value [ipc_timestamp] ipc_hostname logger_timestamp`; the logs here omit the ipc stamp.
        tail = 2
        if len(words) >= 6 and _is_number(words[-3]) and _is_number(words[-1]):
            tail = 3
        value = words[2 : len(words) - tail] if len(words) - tail > 2 else words[2:3]
        self.params[words[1]] = " ".join(value)

    def _read_records(self) -> list[_Rec]:
        recs: list[_Rec] = []
        for lineno, raw, unterminated in self._raw_lines():
            tok = raw.split()
            if not tok or tok[0].startswith(b"#"):
                continue
            if unterminated:
                self.rejections.add("truncated_line", self._where(lineno))
                continue
            if tok[0] == b"PARAM":
                self._param(lineno, tok)
                continue
            rec = self._parse(lineno, tok)
            if rec is not None:
                recs.append(rec)
                self.lines[rec.name] += 1
        return recs

    def _resolve_max_range(self, recs: list[_Rec]) -> None:
        if self.max_range_option is not None:
            self.max_range, self.max_range_source = float(self.max_range_option), "option"
            return
        param = self.params.get("robot_front_laser_max")
        if param is not None and _is_number(param):
            self.max_range, self.max_range_source = float(param), "param"
            return
        ranges = [r.values[: r.n] for r in recs if r.name == "FLASER" and r.n > 0]
        if not ranges:
            if self.lines["ROBOTLASER1"]:
                self.max_range_source = "line"  # ROBOTLASER1 lines carry their own maximum
            return
        allr = np.concatenate(ranges)
        allr = allr[np.isfinite(allr)]
        if allr.size == 0:
            return
        top = float(allr.max())
        n_top = int(np.count_nonzero(allr == top))
        n_below = int(np.count_nonzero((allr >= top - 1.0) & (allr < top)))
        if n_top >= 10 and n_top >= 5 * n_below:
            self.max_range, self.max_range_source = top, "inferred"

    def _scan(self, rec: _Rec, ranges: np.ndarray, angles: np.ndarray, max_range: float, odom: np.ndarray,
              laser: np.ndarray, remissions: Optional[np.ndarray]) -> CarmenScan:
        valid = np.isfinite(ranges) & (ranges > 0)
        self.beams_invalid += int(np.count_nonzero(~valid))
        if math.isfinite(max_range):
            no_ret = valid & (ranges >= max_range - self.no_return_margin)
            self.beams_no_return += int(np.count_nonzero(no_ret))
            valid &= ~no_ret
        r, a = ranges[valid], angles[valid]
        pts = np.column_stack([r * np.cos(a), r * np.sin(a), np.zeros_like(r)])
        return CarmenScan(
            t=rec.t, frame_id="laser", origin=self._where(rec.lineno), points=pts,
            intensity=None if remissions is None else remissions[valid],
            ranges=ranges, angles=angles, max_range=max_range, odom_pose=odom, laser_pose=laser,
        )

    def _to_messages(self, rec: _Rec, yield_scan_odom: bool) -> Iterator[Stamped]:
        v, n, m = rec.values, rec.n, rec.m
        origin = self._where(rec.lineno)
        if rec.name == "ODOM":
            if not self.odom_lines:
                return
            yield WheelOdometry(
                t=rec.t, frame_id="odom", origin=origin, pose=planar_pose(v[0], v[1], v[2]),
                twist=np.array([v[3], 0.0, 0.0, 0.0, 0.0, v[4]]), child_frame_id="base_link",
            )
            return
        if rec.name == "FLASER":
            ranges = v[:n].copy()
            angles = -math.pi / 2 + carmen_angle_increment(n) * np.arange(n)
            laser, odom = planar_pose(*v[n : n + 3]), planar_pose(*v[n + 3 : n + 6])
            twist, max_range, rem = None, self.max_range, None
        else:  # ROBOTLASER1
            start, _fov, res, line_max = v[0], v[1], v[2], v[3]
            ranges = v[6 : 6 + n].copy()
            rem = v[6 + n : 6 + n + m].copy() if m == n and m > 0 else None
            angles = start + res * np.arange(n)
            k = 6 + n + m
            laser, odom = planar_pose(*v[k : k + 3]), planar_pose(*v[k + 3 : k + 6])
            twist = np.array([v[k + 6], 0.0, 0.0, 0.0, 0.0, v[k + 7]])
            max_range = float(self.max_range_option) if self.max_range_option is not None else float(line_max)
        if yield_scan_odom:
            yield WheelOdometry(t=rec.t, frame_id="odom", origin=origin, pose=odom, twist=twist, child_frame_id="base_link")
        yield ScanOdometry(t=rec.t, frame_id="odom", origin=origin, pose=odom)
        yield self._scan(rec, ranges, angles, max_range, odom, laser, rem)

    def _messages(self) -> Iterator[Stamped]:
        self._reset()
        recs = self._read_records()
        self._resolve_max_range(recs)
        if self.scan_odometry == "auto":
            yield_scan_odom = self.lines["ODOM"] == 0
        else:
            yield_scan_odom = self.scan_odometry == "always"
        guard = TimeOrderGuard(self.rejections) if self.time_order == "reject" else None
        last: dict[str, float] = {}
        for rec in recs:
            prev = last.get(rec.name)
            if prev is not None and rec.t < prev:
                self.time_backwards[rec.name] += 1
            elif prev is not None and rec.t == prev:
                self.duplicate_stamps[rec.name] += 1
            last[rec.name] = rec.t
            for msg in self._to_messages(rec, yield_scan_odom):
                if guard is None:
                    yield msg
                else:
                    yield from guard.feed(msg)


def _is_number(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True
