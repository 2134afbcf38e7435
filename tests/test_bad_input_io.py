"""Bad inputs give a clear error or a counted rejection with its reason, never a crash or a silent loss.

Every input is built here, small, in tmp_path: a ROS 1 bag written with rosbags' own writer and then
overwritten mid-file, hand-written OSM XML (and a PBF written with pyosmium) with duplicate ids or
absurd height tags, NMEA lines with a negative DOP, and OSM files whose name lies about their content.
The expected figures are worked out from what was written, not read back from the reader under test.
"""

from __future__ import annotations

import bz2
import gzip
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from graphloc.core.rejections import LogReadError
from graphloc.io.nmea import NmeaLog, nmea_checksum
from graphloc.io.rosbag import RosbagSource
from priors import IngestParams, ingest_file
from priors.heights import MAX_HEIGHT_M, MAX_LEVELS
from priors.osm_read import read_osm_file

runner = CliRunner()

# ---------------------------------------------------------------- 1. a ROS 1 bag with 4 KB overwritten

T0_NS = 1_700_000_000_000_000_000
IMU_DT_NS = 10_000_000  # 100 Hz
N_IMU = 2000
FIX_EVERY = 10  # a NavSatFix with every 10th IMU sample: 10 Hz


def _write_bag(path: Path, chunk_threshold: int = 64 * 1024) -> None:
    """2000 IMU samples and 200 fixes over 20 s, receive time = header stamp, in ~11 uncompressed chunks."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    T = ts.types
    Imu, Fix, Status = T["sensor_msgs/msg/Imu"], T["sensor_msgs/msg/NavSatFix"], T["sensor_msgs/msg/NavSatStatus"]
    Header, Time = T["std_msgs/msg/Header"], T["builtin_interfaces/msg/Time"]
    Q, V = T["geometry_msgs/msg/Quaternion"], T["geometry_msgs/msg/Vector3"]
    w = Writer(path)
    w.chunk_threshold = chunk_threshold
    w.open()
    c_imu = w.add_connection("/imu", Imu.__msgtype__, typestore=ts)
    c_fix = w.add_connection("/fix", Fix.__msgtype__, typestore=ts)
    for i in range(N_IMU):
        ns = T0_NS + i * IMU_DT_NS
        hdr = Header(seq=i, stamp=Time(sec=ns // 10**9, nanosec=ns % 10**9), frame_id="imu")
        imu = Imu(header=hdr, orientation=Q(x=0.0, y=0.0, z=0.0, w=1.0), orientation_covariance=np.full(9, -1.0),
                  angular_velocity=V(x=0.0, y=0.0, z=0.01), angular_velocity_covariance=np.zeros(9),
                  linear_acceleration=V(x=0.0, y=0.0, z=9.81), linear_acceleration_covariance=np.zeros(9))
        w.write(c_imu, ns, ts.serialize_ros1(imu, Imu.__msgtype__))
        if i % FIX_EVERY == 0:
            fix = Fix(header=Header(seq=i, stamp=hdr.stamp, frame_id="gps"), status=Status(status=0, service=1),
                      latitude=48.0 + 1e-6 * i, longitude=11.0, altitude=500.0,
                      position_covariance=np.diag([1.0, 1.0, 4.0]).ravel(), position_covariance_type=2)
            w.write(c_fix, ns, ts.serialize_ros1(fix, Fix.__msgtype__))
    w.close()


def _chunks(path: Path) -> list[tuple[int, int, int, int, int, int, int]]:
    """(chunk pos, data start, data end, first receive ns, last receive ns, IMU messages, fixes) of each chunk,
    from rosbags' plain reader on the undamaged file: where the damage lands and what it must cost."""
    from rosbags.rosbag1 import Reader

    with Reader(path) as r:
        topic = {c.id: c.topic for c in r.connections}
        out = []
        for ci in r.chunk_infos:
            n = {topic[cid]: k for cid, k in ci.connection_counts.items()}
            ch = r.chunks[ci.pos]
            out.append((ci.pos, ch.datapos, ch.datapos + ch.datasize, ci.start_time, ci.end_time - 1,
                        n.get("/imu", 0), n.get("/fix", 0)))
        return out


def _written_after(last_ns: int) -> int:
    """Messages (IMU and fixes) this test wrote with a receive time later than ``last_ns``."""
    i = np.arange(N_IMU)
    later = T0_NS + i * IMU_DT_NS > last_ns
    return int(later.sum() + (later & (i % FIX_EVERY == 0)).sum())


@pytest.fixture(scope="module")
def bag(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("bag") / "drive.bag"
    _write_bag(p)
    return p


def _overwrite(src: Path, dst: Path, start: int, data: bytes) -> None:
    raw = bytearray(src.read_bytes())
    raw[start : start + len(data)] = data
    dst.write_bytes(bytes(raw))
    assert dst.stat().st_size == src.stat().st_size  # size kept


def test_bag_4kb_overwritten_mid_file_skips_the_chunk_and_reads_on(bag, tmp_path):
    chunks = _chunks(bag)
    assert len(chunks) >= 8
    mid = bag.stat().st_size // 2 - 2048
    hit = [c for c in chunks if c[1] <= mid and mid + 4096 <= c[2]]
    assert len(hit) == 1, "the 4 KB must fall inside one chunk's data for the figures below"
    pos, _d0, _d1, first_ns, last_ns, lost_imu, lost_fix = hit[0]
    assert lost_imu > 100 and lost_fix > 10

    bad = tmp_path / "damaged.bag"
    _overwrite(bag, bad, mid, np.random.default_rng(7).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    src = RosbagSource(bad)
    msgs = src.read_all()

    # everything outside the damaged chunk is read, before and after it
    assert dict(src.counts) == {"imu": N_IMU - lost_imu, "gnss": N_IMU // FIX_EVERY - lost_fix}
    after = [m for m in msgs if m.t > last_ns / 1e9 + 0.005]  # half a sample period past the chunk
    assert len(after) == _written_after(last_ns) > 500
    # the loss: one counted reason with the chunk, its time range and its messages per topic
    assert src.rejections.total() == lost_imu + lost_fix == src.rejections["damaged_chunk"]
    (example,) = src.rejections.examples["damaged_chunk"]
    assert example.startswith(f"damaged.bag: chunk at byte {pos}, receive time {first_ns / 1e9:.3f}..{last_ns / 1e9:.3f} s")
    assert f"{lost_imu + lost_fix} messages lost (/fix {lost_fix}, /imu {lost_imu})" in example
    assert src.lost_time_ranges == [(first_ns / 1e9, last_ns / 1e9)]
    assert src.read_report() == {"skipped_chunks": 1, "lost_messages": {"/imu": lost_imu, "/fix": lost_fix},
                                 "lost_time_ranges": [[first_ns / 1e9, last_ns / 1e9]], "read_error": 0}


def test_bag_chunk_header_overwritten_is_lost_at_open_and_reported(bag, tmp_path):
    """4 KB over a chunk's own header (its compression and size): rosbags' open() failed on the whole bag."""
    chunks = _chunks(bag)
    pos, _d0, _d1, first_ns, last_ns, lost_imu, lost_fix = chunks[3]
    bad = tmp_path / "header.bag"
    _overwrite(bag, bad, pos, b"\xff" * 4096)
    src = RosbagSource(bad)
    src.read_all()
    assert dict(src.counts) == {"imu": N_IMU - lost_imu, "gnss": N_IMU // FIX_EVERY - lost_fix}
    assert src.rejections.total() == src.rejections["damaged_chunk"] == lost_imu + lost_fix
    assert "chunk header unreadable" in src.rejections.examples["damaged_chunk"][0]
    assert src.lost_time_ranges == [(first_ns / 1e9, last_ns / 1e9)]


def test_bag_index_records_overwritten_are_rebuilt_nothing_lost(bag, tmp_path):
    """The per-chunk index (between a chunk's data and the next chunk) overwritten: rebuilt from the records."""
    chunks = _chunks(bag)
    d1 = chunks[4][2]
    next_pos = chunks[5][0]
    bad = tmp_path / "index.bag"
    _overwrite(bag, bad, d1, b"\xff" * (next_pos - d1))
    src = RosbagSource(bad)
    msgs = src.read_all()
    assert dict(src.counts) == {"imu": N_IMU, "gnss": N_IMU // FIX_EVERY}
    assert src.rejections.total() == 0 and src.read_report()["skipped_chunks"] == 0
    assert np.all(np.diff([m.t for m in msgs]) >= 0)


def test_bag_damage_reaches_graphloc_info(bag, tmp_path):
    """`graphloc info` lists the damaged_chunk count beside the message counts (exit 0: the run goes on)."""
    from graphloc.cli import app

    chunks = _chunks(bag)
    pos, lost = chunks[2][0], chunks[2][5] + chunks[2][6]
    bad = tmp_path / "info.bag"
    _overwrite(bag, bad, pos, b"\x00" * 4096)
    res = runner.invoke(app, ["info", str(bad)])
    assert res.exit_code == 0, res.output
    line = next(ln for ln in res.output.splitlines() if "rejected: damaged_chunk" in ln)  # the table row
    assert line.split()[-2] == str(lost)


# ---------------------------------------------------------------- 2. duplicate OSM ids


def _square(nid: int, lat: float, lon: float, d: float = 0.0001) -> list[tuple[int, float, float]]:
    """Four nodes of a ~7 x 11 m square at 48 N."""
    return [(nid, lat, lon), (nid + 1, lat, lon + d), (nid + 2, lat + d, lon + d), (nid + 3, lat + d, lon)]


def _osm_xml(nodes, ways=(), relations=()) -> str:
    out = ["<?xml version='1.0' encoding='UTF-8'?>", '<osm version="0.6" generator="test">']
    out += [f'<node id="{i}" version="1" lat="{la}" lon="{lo}"/>' for i, la, lo in nodes]
    for wid, refs, tags in ways:
        out.append(f'<way id="{wid}" version="1">' + "".join(f'<nd ref="{r}"/>' for r in refs)
                   + "".join(f'<tag k="{k}" v="{v}"/>' for k, v in tags.items()) + "</way>")
    for rid, members, tags in relations:
        out.append(f'<relation id="{rid}" version="1">'
                   + "".join(f'<member type="way" ref="{r}" role="{role}"/>' for r, role in members)
                   + "".join(f'<tag k="{k}" v="{v}"/>' for k, v in tags.items()) + "</relation>")
    return "\n".join(out + ["</osm>", ""])


B = {"building": "yes"}
TWO = _square(1, 48.0, 11.0) + _square(11, 48.001, 11.001)
TWO_WAYS = [(100, [1, 2, 3, 4, 1], B), (200, [11, 12, 13, 14, 11], B)]


def _ingest(tmp_path: Path, text: str, name: str = "area.osm"):
    p = tmp_path / name
    p.write_text(text)
    return ingest_file(p)


def _accounted(data) -> int:
    return len(data) + sum(v["count"] for v in data.rejections.values())


def test_conflicting_duplicate_node_drops_the_building_that_uses_it(tmp_path):
    """Node 3 again, 1.3 km away: osmnx kept the second (a 744 x 1112 m sliver); now way 100 is rejected."""
    data = _ingest(tmp_path, _osm_xml(TWO + [(3, 48.01, 11.01)], TWO_WAYS))
    assert data.osm_id.tolist() == [200]
    assert data.rejections == {"conflicting duplicate: a node id defined twice differently":
                               {"count": 1, "examples": ["way 100: node 3"]}}
    assert data.notes["duplicate node id: conflicting locations"] == {
        "count": 1, "examples": ["node 3 at (48.0001000, 11.0001000) and (48.0100000, 11.0100000)"]}
    x0, y0, x1, y1 = np.asarray(__import__("shapely").bounds(data.polygons[0]))
    assert x1 - x0 < 10 and y1 - y0 < 15  # the kept building is its own 7 x 11 m
    assert _accounted(data) == sum(data.provenance["candidates"].values()) == 2


def test_identical_duplicate_node_is_counted_and_tolerated(tmp_path):
    data = _ingest(tmp_path, _osm_xml(TWO + [(3, 48.0001, 11.0001)], TWO_WAYS))
    assert sorted(data.osm_id.tolist()) == [100, 200] and data.rejections == {}
    assert data.notes["duplicate node id: identical copies (tolerated)"] == {"count": 1, "examples": ["node 3"]}


def test_conflicting_duplicate_way_rejects_both_copies(tmp_path):
    """Way 100 twice with different nodes: osmnx silently kept one building; both copies are now counted."""
    ways = [(100, [1, 2, 3, 4, 1], B), (100, [11, 12, 13, 14, 11], B), (300, [21, 22, 23, 24, 21], B)]
    data = _ingest(tmp_path, _osm_xml(TWO + _square(21, 48.002, 11.002), ways))
    assert data.osm_id.tolist() == [300]
    assert data.rejections == {"conflicting duplicate: way id defined twice differently":
                               {"count": 2, "examples": ["way 100 (2 copies)"]}}
    assert data.notes["duplicate way id: conflicting definitions"]["count"] == 1
    assert _accounted(data) == data.provenance["candidates"]["way"] == 3


def test_identical_duplicate_way_is_one_building(tmp_path):
    ways = TWO_WAYS + [(100, [1, 2, 3, 4, 1], B)]
    data = _ingest(tmp_path, _osm_xml(TWO, ways))
    assert sorted(data.osm_id.tolist()) == [100, 200]
    assert data.rejections == {"merged: identical duplicate of a building": {"count": 1, "examples": ["way 100"]}}
    assert _accounted(data) == 3


def test_conflicting_member_way_drops_the_multipolygon(tmp_path):
    """An untagged outer way defined twice differently: the relation built from it is rejected, by name."""
    ways = [(500, [1, 2, 3, 4, 1], {}), (500, [11, 12, 13, 14, 11], {}), (200, [11, 12, 13, 14, 11], B)]
    rels = [(9, [(500, "outer")], {"type": "multipolygon", "building": "yes"})]
    data = _ingest(tmp_path, _osm_xml(TWO, ways, rels))
    assert data.osm_id.tolist() == [200]
    assert data.rejections == {"conflicting duplicate: a member defined twice differently":
                               {"count": 1, "examples": ["relation 9: way 500"]}}
    assert _accounted(data) == 2


def test_conflicting_duplicate_node_in_a_pbf(tmp_path):
    """The same rule through the PBF reader (pyosmium's area assembler)."""
    import osmium

    p = tmp_path / "dup.osm.pbf"
    w = osmium.SimpleWriter(str(p))
    for i, la, lo in TWO + [(13, 48.02, 11.02)]:
        w.add_node(osmium.osm.mutable.Node(id=i, location=osmium.osm.Location(lo, la)))
    for wid, refs, tags in TWO_WAYS:
        w.add_way(osmium.osm.mutable.Way(id=wid, nodes=refs, tags=tags))
    w.close()
    ext = read_osm_file(p)
    assert ext.osm_id.tolist() == [100]
    assert ext.rejections.to_dict() == {"conflicting duplicate: a node id defined twice differently":
                                        {"count": 1, "examples": ["way 200: node 13"]}}


# ---------------------------------------------------------------- 3. plausibility: heights and DOPs


def test_absurd_height_tags_fall_back_with_a_counted_reason(tmp_path):
    sq = _square(1, 48.0, 11.0) + _square(11, 48.001, 11.001) + _square(21, 48.002, 11.002) + _square(31, 48.003, 11.003)
    ways = [(100, [1, 2, 3, 4, 1], {"building": "yes", "building:levels": "1e9"}),
            (200, [11, 12, 13, 14, 11], {"building": "yes", "height": "5000"}),
            (300, [21, 22, 23, 24, 21], {"building": "yes", "height": "5000", "building:levels": "4"}),
            (400, [31, 32, 33, 34, 31], {"building": "yes", "building:levels": "inf"})]
    data = _ingest(tmp_path, _osm_xml(sq, ways))
    h = dict(zip(data.osm_id.tolist(), zip(data.height.tolist(), data.height_source.tolist())))
    d, lv = IngestParams().default_height, IngestParams().level_height
    assert h == {100: (d, "default"), 200: (d, "default"), 300: (4 * lv, "building:levels"), 400: (d, "default")}
    assert float(data.height.max()) <= MAX_HEIGHT_M
    assert (MAX_HEIGHT_M, MAX_LEVELS) == (1000.0, 200.0)  # above the Burj Khalifa's 828 m and 163 floors
    assert data.notes["implausible building:levels tag > 200 (ignored)"] == {
        "count": 1, "examples": ["way 100: building:levels='1e9'"]}
    assert data.notes["implausible height tag > 1000 m (ignored)"]["count"] == 2
    assert data.notes["unparseable building:levels tag (ignored)"]["examples"] == ["way 400: building:levels='inf'"]
    assert data.rejections == {}  # the buildings stay; only the tags are refused


def _nmea(body: str) -> str:
    return f"${body}*{nmea_checksum(body):02X}"


def test_nmea_negative_or_nan_dop_is_a_counted_bad_field(tmp_path):
    lines = [
        _nmea("GPRMC,120000.00,A,4807.038,N,01131.000,E,0.0,0.0,010124,,"),
        _nmea("GPGGA,120000.00,4807.038,N,01131.000,E,1,08,-1,545.4,M,46.9,M,,"),      # HDOP -1: rejected
        _nmea("GPGGA,120001.00,4807.038,N,01131.000,E,1,08,nan,545.4,M,46.9,M,,"),     # HDOP NaN: rejected
        _nmea("GPGGA,120002.00,4807.038,N,01131.000,E,1,-3,0.9,545.4,M,46.9,M,,"),     # -3 satellites: rejected
        _nmea("GPGSA,A,3,04,05,09,12,,,,,,,,,2.5,1.3,-2.1"),                              # VDOP -2.1: GSA rejected
        _nmea("GPGGA,120003.00,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,"),     # accepted
    ]
    p = tmp_path / "dop.nmea"
    p.write_text("\n".join(lines) + "\n")
    src = NmeaLog(p)
    fixes = src.read_all()
    assert len(fixes) == 1 and fixes[0].hdop == 0.9 and fixes[0].vdop is None  # the bad GSA did not attach
    assert src.rejections.counts == {"bad_field": 4}
    assert src.rejections.examples["bad_field"] == [
        "dop.nmea:2 GGA.hdop='-1'", "dop.nmea:3 GGA.hdop='nan'", "dop.nmea:4 GGA.num_satellites='-3'",
        "dop.nmea:5 GSA.vdop='-2.1'"]
    assert np.allclose(np.diag(fixes[0].covariance_enu)[:2], (0.9 * 3.0) ** 2 / 2)


# ---------------------------------------------------------------- 4. an OSM file whose name lies


SMALL = _osm_xml(TWO, TWO_WAYS)


def _pbf_bytes(tmp_path: Path) -> bytes:
    import osmium

    p = tmp_path / "real.osm.pbf"
    w = osmium.SimpleWriter(str(p))
    for i, la, lo in TWO:
        w.add_node(osmium.osm.mutable.Node(id=i, location=osmium.osm.Location(lo, la)))
    for wid, refs, tags in TWO_WAYS:
        w.add_way(osmium.osm.mutable.Way(id=wid, nodes=refs, tags=tags))
    w.close()
    return p.read_bytes()


@pytest.mark.parametrize("content,name,what,rename", [
    ("pbf", "area.osm", "an OSM PBF file", "area.osm.pbf"),
    ("bz2", "area.osm", "bzip2-compressed data", "area.osm.bz2"),
    ("gzip", "area.osm", "gzip-compressed data", "area.osm.gz"),
    ("xml", "area.osm.pbf", "plain OSM XML", "area.osm"),
    ("xml", "area.osm.bz2", "plain OSM XML", "area.osm"),
])
def test_osm_content_that_is_not_what_the_name_says(tmp_path, content, name, what, rename):
    """The CLI says what the file is and the name to give it (one line, exit 1); under that name it ingests."""
    from priors.cli import app

    raw = {"pbf": lambda: _pbf_bytes(tmp_path), "bz2": lambda: bz2.compress(SMALL.encode()),
           "gzip": lambda: gzip.compress(SMALL.encode()), "xml": lambda: SMALL.encode()}[content]()
    src = tmp_path / name
    src.write_bytes(raw)
    res = runner.invoke(app, ["ingest", str(src), "-o", str(tmp_path / "x.prior")])
    assert res.exit_code == 1
    (line,) = [ln for ln in res.output.splitlines() if ln.strip()]
    assert line.startswith(f"error: {src}") and f"the content is {what}; rename it to {rename}" in line
    assert "malformed" not in line and not (tmp_path / "x.prior").exists()
    with pytest.raises(LogReadError, match=f"rename it to {rename}"):
        read_osm_file(src)
    renamed = tmp_path / rename
    src.rename(renamed)
    res = runner.invoke(app, ["ingest", str(renamed), "-o", str(tmp_path / "x.prior")])
    assert res.exit_code == 0 and "2 footprints" in res.output, res.output
