"""Property-based fuzzing of the three parsers that take bytes from outside: NMEA lines, CARMEN lines and
the daemon's binary frames.

The property is the project's rule for bad input: no exception escapes, and every input is either
accepted or rejected with a counted reason. For the two line readers that is an exact ledger: every
line the reader calls a line (its own splitting, blank and ``#`` lines aside) is a verified sentence /
a parsed record, or a counted line-level rejection. For the frame decoder every frame is a Frame or a
FrameError whose reason is one the daemon counts.

Inputs mix well-formed records with fields swapped for hostile tokens (NaN, -1, 400-digit integers,
'²' that str.isdigit accepts and int() refuses, empty fields, wrong counts) and plain random text, so
the search reaches the field decoders instead of dying at the checksum. Bounded (200 examples each,
derandomized, no example database written into the repository) so the file runs in seconds.
"""

from __future__ import annotations

import json
import math
import struct
from pathlib import Path
from typing import Optional

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from graphloc.io.carmen import CarmenLog, CarmenScan
from graphloc.io.nmea import NmeaLog, nmea_checksum
from graphloc.online.protocol import _FIELDS, PREFIX, TYPES, FrameError, decode, encode
from graphloc.types import GnssFix, GnssStatus, ImuSample, LidarScan, WheelOdometry

FUZZ = settings(max_examples=200, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


#: tokens that have broken parsers: non-finite and negative numbers, digits int() refuses, huge integers
HOSTILE = ["", "-1", "-0", "0", "nan", "NaN", "inf", "-inf", "1e400", "1e308", "9" * 400, "²²0000", "¹²³",
           "1_0", "0x10", " ", "99.99", "+5", ".", "-", "e5", "4807.038", "N", "S", "E", "W", "A", "V", "M"]
_TEXT = st.characters(codec="latin-1", exclude_characters="\n\r")


def _token(extra: list[str]) -> st.SearchStrategy[str]:
    return st.one_of(
        st.sampled_from(HOSTILE),
        st.sampled_from(HOSTILE + extra),
        st.floats(allow_nan=True, allow_infinity=True).map(repr),
        st.integers(min_value=-(10**30), max_value=10**30).map(str),
        st.text(alphabet=st.characters(codec="latin-1", exclude_characters=",*\n\r$!"), max_size=6),
    )


# ---------------------------------------------------------------- NMEA

GGA = "120000.00,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,".split(",")
RMC = "120000.00,A,4807.038,N,01131.000,E,0.5,54.7,230394,003.1,W".split(",")
GSA = "A,3,04,05,,09,12,,,24,,,,,2.5,1.3,2.1".split(",")
GST = "120000.00,0.006,0.023,0.020,273.6,0.023,0.020,0.031".split(",")
ZDA = "120000.00,23,03,1994,00,00".split(",")
BASES = {"GGA": GGA, "RMC": RMC, "GSA": GSA, "GST": GST, "ZDA": ZDA, "GSV": ["2", "1", "08"], "VTG": ["054.7", "T"]}
NMEA_TOKEN = _token(["120000.00", "120001.00", "235959.99", "240000", "010124", "320199", "1", "4", "6", "9"])


@st.composite
def nmea_sentence(draw, types: Optional[list[str]] = None) -> str:
    """A sentence: a real one's fields with up to four replaced, cut or extended; checksum right, wrong or absent."""
    stype = draw(st.sampled_from(types or sorted(BASES) + ["XYZ"]))
    fields = list(BASES.get(stype, ["1", "2"]))
    if fields[0] == "120000.00":  # a fresh time of day, or every sentence after the first is one epoch's duplicate
        fields[0] = f"12{draw(st.integers(0, 59)):02d}{draw(st.integers(0, 59)):02d}.{draw(st.integers(0, 99)):02d}"
    for _ in range(draw(st.integers(0, 3))):
        fields[draw(st.integers(0, len(fields) - 1))] = draw(NMEA_TOKEN)
    if draw(st.integers(0, 3)) == 3:
        fields = fields[: draw(st.integers(0, len(fields)))] + draw(st.lists(NMEA_TOKEN, max_size=3))
    talker = draw(st.sampled_from(["GP", "GN", "GL", "BD", "GA", "", "P"]))
    body = ",".join([talker + stype] + fields)
    tail = draw(st.sampled_from(["right", "right", "right", "wrong", "none"]))
    cs = nmea_checksum(body)
    line = "$" + body + {"right": f"*{cs:02X}", "wrong": f"*{(cs + 1) % 256:02X}", "none": ""}[tail]
    wrap = draw(st.sampled_from(["plain", "plain", "android", "garbage"]))
    if wrap == "android":
        line = f"NMEA,{line},{draw(st.integers(min_value=0, max_value=10**40))}"
    elif wrap == "garbage":
        line = draw(st.text(alphabet=_TEXT, max_size=5)) + line
    return line


NMEA_LINE = st.one_of(nmea_sentence(), nmea_sentence(), st.text(alphabet=_TEXT, max_size=60), st.just("# comment"))


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    """One folder for the module: each example rewrites its parser's one file (a function-scoped tmp_path
    would be shared across hypothesis examples anyway, which hypothesis warns about)."""
    return tmp_path_factory.mktemp("fuzz")


def _read_nmea(work: Path, lines: list[str]) -> tuple[NmeaLog, list, list[str]]:
    p = work / "fuzz.nmea"
    p.write_bytes("\n".join(lines).encode("latin-1"))
    src = NmeaLog(p)
    fixes = src.read_all()  # must not raise
    text = p.read_bytes().decode("latin-1")
    counted = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]  # the reader's lines
    return src, fixes, counted


def _check_fix(f) -> None:
    assert math.isfinite(f.t) and -90 <= f.lat <= 90 and -180 <= f.lon <= 180
    assert f.hdop is None or (math.isfinite(f.hdop) and f.hdop >= 0)
    assert f.num_satellites is None or f.num_satellites >= 0
    assert f.speed_mps is None or (math.isfinite(f.speed_mps) and f.speed_mps >= 0)
    if f.covariance_enu is not None:
        assert np.all(np.isfinite(f.covariance_enu)) and np.all(np.diag(f.covariance_enu) >= 0)


LINE_LEVEL = ("not_a_sentence", "no_checksum", "bad_checksum")


@FUZZ
@given(st.lists(NMEA_LINE, min_size=1, max_size=12))
def test_nmea_every_line_is_a_sentence_or_a_counted_rejection(work, lines):
    src, fixes, counted = _read_nmea(work, lines)
    assert len(counted) == sum(src.sentences.values()) + sum(src.rejections[r] for r in LINE_LEVEL)
    for f in fixes:
        _check_fix(f)
    assert all(r in src.rejections.examples for r in src.rejections.counts)  # every count has its example


@FUZZ
@given(st.lists(nmea_sentence(types=["GGA"]), min_size=1, max_size=10))
def test_nmea_every_gga_is_a_fix_or_one_counted_rejection(work, lines):
    """A file of GGA sentences only: each verified GGA ends as exactly one fix or exactly one rejection."""
    src, fixes, _ = _read_nmea(work, lines)
    line_level = sum(src.rejections[r] for r in LINE_LEVEL)
    assert src.sentences["GGA"] == len(fixes) + src.rejections.total() - line_level
    for f in fixes:
        _check_fix(f)


# ---------------------------------------------------------------- CARMEN

NUM = _token(["0.5", "1.0", "81.83", "-3.14", "1700000000.25", "nohost"])
GOOD = st.floats(min_value=-100, max_value=100).map(lambda x: f"{x:.3f}")


@st.composite
def carmen_line(draw) -> bytes:
    """FLASER / ODOM / ROBOTLASER1 / PARAM records of the right shape (numbers, then ``ipc_timestamp hostname
    logger_timestamp``) with up to three tokens made hostile and sometimes a count that lies; or any bytes."""
    kind = draw(st.sampled_from(["FLASER", "ODOM", "ROBOTLASER1", "PARAM", "RLASER", "raw"]))
    if kind == "raw":
        return draw(st.binary(max_size=80)).replace(b"\n", b" ")
    stamp = [f"{draw(st.floats(0, 1e4)):.6f}", "nohost", "0.0"]
    if kind == "FLASER":
        n = draw(st.integers(0, 8))
        toks = [str(n)] + draw(st.lists(GOOD, min_size=n + 6, max_size=n + 6)) + stamp
    elif kind == "ODOM":
        toks = draw(st.lists(GOOD, min_size=6, max_size=6)) + stamp
    elif kind == "ROBOTLASER1":
        n, m = draw(st.integers(0, 6)), draw(st.integers(0, 6))
        toks = (["0"] + draw(st.lists(GOOD, min_size=6, max_size=6)) + [str(n)] + draw(st.lists(GOOD, min_size=n, max_size=n))
                + [str(m)] + draw(st.lists(GOOD, min_size=m, max_size=m)) + draw(st.lists(GOOD, min_size=11, max_size=11))
                + stamp)
    elif kind == "PARAM":
        toks = [draw(st.sampled_from(["robot_front_laser_max", "x"]))] + draw(st.lists(GOOD, max_size=4))
    else:
        toks = draw(st.lists(GOOD, max_size=6))
    for _ in range(draw(st.integers(0, 3))):
        if toks:
            toks[draw(st.integers(0, len(toks) - 1))] = draw(NUM)
    if toks and draw(st.integers(0, 3)) == 3:  # a field dropped or added
        i = draw(st.integers(0, len(toks) - 1))
        toks = toks[:i] + draw(st.lists(NUM, max_size=2)) + toks[i + draw(st.integers(0, 1)):]
    return " ".join([kind] + toks).encode("utf-8")


@FUZZ
@given(st.lists(st.one_of(carmen_line(), st.just(b"# comment"), st.just(b"")), min_size=1, max_size=10))
def test_carmen_every_line_is_a_record_or_a_counted_rejection(work, lines):
    p = work / "fuzz.clf"
    p.write_bytes(b"\n".join(lines) + b"\n")
    src = CarmenLog(p)
    msgs = src.read_all()  # must not raise
    toks = [ln.split() for ln in p.read_bytes().split(b"\n")]
    counted = [t for t in toks if t and not t[0].startswith(b"#")]
    params_kept = sum(1 for t in counted if t[0] == b"PARAM" and len(t) >= 3)
    assert len(counted) == sum(src.lines.values()) + src.rejections.total() + params_kept
    for m in msgs:
        assert math.isfinite(m.t)
        if isinstance(m, CarmenScan):
            assert np.all(np.isfinite(m.points)) and np.all(np.isfinite(m.odom_pose))
        elif isinstance(m, WheelOdometry):
            assert np.all(np.isfinite(m.pose))


# ---------------------------------------------------------------- daemon frames (graphloc/online/protocol.py)

#: FrameError reasons the daemon counts (docs/online.md)
FRAME_REASONS = {"bad_array", "bad_field", "bad_header", "bad_magic", "bad_shape", "time_not_finite",
                 "too_many_points", "trailing_bytes", "truncated_frame", "unknown_field", "unknown_type"}
DTYPES = ["f4", "f8", "i1", "i2", "i4", "i8", "u1", "u2", "u4", "u8", "f2", "c8", "x", ""]
JSON = st.recursive(
    st.one_of(st.none(), st.booleans(), st.integers(), st.floats(), st.text(max_size=5)),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=4), inner, max_size=3),
    max_leaves=6,
)


def _outcome(buf: bytes) -> str:
    """'accepted' or 'rejected:<reason>'; any other exception fails the test."""
    try:
        fr = decode(buf)
    except FrameError as exc:
        assert exc.reason in FRAME_REASONS, exc.reason
        return f"rejected:{exc.reason}"
    assert isinstance(fr.msg, TYPES[fr.type_code]) and math.isfinite(fr.t)
    if isinstance(fr.msg, GnssFix):
        assert -90 <= fr.msg.lat <= 90 and -180 <= fr.msg.lon <= 180
    if isinstance(fr.msg, LidarScan):
        assert fr.msg.points.ndim == 2 and fr.msg.points.shape[1] == 3
    return "accepted"


SHAPES = [[3], [4], [6], [9], [16], [36], [3, 3], [4, 4], [6, 6], [0, 3], [1, 3], [5, 3], [5], [], [2, 2, 2]]
SCALAR = st.one_of(st.floats(), st.floats(min_value=-1e3, max_value=1e3), st.integers(min_value=-(2**70), max_value=2**70),
                   st.integers(min_value=2**1024, max_value=2**1100), st.text(max_size=4), st.none(), st.booleans(), JSON)


@st.composite
def frame(draw) -> bytes:
    """A prefix (mostly a known type) and a JSON header naming that type's fields with any JSON value and its
    array fields with real and wrong dtypes and shapes, then array bytes sized for the descriptors (so the
    message checks are reached) or random."""
    # hypothesis favours 0 and small values: the rare branch is on the largest value of each choice
    code = draw(st.integers(0, 255)) if draw(st.integers(0, 9)) == 9 else draw(st.integers(1, 6))
    kinds = _FIELDS.get(TYPES.get(code), _FIELDS[ImuSample])
    scalars = sorted(n for n, (base, _) in kinds.items() if base is not np.ndarray) + ["colour"]
    arrays = sorted(n for n, (base, _) in kinds.items() if base is np.ndarray) + ["lat", "colour"]
    fields = draw(JSON) if draw(st.integers(0, 7)) == 7 else draw(st.dictionaries(st.sampled_from(scalars), SCALAR,
                                                                                    max_size=6))
    shape = st.sampled_from(SHAPES) | st.lists(st.integers(-1, 6) | st.integers(), max_size=3)
    desc = st.tuples(st.sampled_from(arrays), st.sampled_from(DTYPES[:2] + DTYPES), shape).map(list)
    descs = draw(JSON) if draw(st.integers(0, 7)) == 7 else draw(st.lists(desc | desc | desc | JSON, max_size=4))
    header = json.dumps({"fields": fields, "arrays": descs}).encode()
    need = 0
    for d in descs if isinstance(descs, list) else []:
        if isinstance(d, list) and len(d) == 3 and d[1] in DTYPES[:10] and isinstance(d[2], list) \
                and all(isinstance(s, int) and 0 <= s < 64 for s in d[2]):
            need += math.prod(d[2]) * int(d[1][1])
    body = draw(st.binary(min_size=need, max_size=need)) if need <= 4096 and draw(st.integers(0, 3)) < 3 \
        else draw(st.binary(max_size=200))
    hlen = draw(st.integers(0, 65535)) if draw(st.integers(0, 9)) == 9 else len(header)
    t = draw(st.just(1.5) | st.floats())
    seq = draw(st.integers(0, 2**64 - 1))
    return PREFIX.pack(b"GLC2" if draw(st.integers(0, 19)) == 19 else b"GLC1", code, 0, hlen, seq, t) \
        + header + body


REAL = [
    encode(LidarScan(t=5.0, points=np.arange(12.0).reshape(4, 3), intensity=np.ones(4), frame_id="lidar"), 1),
    encode(ImuSample(t=5.01, accel=np.array([0, 0, 9.8]), gyro=np.zeros(3)), 2),
    encode(GnssFix(t=5.1, lat=48.1, lon=11.5, alt=500.0, status=GnssStatus.SINGLE, covariance_enu=np.eye(3),
                   num_satellites=8, hdop=0.9), 3),
    encode(WheelOdometry(t=5.2, pose=np.eye(4), twist=np.zeros(6)), 4),
]


@st.composite
def mutated(draw) -> bytes:
    """A real frame of each kind, cut, with bytes flipped, inserted or its header rewritten."""
    buf = bytearray(draw(st.sampled_from(REAL)))
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["flip", "cut", "insert", "hlen"]))
        if op == "flip" and buf:
            buf[draw(st.integers(0, len(buf) - 1))] = draw(st.integers(0, 255))
        elif op == "cut":
            buf = buf[: draw(st.integers(0, len(buf)))]
        elif op == "insert":
            i = draw(st.integers(0, len(buf)))
            buf[i:i] = draw(st.binary(min_size=1, max_size=8))
        elif len(buf) >= 8:
            buf[6:8] = struct.pack("<H", draw(st.integers(0, 65535)))
    return bytes(buf)


@FUZZ
@given(frame())
def test_frame_decoder_built_frames_accepted_or_rejected_with_a_reason(buf):
    _outcome(buf)


@FUZZ
@given(st.one_of(mutated(), mutated(), st.binary(max_size=64)))
def test_frame_decoder_damaged_frames_accepted_or_rejected_with_a_reason(buf):
    _outcome(buf)


def test_frame_decoder_real_frames_still_decode():
    """The fuzz's starting points are good frames: each decodes (so a mutation, not the seed, is what fails)."""
    assert [_outcome(b) for b in REAL] == ["accepted"] * 4


def _with_header(header: bytes, body: bytes = b"", code: int = 2) -> bytes:
    return PREFIX.pack(b"GLC1", code, 0, len(header), 7, 1.0) + header + body


# Three inputs the fuzzing found escaping decode() (OverflowError, TypeError, RecursionError), one each: each is
# now a FrameError, so a journal replay (which catches only FrameError) cannot be stopped by one.
def test_frame_float_field_given_a_huge_integer_is_a_bad_field():
    buf = _with_header(b'{"fields": {"lat": 1' + b"0" * 400 + b', "lon": 1.0}}', code=3)
    with pytest.raises(FrameError) as exc:
        decode(buf)
    assert exc.value.reason == "bad_field" and exc.value.field == "lat"


def test_frame_zero_dim_per_point_array_is_a_bad_shape():
    header = json.dumps({"fields": {}, "arrays": [["points", "f8", [1, 3]], ["intensity", "f8", []]]}).encode()
    with pytest.raises(FrameError) as exc:
        decode(_with_header(header, np.zeros(4).tobytes(), code=1))
    assert exc.value.reason == "bad_shape"


def test_frame_deeply_nested_header_is_a_bad_header():
    with pytest.raises(FrameError) as exc:
        decode(_with_header(b"[" * 30000 + b"]" * 30000))
    assert exc.value.reason == "bad_header"
