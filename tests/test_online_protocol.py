"""Wire frames round-trip every message type; every malformed frame is a FrameError with a reason; the journal heals a torn tail."""

import json
import struct

import numpy as np
import pytest

from graphloc.online.journal import ACCEPTED, REJECTED, Journal
from graphloc.online.metrics import (
    LATENCY_BUCKETS,
    LatencyStats,
    histogram_quantile,
    parse_histogram,
    render_prometheus,
)
from graphloc.online.protocol import PREFIX, FrameError, decode, encode
from graphloc.types import GnssFix, GnssStatus, ImuSample, LidarScan, LocalPositionFix, WheelOdometry


def test_round_trip_every_kind():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(500, 3))
    msgs = [
        LidarScan(t=10.0, points=pts, point_times=10.0 + np.linspace(0, 0.1, 500), intensity=rng.uniform(0, 255, 500).astype(np.float32),
                  ring=np.arange(500, dtype=np.uint16) % 16, frame_id="lidar", origin="x#1"),
        ImuSample(t=10.01, accel=np.array([0.1, 0.2, 9.8]), gyro=np.array([0.0, 0.01, -0.02]), orientation_xyzw=np.array([0, 0, 0, 1.0])),
        GnssFix(t=10.2, lat=48.1, lon=11.5, alt=520.0, status=GnssStatus.RTK_FIXED,
                covariance_enu=np.diag([1.0, 2.0, 3.0]), num_satellites=9),
        WheelOdometry(t=10.3, twist=np.array([1.0, 0, 0, 0, 0, 0.1]), pose=np.eye(4)),
        LocalPositionFix(t=10.4, position=np.array([1.0, 2.0, 3.0]), covariance=np.eye(3)),
    ]
    for seq, m in enumerate(msgs, 1):
        fr = decode(encode(m, seq))
        assert fr.seq == seq and fr.t == m.t and type(fr.msg) is type(m)
        for name in ("points", "point_times", "ring", "accel", "gyro", "covariance_enu", "twist", "pose", "position"):
            if hasattr(m, name) and getattr(m, name) is not None:
                np.testing.assert_array_equal(getattr(fr.msg, name), getattr(m, name))
    g = decode(encode(msgs[2], 3)).msg
    assert g.status is GnssStatus.RTK_FIXED and g.num_satellites == 9 and g.lat == 48.1
    assert decode(encode(msgs[0], 1)).msg.intensity.dtype == np.float32


def _frame(m=None, seq=1):
    return encode(m or ImuSample(t=1.0, accel=np.zeros(3), gyro=np.zeros(3)), seq)


def _with_header(header: dict, arrays: bytes = b"", code: int = 2) -> bytes:
    h = json.dumps(header).encode()
    return PREFIX.pack(b"GLC1", code, 0, len(h), 7, 1.0) + h + arrays


@pytest.mark.parametrize("buf,reason", [
    (b"GLC1", "truncated_frame"),
    (b"XXXX" + _frame()[4:], "bad_magic"),
    (_frame()[:4] + b"\x09" + _frame()[5:], "unknown_type"),
    (_frame()[:-8], "truncated_frame"),
    (_frame() + b"\x00", "trailing_bytes"),
    (_with_header({"fields": {"colour": 1}, "arrays": []}), "unknown_field"),
    (_with_header({"fields": {}, "arrays": [["accel", "f8", [2]]]}, b"\x00" * 16), "bad_shape"),
    (_with_header({"fields": {}, "arrays": [["accel", "c16", [3]]]}, b"\x00" * 48), "bad_array"),
    (b"GLC1\x02\x00\x05\x00" + struct.pack("<Qd", 3, 1.0) + b"{nope", "bad_header"),
    (PREFIX.pack(b"GLC1", 2, 0, 2, 4, float("nan")) + b"{}", "time_not_finite"),
    (_with_header({"fields": {"status": 42, "lat": 1.0, "lon": 2.0}, "arrays": []}, code=3), "bad_field"),
])
def test_malformed_frames_name_their_reason(buf, reason):
    with pytest.raises(FrameError) as e:
        decode(buf)
    assert e.value.reason == reason


def test_point_limit_and_per_point_lengths():
    scan = LidarScan(t=1.0, points=np.zeros((100, 3)))
    with pytest.raises(FrameError, match="too_many_points"):
        decode(encode(scan, 1), max_points=99)
    bad = LidarScan(t=1.0, points=np.zeros((100, 3)), point_times=np.zeros(99))
    with pytest.raises(FrameError, match="bad_shape"):
        decode(encode(bad, 1))


def test_journal_resumes_and_cuts_a_torn_tail(tmp_path):
    j = Journal(tmp_path, fsync="every")
    for s in range(1, 6):
        j.append(s, ACCEPTED, _frame(seq=s))
    j.append(6, REJECTED, b"time_backwards: imu")
    with pytest.raises(ValueError):
        j.append(6, ACCEPTED, b"again")
    j.close()
    with open(tmp_path / "journal.bin", "ab") as f:  # a crash in the middle of a record
        f.write(b"\x10\x00\x00\x00\x07\x00")
    j2 = Journal(tmp_path)
    assert j2.last_seq == 6 and j2.records == 6 and j2.truncated_bytes == 6
    recs = list(j2.replay())
    assert [r[0] for r in recs] == [1, 2, 3, 4, 5, 6] and recs[-1][1] == REJECTED
    assert decode(recs[2][2]).seq == 3
    j2.append(7, ACCEPTED, _frame(seq=7))
    assert [r[0] for r in Journal(tmp_path).replay()][-1] == 7


def test_journal_hands_its_fsync_out_once_per_batch(tmp_path):
    """The server fsyncs off its event loop: take_sync gives the descriptor only when records are new
    (fsync "batch"), and everything appended before it is already in the OS (a kill -9 loses nothing)."""
    import os

    j = Journal(tmp_path, fsync="batch")
    assert j.take_sync() is None  # nothing written yet
    j.append(1, ACCEPTED, _frame(seq=1))
    fd = j.take_sync()
    assert isinstance(fd, int) and fd >= 0
    os.fsync(fd)
    assert j.take_sync() is None  # nothing new since
    j.append(2, ACCEPTED, _frame(seq=2))
    assert [r[0] for r in Journal(tmp_path).replay()] == [1, 2]  # another reader sees both before any sync
    assert j.take_sync() == fd
    j.close()
    assert j.take_sync() is None
    none = Journal(tmp_path / "n", fsync="none")
    none.append(1, ACCEPTED, _frame(seq=1))
    assert none.take_sync() is None


def test_prometheus_text_has_quantiles_and_counters():
    lat = LatencyStats(window=100)
    for v in range(1, 101):
        lat.add("imu", v / 1000.0)
    txt = render_prometheus(lat, {"graphloc_queue_depth": ("q", [({"queue": "estimator"}, 3.0)])},
                            {"graphloc_rejections_total": ("r", [({"source": "server", "reason": "seq_gap"}, 2.0)])})
    assert 'graphloc_pose_latency_seconds{kind="imu",quantile="0.5"} 0.0505' in txt
    assert 'graphloc_pose_latency_seconds{kind="imu",quantile="0.99"} 0.09901' in txt
    assert 'graphloc_pose_latency_seconds_count{kind="imu"} 100' in txt
    assert 'graphloc_queue_depth{queue="estimator"} 3' in txt and "# TYPE graphloc_rejections_total counter" in txt
    assert "graphloc_stage_latency_seconds" not in txt  # no stage samples yet: no empty summary
    st = LatencyStats(window=100)
    for v in range(1, 101):
        st.add("lidar:queue_wait", v / 1000.0)
        st.add("lidar:estimator", 2 * v / 1000.0)
    txt = render_prometheus(lat, {}, {}, st)
    assert 'graphloc_stage_latency_seconds{kind="lidar",stage="queue_wait",quantile="0.5"} 0.0505' in txt
    assert 'graphloc_stage_latency_seconds{kind="lidar",stage="estimator",quantile="0.99"} 0.19802' in txt


def test_latency_histogram_gives_the_quantile_of_an_interval():
    """Two scrapes' difference is the interval's own distribution, whatever the sliding window holds."""
    lat = LatencyStats(window=100)
    rng = np.random.default_rng(3)
    first = rng.uniform(0.001, 0.010, 5000)  # an early interval: 1..10 ms
    for v in first:
        lat.add("imu", float(v))
    a = parse_histogram(render_prometheus(lat, {}, {}))
    later = rng.uniform(0.020, 0.040, 3000)  # a later one: 20..40 ms
    for v in later:
        lat.add("imu", float(v))
    lat.add("lidar", 0.5)
    b = parse_histogram(render_prometheus(lat, {}, {}))
    assert len(b["imu"]) == len(LATENCY_BUCKETS) + 1 and b["imu"].sum() == 8000 and b["all"].sum() == 8001
    p99 = histogram_quantile(0.99, LATENCY_BUCKETS, b["imu"] - a["imu"])
    assert abs(p99 - np.quantile(later, 0.99)) < 0.02 * p99  # within a bucket (5 %), here much closer
    assert abs(histogram_quantile(0.5, LATENCY_BUCKETS, a["imu"]) - np.median(first)) < 0.03 * np.median(first)
    # the sliding window (100 samples) only knows the newest values; the histogram keeps counting
    assert lat.quantiles("imu")[0.5] > 0.02
    assert np.isnan(histogram_quantile(0.99, LATENCY_BUCKETS, np.zeros(len(LATENCY_BUCKETS) + 1)))
    # a value past the last bound lands in +Inf and answers the highest finite bound, as Prometheus does
    assert histogram_quantile(0.99, LATENCY_BUCKETS, [0] * len(LATENCY_BUCKETS) + [5]) == LATENCY_BUCKETS[-1]


def test_gc_pauses_are_counted_by_generation():
    import gc

    from graphloc.online.gcstats import GcPauses

    g = GcPauses()
    try:
        junk = [[i] for i in range(20000)]  # something for a full collection to walk
        before = g.snapshot()["count"][2]
        gc.collect(2)
        snap = g.snapshot()
        assert snap["count"][2] == before + 1
        assert snap["total_s"][2] > 0 and snap["longest_s"][2] <= snap["total_s"][2]
        del junk
    finally:
        g.close()
    n = g.snapshot()["count"][2]
    gc.collect(2)
    assert g.snapshot()["count"][2] == n  # closed: no longer listening
