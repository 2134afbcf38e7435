"""sensor_msgs/PointCloud2 bytes <-> structured numpy arrays, both ways, in one place.

The reader (io/rosbag.py) decodes with :func:`decode_pointcloud2`; the simulator and the tests
encode with :func:`encode_pointcloud2`. Keeping both here means the byte layout (PointField
datatypes 1..8, ``point_step``, ``row_step`` padding, ``is_bigendian``) is written down once and
round-trips by construction. numpy does the decoding itself: a PointCloud2 buffer *is* a
structured array with explicit offsets and itemsize, so ``np.frombuffer`` with the right dtype
reads it without a Python loop.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Iterable, Mapping, Optional, Sequence, Union

import numpy as np

__all__ = [
    "POINTFIELD_DTYPES",
    "PointField",
    "PointCloud2Error",
    "EncodedCloud",
    "pointcloud2_dtype",
    "decode_pointcloud2",
    "decode_pointcloud2_msg",
    "encode_pointcloud2",
    "pointcloud2_msg",
]

# sensor_msgs/PointField datatype constants (PointField.msg) -> numpy base type.
POINTFIELD_DTYPES: dict[int, str] = {
    1: "i1",  # INT8
    2: "u1",  # UINT8
    3: "i2",  # INT16
    4: "u2",  # UINT16
    5: "i4",  # INT32
    6: "u4",  # UINT32
    7: "f4",  # FLOAT32
    8: "f8",  # FLOAT64
}
_DATATYPE_OF: dict[str, int] = {np.dtype(v).str[1:]: k for k, v in POINTFIELD_DTYPES.items()}


class PointCloud2Error(ValueError):
    """The cloud's layout is inconsistent (unknown datatype, fields past point_step, short data)."""


@dataclass(frozen=True)
class PointField:
    """One sensor_msgs/PointField: name, byte offset in the point, datatype code 1..8, count."""

    name: str
    offset: int
    datatype: int
    count: int = 1


def _as_field(f: Any) -> PointField:
    if isinstance(f, PointField):
        return f
    if isinstance(f, Mapping):
        return PointField(str(f["name"]), int(f["offset"]), int(f["datatype"]), int(f.get("count", 1)))
    if isinstance(f, tuple):
        return PointField(*f)
    # a ROS message object (rosbags' sensor_msgs__msg__PointField), duck-typed
    return PointField(str(f.name), int(f.offset), int(f.datatype), int(f.count))


def pointcloud2_dtype(fields: Iterable[Any], point_step: int, is_bigendian: bool = False) -> np.dtype:
    """The numpy structured dtype of one point: named fields at their offsets, itemsize point_step.

    Fields with ``count > 1`` become sub-arrays; padding bytes between fields are skipped by the
    offsets. Raises PointCloud2Error naming the field when the layout cannot be honoured.
    """
    order = ">" if is_bigendian else "<"
    names, formats, offsets = [], [], []
    for raw in fields:
        f = _as_field(raw)
        if f.datatype not in POINTFIELD_DTYPES:
            raise PointCloud2Error(f"field {f.name!r}: unknown PointField datatype {f.datatype}")
        if f.count < 1:
            # count 0 appears in some drivers for unused fields: it holds no bytes
            continue
        base = np.dtype(order + POINTFIELD_DTYPES[f.datatype])
        if f.offset < 0 or f.offset + base.itemsize * f.count > point_step:
            raise PointCloud2Error(
                f"field {f.name!r}: offset {f.offset} + {base.itemsize * f.count} bytes exceeds point_step {point_step}"
            )
        if f.name in names:
            raise PointCloud2Error(f"field {f.name!r} appears twice")
        names.append(f.name)
        formats.append(base if f.count == 1 else (base, (f.count,)))
        offsets.append(f.offset)
    try:
        return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": int(point_step)})
    except ValueError as exc:  # overlapping fields
        raise PointCloud2Error(f"fields overlap: {exc}") from None


def decode_pointcloud2(
    data: Union[bytes, bytearray, memoryview, np.ndarray],
    fields: Sequence[Any],
    point_step: int,
    width: int,
    height: int = 1,
    row_step: Optional[int] = None,
    is_bigendian: bool = False,
) -> np.ndarray:
    """Decode a PointCloud2 buffer into a flat structured array of ``width * height`` points.

    ``row_step`` larger than ``width * point_step`` (row padding) is honoured; data shorter than
    ``row_step * height`` raises PointCloud2Error (a truncated message, never a partial cloud).
    The result is in native byte order so downstream arithmetic is plain numpy.
    """
    point_step = int(point_step)
    width, height = int(width), int(height)
    row_step = width * point_step if row_step is None else int(row_step)
    if point_step <= 0 and width * height > 0:
        raise PointCloud2Error(f"point_step {point_step} must be positive")
    if row_step < width * point_step:
        raise PointCloud2Error(f"row_step {row_step} < width {width} * point_step {point_step}")
    dtype = pointcloud2_dtype(fields, max(point_step, 1), is_bigendian)
    buf = np.frombuffer(memoryview(data).cast("B") if not isinstance(data, np.ndarray) else data.view(np.uint8), dtype=np.uint8)
    need = row_step * height
    if buf.size < need:
        raise PointCloud2Error(f"data has {buf.size} bytes, layout needs {need} (row_step {row_step} x height {height})")
    if width * height == 0:
        return np.zeros(0, dtype=dtype.newbyteorder("=") if is_bigendian else dtype)
    rows = buf[:need].reshape(height, row_step)[:, : width * point_step]
    pts = np.ascontiguousarray(rows).view(dtype).reshape(-1)
    if is_bigendian:
        pts = pts.astype(pts.dtype.newbyteorder("="))
    return pts


def decode_pointcloud2_msg(msg: Any) -> np.ndarray:
    """Decode a deserialized sensor_msgs/PointCloud2 message object (ROS 1 or ROS 2)."""
    return decode_pointcloud2(
        msg.data, msg.fields, msg.point_step, msg.width, msg.height, msg.row_step, bool(msg.is_bigendian)
    )


@dataclass(frozen=True)
class EncodedCloud:
    """The layout part of a PointCloud2 (everything except the header), ready to put in a message."""

    fields: tuple[PointField, ...]
    point_step: int
    row_step: int
    width: int
    height: int
    is_bigendian: bool
    is_dense: bool
    data: np.ndarray  # uint8


def encode_pointcloud2(
    columns: Union[np.ndarray, Mapping[str, np.ndarray]],
    height: int = 1,
    is_bigendian: bool = False,
) -> EncodedCloud:
    """Encode columns (a dict name -> 1-D array, or a structured array) as PointCloud2 bytes.

    Each column keeps its numpy type, which must be one of the eight PointField types; fields are
    packed without padding in the given order. ``height > 1`` makes an organised cloud
    (``width = n / height``). ``is_dense`` is set when no float field holds a NaN or inf.
    """
    if isinstance(columns, np.ndarray):
        if columns.dtype.names is None:
            raise PointCloud2Error("a plain array has no field names: pass a structured array or a dict")
        columns = {name: columns[name] for name in columns.dtype.names}
    specs, n = [], None
    for name, col in columns.items():
        arr = np.asarray(col)
        count = 1 if arr.ndim == 1 else int(np.prod(arr.shape[1:]))
        key = arr.dtype.str[1:]
        if key not in _DATATYPE_OF:
            raise PointCloud2Error(f"field {name!r}: numpy type {arr.dtype} has no PointField datatype")
        if n is None:
            n = arr.shape[0]
        elif arr.shape[0] != n:
            raise PointCloud2Error(f"field {name!r} has {arr.shape[0]} points, expected {n}")
        specs.append((name, arr, _DATATYPE_OF[key], count))
    n = n or 0
    if height < 1 or n % height:
        raise PointCloud2Error(f"{n} points cannot form {height} rows")
    fields, offset = [], 0
    for name, arr, dt, count in specs:
        fields.append(PointField(name, offset, dt, count))
        offset += np.dtype(POINTFIELD_DTYPES[dt]).itemsize * count
    point_step = offset
    dtype = pointcloud2_dtype(fields, point_step, is_bigendian)
    out = np.zeros(n, dtype=dtype)
    dense = True
    for name, arr, dt, count in specs:
        out[name] = arr.reshape(n, count) if count > 1 else arr
        if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
            dense = False
    width = n // height if height else 0
    return EncodedCloud(
        fields=tuple(fields),
        point_step=point_step,
        row_step=point_step * width,
        width=width,
        height=height,
        is_bigendian=is_bigendian,
        is_dense=dense,
        data=out.view(np.uint8).reshape(-1).copy(),
    )


def pointcloud2_msg(typestore: Any, cloud: EncodedCloud, stamp_ns: int, frame_id: str) -> Any:
    """Build a sensor_msgs/PointCloud2 message object of ``typestore`` (rosbags) from a cloud.

    Works for ROS 1 and ROS 2 typestores alike (the field names are the same); serialising it
    is the caller's business (``typestore.serialize_cdr`` / ``serialize_ros1``).
    """
    Time = typestore.types["builtin_interfaces/msg/Time"]
    Header = typestore.types["std_msgs/msg/Header"]
    PF = typestore.types["sensor_msgs/msg/PointField"]
    PC2 = typestore.types["sensor_msgs/msg/PointCloud2"]
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    header_kw = {"stamp": Time(sec=sec, nanosec=nsec), "frame_id": frame_id}
    if "seq" in Header.__dataclass_fields__:  # ROS 1 header
        header_kw["seq"] = 0
    return PC2(
        header=Header(**header_kw),
        height=cloud.height,
        width=cloud.width,
        fields=[PF(name=f.name, offset=f.offset, datatype=f.datatype, count=f.count) for f in cloud.fields],
        is_bigendian=cloud.is_bigendian,
        point_step=cloud.point_step,
        row_step=cloud.row_step,
        data=cloud.data,
        is_dense=cloud.is_dense,
    )
