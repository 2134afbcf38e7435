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
from dataclasses import dataclass
from typing import Any, Optional, Type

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

__all__ = ["encode", "decode", "peek", "FrameError", "Frame", "MAGIC", "TYPES", "PREFIX"]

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


class FrameError(ValueError):
    """A frame that cannot become a message; ``reason`` is the counted rejection key."""

    def __init__(self, reason: str, detail: str = "", seq: Optional[int] = None) -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
        self.detail = detail
        self.seq = seq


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
    except (ValueError, TypeError, AttributeError) as exc:
        raise FrameError("bad_header", str(exc)[:100], seq) from None
    cls = TYPES[code]
    names = {f.name for f in dataclasses.fields(cls)} - {"t"}
    kwargs: dict[str, Any] = {}
    for k, v in fields.items():
        if k not in names:
            raise FrameError("unknown_field", f"{cls.__name__}.{k}", seq)
        if isinstance(v, (dict, list)):
            raise FrameError("bad_field", f"{k} must be a scalar", seq)
        kwargs[k] = v
    off = PREFIX.size + hlen
    for item in arrays:
        try:
            name, dt, shape = item
            shape = tuple(int(s) for s in shape)
        except (ValueError, TypeError):
            raise FrameError("bad_header", f"array descriptor {item!r}", seq) from None
        if name not in names:
            raise FrameError("unknown_field", f"{cls.__name__}.{name}", seq)
        if dt not in _DTYPES or any(s < 0 for s in shape) or len(shape) > 3:
            raise FrameError("bad_array", f"{name}: dtype {dt!r} shape {shape}", seq)
        n = int(np.prod(shape)) if shape else 1
        nbytes = n * int(dt[1])
        if off + nbytes > len(buf):
            raise FrameError("truncated_frame", f"array {name} needs {nbytes} bytes", seq)
        a = np.frombuffer(buf, dtype=np.dtype("<" + dt), count=n, offset=off).reshape(shape).copy()  # frontends may write
        off += nbytes
        if name in _FIXED and a.size != int(np.prod(_FIXED[name])):
            raise FrameError("bad_shape", f"{name} has {a.size} values, needs {int(np.prod(_FIXED[name]))}", seq)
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
            raise FrameError("bad_shape", "points must be N x 3", seq)
        if len(pts) > max_points:
            raise FrameError("too_many_points", f"{len(pts)} > {max_points}", seq)
        for name in _PER_POINT[:3]:
            if name in kwargs and len(kwargs[name]) != len(pts):
                raise FrameError("bad_shape", f"{name} has {len(kwargs[name])} values for {len(pts)} points", seq)
    if cls is GnssFix and "status" in kwargs:
        try:
            kwargs["status"] = GnssStatus(int(kwargs["status"]))
        except (ValueError, TypeError):
            raise FrameError("bad_field", f"status {kwargs['status']!r}", seq) from None
    if origin and not kwargs.get("origin"):
        kwargs["origin"] = origin
    try:
        msg = cls(t=t, **kwargs)
    except (TypeError, ValueError) as exc:
        raise FrameError("bad_field", str(exc)[:120], seq) from None
    return Frame(seq, t, code, msg)
