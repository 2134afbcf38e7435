"""The wire format of sensor messages (binary frames in) and replies (JSON text frames out).

One sensor message is one binary WebSocket frame (docs/online.md has the table):

    offset  size  field
    0       4     magic b"GLC1"
    4       1     message type (1 lidar, 2 imu, 3 gnss, 4 odom, 5 landmark, 6 local_fix)
    5       1     flags (0; reserved)
    6       2     header length H (uint16, little-endian)
    8       8     seq (uint64): the client's sequence number, 1, 2, 3, ... without gaps
    16      8     t (float64 seconds, the log's clock)
    24      H     header: UTF-8 JSON {"fields": {scalars}, "arrays": [[name, dtype, shape], ...]}
    24+H    ...   array bytes, C order, little-endian, in the order ``arrays`` lists them

Why this shape: a LiDAR sweep is a few hundred kB of float arrays that numpy reads in place
(no per-point parsing, no base64), while the few scalars stay human-readable JSON; the
fixed 24-byte prefix lets the server reject a frame (bad magic, size, seq, time) before it
decodes anything. Replies are small JSON text frames (ack, pose, welcome, error).
"""

from __future__ import annotations

import dataclasses
import enum
import json
import math
import struct
import typing
from dataclasses import dataclass
from typing import Any, Optional, Sequence, Type

import numpy as np

from ..types import (
    GnssFix,
    GnssStatus,
    ImuSample,
    LandmarkObservation,
    LidarScan,
    LocalPositionFix,
    Stamped,
    WheelOdometry,
)

__all__ = ["encode", "decode", "peek", "FrameError", "Frame", "MAGIC", "TYPES", "PREFIX", "RelocalizationError",
           "check_relocalization"]

MAGIC = b"GLC1"
PREFIX = struct.Struct("<4sBBHQd")  # 24 bytes
TYPES: dict[int, Type[Stamped]] = {1: LidarScan, 2: ImuSample, 3: GnssFix, 4: WheelOdometry,
                                   5: LandmarkObservation, 6: LocalPositionFix}
_CODE = {cls: code for code, cls in TYPES.items()}
_DTYPES = {"f4", "f8", "i1", "i2", "i4", "i8", "u1", "u2", "u4", "u8"}
# expected element counts of fixed-size array fields (shape checked after reshape)
_FIXED = {"accel": (3,), "gyro": (3,), "orientation_xyzw": (4,), "orientation_covariance": (9,),
          "accel_covariance": (9,), "gyro_covariance": (9,), "covariance_enu": (9,), "position": (3,),
          "covariance": (9,), "pose": (16,), "twist": (6,), "pose_covariance": (36,), "twist_covariance": (36,)}
_SHAPES = {"orientation_covariance": (3, 3), "accel_covariance": (3, 3), "gyro_covariance": (3, 3),
           "covariance_enu": (3, 3), "covariance": (3, 3), "pose": (4, 4), "pose_covariance": (6, 6),
           "twist_covariance": (6, 6)}
_PER_POINT = ("point_times", "intensity", "ring", "ranges", "angles")
# what a scalar field may hold beyond its type (docs/online.md): closed intervals; None: no bound on that side.
# A float field is finite unless named in _MAY_BE_INF (a LiDAR's max_range: inf when the driver gives none) or
# _MAY_BE_NAN (a fix's alt: NaN when the receiver reports no altitude, NMEA GGA with an empty field; the GNSS
# frontend then places the fix at height 0). A field in _REQUIRED must be given (its default is no measurement).
_RANGES: dict[str, tuple[Optional[float], Optional[float]]] = {
    "lat": (-90.0, 90.0), "lon": (-180.0, 180.0), "hdop": (0.0, None), "speed_mps": (0.0, None),
    "confidence": (0.0, 1.0), "max_range": (0.0, None), "num_satellites": (0, None)}
_MAY_BE_INF = {"max_range"}
_MAY_BE_NAN = {"alt"}
_REQUIRED = {GnssFix: ("lat", "lon")}
_INT_MAX = 2**63 - 1


def _field_kind(hint: Any) -> tuple[Any, bool]:
    """(base type, None allowed) of a dataclass field's annotation."""
    if typing.get_origin(hint) is typing.Union:
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        return (args[0] if len(args) == 1 else object), True
    return hint, False


# field name -> (base type, optional), per message class, from the dataclasses' own annotations
_FIELDS: dict[type, dict[str, tuple[Any, bool]]] = {
    cls: {n: _field_kind(h) for n, h in typing.get_type_hints(cls).items() if n in {f.name for f in dataclasses.fields(cls)}}
    for cls in TYPES.values()}


class FrameError(ValueError):
    """A frame that cannot become a message; ``reason`` is the counted rejection key."""

    def __init__(self, reason: str, detail: str = "", seq: Optional[int] = None, field: Optional[str] = None) -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
        self.detail = detail
        self.seq = seq
        self.field = field  # the message field at fault, when one is (the ack names it)


@dataclass
class Frame:
    seq: int
    t: float
    type_code: int
    msg: Stamped

    @property
    def kind(self) -> str:
        return self.msg.kind


def _scalar(v: Any) -> Any:
    if isinstance(v, enum.Enum):
        return int(v.value)
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    return v


def encode(msg: Stamped, seq: int) -> bytes:
    """One message as a binary frame (float64 points: no precision lost in transit)."""
    code = _CODE.get(type(msg))
    if code is None:
        raise TypeError(f"no wire type for {type(msg).__name__}")
    fields: dict[str, Any] = {}
    arrays: list[list] = []
    blobs: list[bytes] = []
    for f in dataclasses.fields(msg):
        if f.name == "t":
            continue
        v = getattr(msg, f.name)
        if v is None:
            continue
        if isinstance(v, np.ndarray):
            a = np.ascontiguousarray(v)
            if a.dtype.kind not in "fiu":
                raise TypeError(f"{f.name}: array dtype {a.dtype} not numeric")
            a = a.astype(a.dtype.newbyteorder("<"), copy=False)
            arrays.append([f.name, a.dtype.str[1:], list(a.shape)])
            blobs.append(a.tobytes())
        else:
            fields[f.name] = _scalar(v)
    header = json.dumps({"fields": fields, "arrays": arrays}, separators=(",", ":")).encode()
    if len(header) > 65535:
        raise ValueError("frame header over 64 kB")
    return PREFIX.pack(MAGIC, code, 0, len(header), int(seq), float(msg.t)) + header + b"".join(blobs)


def peek(buf: bytes) -> tuple[int, int, float]:
    """(type code, seq, t) from the 24-byte prefix, or FrameError."""
    if len(buf) < PREFIX.size:
        raise FrameError("truncated_frame", f"{len(buf)} bytes, prefix needs {PREFIX.size}")
    magic, code, _flags, hlen, seq, t = PREFIX.unpack_from(buf)
    if magic != MAGIC:
        raise FrameError("bad_magic", repr(magic))
    if code not in TYPES:
        raise FrameError("unknown_type", str(code), seq)
    if not math.isfinite(t):
        raise FrameError("time_not_finite", str(t), seq)
    if PREFIX.size + hlen > len(buf):
        raise FrameError("truncated_frame", f"header of {hlen} bytes past the end", seq)
    return code, seq, t


def decode(buf: bytes, max_points: int = 1_000_000, origin: str = "") -> Frame:
    """Parse and validate a frame into its Stamped message; every failure is a FrameError with a reason."""
    code, seq, t = peek(buf)
    hlen = PREFIX.unpack_from(buf)[3]
    try:
        header = json.loads(bytes(buf[PREFIX.size:PREFIX.size + hlen]))
        fields = dict(header.get("fields", {}))
        arrays = list(header.get("arrays", []))
    except (ValueError, TypeError, AttributeError, RecursionError) as exc:  # RecursionError: arrays nested deep
        raise FrameError("bad_header", f"{type(exc).__name__}: {exc}"[:100], seq) from None
    cls = TYPES[code]
    kinds = _FIELDS[cls]
    names = set(kinds) - {"t"}
    if not isinstance(fields, dict) or not isinstance(arrays, list):
        raise FrameError("bad_header", "fields must be an object and arrays a list", seq)
    kwargs: dict[str, Any] = {}
    for k, v in fields.items():
        if k not in names:
            raise FrameError("unknown_field", f"{cls.__name__}.{k}", seq, field=k)
        if isinstance(v, (dict, list)):
            raise FrameError("bad_field", f"{cls.__name__}.{k}: must be a scalar", seq, field=k)
        kwargs[k] = _check_scalar(cls, k, v, kinds[k], seq)
    for k in _REQUIRED.get(cls, ()):
        if k not in kwargs:
            raise FrameError("bad_field", f"{cls.__name__}.{k}: missing", seq, field=k)
    off = PREFIX.size + hlen
    for item in arrays:
        try:
            name, dt, shape = item
            if not isinstance(name, str) or not isinstance(dt, str) or not isinstance(shape, list):
                raise TypeError
        except (ValueError, TypeError):
            raise FrameError("bad_header", f"array descriptor {item!r}"[:120], seq) from None
        if name not in names:
            raise FrameError("unknown_field", f"{cls.__name__}.{name}", seq, field=name)
        if kinds[name][0] is not np.ndarray:
            raise FrameError("bad_field", f"{cls.__name__}.{name}: a scalar, not an array (put it in fields)", seq,
                             field=name)
        if dt not in _DTYPES or len(shape) > 3 or not all(isinstance(s, int) and not isinstance(s, bool) for s in shape):
            raise FrameError("bad_array", f"{name}: dtype {dt!r} shape {shape}"[:120], seq, field=name)
        shape = tuple(shape)
        if any(s < 0 for s in shape):
            raise FrameError("bad_array", f"{name}: dtype {dt!r} shape {shape}"[:120], seq, field=name)
        n = math.prod(shape)  # Python ints: exact, where numpy's int64 product wraps (2**40 x 2**40 -> 0)
        nbytes = n * int(dt[1])
        if nbytes > len(buf):
            raise FrameError("bad_shape", f"{name}: shape {list(shape)} needs {nbytes} bytes, the frame has {len(buf)}"[:160],
                             seq, field=name)
        if off + nbytes > len(buf):
            raise FrameError("truncated_frame", f"array {name} needs {nbytes} bytes", seq, field=name)
        try:
            a = np.frombuffer(buf, dtype=np.dtype("<" + dt), count=n, offset=off).reshape(shape).copy()  # frontends may write
        except ValueError as exc:  # no shape that passed the checks above should get here; a frame error if one does
            raise FrameError("bad_shape", f"{name}: {exc}"[:120], seq, field=name) from None
        off += nbytes
        if name in _FIXED and a.size != int(np.prod(_FIXED[name])):
            raise FrameError("bad_shape", f"{name} has {a.size} values, needs {int(np.prod(_FIXED[name]))}", seq, field=name)
        if name in _SHAPES:
            a = a.reshape(_SHAPES[name])
        elif name in _FIXED:
            a = a.reshape(_FIXED[name])
        kwargs[name] = a
    if off != len(buf):
        raise FrameError("trailing_bytes", f"{len(buf) - off} bytes after the last array", seq)
    if cls is LidarScan:
        pts = kwargs.get("points")
        if pts is None or pts.ndim != 2 or pts.shape[1] != 3:
            raise FrameError("bad_shape", "points must be N x 3", seq, field="points")
        if len(pts) > max_points:
            raise FrameError("too_many_points", f"{len(pts)} > {max_points}", seq)
        for name in _PER_POINT[:3]:
            if name in kwargs and (np.ndim(kwargs[name]) != 1 or len(kwargs[name]) != len(pts)):
                raise FrameError("bad_shape", f"{name} has shape {np.shape(kwargs[name])} for {len(pts)} points", seq,
                                 field=name)
    if origin and not kwargs.get("origin"):
        kwargs["origin"] = origin
    try:
        msg = cls(t=t, **kwargs)
    except (TypeError, ValueError) as exc:
        raise FrameError("bad_field", str(exc)[:120], seq) from None
    return Frame(seq, t, code, msg)


def _check_scalar(cls: type, name: str, v: Any, kind: tuple[Any, bool], seq: int) -> Any:
    """One scalar field against its dataclass annotation and _RANGES: the value to build the message with, or
    FrameError ``bad_field`` naming the field. A message the estimator would choke on (a latitude of "abc"
    or 1e9) is refused in its ack, before it is journaled, instead of failing on every replay."""
    base, optional = kind
    where = f"{cls.__name__}.{name}"

    def bad(why: str) -> FrameError:
        return FrameError("bad_field", f"{where}: {why}"[:160], seq, field=name)

    if v is None:
        if optional:
            return None
        raise bad("may not be null")
    if base is np.ndarray:
        raise bad("an array: list it in arrays, not in fields")
    if base is str:
        if not isinstance(v, str):
            raise bad(f"{v!r} is not a string")
        return v
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise bad(f"{v!r} is not a number")
    if base is GnssStatus:
        if not isinstance(v, int) or v not in GnssStatus._value2member_map_:
            raise bad(f"status {v!r} is not one of {sorted(GnssStatus._value2member_map_)}")
        return GnssStatus(v)
    if base is int:
        if not isinstance(v, int):
            raise bad(f"{v!r} is not an integer")
        if abs(v) > _INT_MAX:
            raise bad(f"{v} outside the 64-bit range")
    elif base is float:
        try:
            v = float(v)
        except OverflowError:  # a JSON integer of hundreds of digits
            raise bad("too large for a float") from None
        if math.isnan(v) and name not in _MAY_BE_NAN:
            raise bad("NaN")
        if math.isinf(v) and name not in _MAY_BE_INF:
            raise bad(f"{v} is not finite")
    else:  # a scalar annotation this table does not know: a new message field needs a rule here
        raise bad(f"no wire rule for type {base!r}")
    lo, hi = _RANGES.get(name, (None, None))
    if not math.isnan(v) and ((lo is not None and v < lo) or (hi is not None and v > hi)):
        raise bad(f"{v!r} outside [{'-inf' if lo is None else lo}, {'inf' if hi is None else hi}]")
    return v


class RelocalizationError(ValueError):
    """A ``POST /relocalize`` body that is not a pose and sigmas; ``field`` and ``reason`` name what is wrong."""

    def __init__(self, field: str, reason: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.reason = reason
        self.message = message


ORTHONORMAL_TOL = 1e-6


def check_relocalization(pose: Any, sigmas: Any = None) -> tuple[np.ndarray, Optional[np.ndarray]]:
    """(4x4 world_T_body, 6 sigmas or None) from what a client sent, or RelocalizationError.

    The pose is 16 finite numbers (row-major), last row [0, 0, 0, 1], a rotation orthonormal within
    1e-6 (max |R^T R - I|) with determinant +1; sigmas are 6 finite positive numbers [rot x3 rad,
    trans x3 m]. A rotation scaled by 2 or an all-zero matrix became a prior the smoother then
    followed (quaternion norms of 1.32, 13 m jumps): refused here instead.
    """
    P = _numbers("pose", pose, 16).reshape(4, 4)
    if not np.all(np.isfinite(P)):
        raise RelocalizationError("pose", "not_finite", "every one of the 16 numbers must be finite")
    if not np.allclose(P[3], [0.0, 0.0, 0.0, 1.0], rtol=0.0, atol=1e-9):
        raise RelocalizationError("pose", "bad_last_row", f"last row must be [0, 0, 0, 1], not {P[3].tolist()}")
    R = P[:3, :3]
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if not err <= ORTHONORMAL_TOL:
        raise RelocalizationError("pose", "rotation_not_orthonormal",
                                  f"rotation not orthonormal: max |R^T R - I| = {err:.3g} > {ORTHONORMAL_TOL:g}")
    det = float(np.linalg.det(R))
    if det < 0:
        raise RelocalizationError("pose", "rotation_not_proper", f"rotation determinant {det:.6g}: a reflection, not +1")
    if sigmas is None:
        return P, None
    sig = _numbers("sigmas", sigmas, 6)
    if not np.all(np.isfinite(sig)):
        raise RelocalizationError("sigmas", "not_finite", f"sigmas must be finite, not {sig.tolist()}")
    if not np.all(sig > 0):
        raise RelocalizationError("sigmas", "not_positive", f"sigmas must be positive, not {sig.tolist()}")
    return P, sig


def _numbers(field: str, v: Any, n: int) -> np.ndarray:
    """``n`` numbers (JSON numbers, a list or array; no strings or booleans) as float64, or RelocalizationError."""
    if isinstance(v, np.ndarray):
        v = v.reshape(-1).tolist()
    if not isinstance(v, Sequence) or isinstance(v, (str, bytes)):
        raise RelocalizationError(field, "not_a_list", f"must be a list of {n} numbers, not {type(v).__name__}")
    flat = list(v)
    if len(flat) == 4 and n == 16 and all(isinstance(r, Sequence) and not isinstance(r, str) for r in flat):
        flat = [x for r in flat for x in r]  # a 4x4 nested list is as good as 16 numbers
    if len(flat) != n:
        raise RelocalizationError(field, "wrong_length", f"must be {n} numbers, got {len(flat)}")
    for x in flat:
        if isinstance(x, bool) or not isinstance(x, (int, float, np.floating, np.integer)):
            raise RelocalizationError(field, "not_a_number", f"{x!r} is not a number")
    return np.asarray(flat, dtype=np.float64)
