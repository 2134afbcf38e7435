"""Faults found by probing the real daemon, each fed its input and held to its outcome:

one daemon per state folder (a lock naming the holder's pid), relocalizations validated (422 naming
the field) and journaled (they survive a kill -9), array shapes whose size overflows int64, scalar
fields checked against the message dataclasses before the ack, poison journal records quarantined,
``replay`` saying what it waits for, ``serve --port 99999``.
"""

import asyncio
import json
import os
import subprocess
import sys
import time

import httpx
import numpy as np
import pytest
from conftest import REPO
from scipy.spatial.transform import Rotation
from test_online_server import BAG, CFG, TOKEN, Daemon, _free_port, _raw_exchange

from graphloc.io.source import open_source
from graphloc.online.journal import ACCEPTED, QUARANTINED, REJECTED, RELOCALIZED, Journal, StateLock, StateLocked
from graphloc.online.protocol import PREFIX, FrameError, RelocalizationError, check_relocalization, decode, encode
from graphloc.online.replay import replay_messages
from graphloc.online.server import DaemonSettings
from graphloc.types import GnssFix, ImuSample

CLI = [sys.executable, "-m", "graphloc.online.cli"]


@pytest.fixture(scope="module")
def husky():
    """The bundled Husky bag's messages (test_online_server's fixture, for this module)."""
    return open_source(BAG).read_all()


def _raw(code: int, seq: int, t: float, fields: dict, arrays: list | None = None, blob: bytes = b"") -> bytes:
    """A frame with a hand-written header (what a buggy or hostile client may send)."""
    h = json.dumps({"fields": fields, "arrays": arrays or []}).encode()
    return PREFIX.pack(b"GLC1", code, 0, len(h), seq, t) + h + blob


def _gnss_fields(fix: GnssFix, **over) -> dict:
    d = {"lat": fix.lat, "lon": fix.lon, "alt": fix.alt, "status": int(fix.status), "origin": fix.origin}
    d.update(over)
    return d


def _wait_recovered(d: Daemon, messages: int, timeout_s: float = 90.0) -> dict:
    """/health once the restarted estimator has replayed the journal (``messages`` of them) and reported."""
    deadline = time.monotonic() + timeout_s
    while True:
        h = d.get("/health").json()
        if h["status"] == "ok" and h["recovering_left"] == 0 and h["estimator"].get("messages") == messages:
            return h
        if time.monotonic() > deadline:
            raise AssertionError(f"not recovered: {h}")
        time.sleep(0.2)


def _rejections(d: Daemon) -> dict[str, int]:
    return d.get("/map").json()["rejected"]["server"]


# -- 3. array shapes whose element count overflows int64 ---------------------------------------


@pytest.mark.parametrize("shape", [[2**40, 2**40], [2**62, 4], [2**21, 2**21, 2**21]])
def test_overflowing_shape_is_bad_shape(shape):
    """np.prod([2**40, 2**40]) wraps to 0 in int64: the count read was 0, the reshape raised a bare ValueError."""
    buf = _raw(2, 1, 1.0, {}, [["accel", "f8", shape], ["gyro", "f8", [3]]], b"\x00" * 24)
    with pytest.raises(FrameError) as e:
        decode(buf)
    assert (e.value.reason, e.value.field) == ("bad_shape", "accel")


@pytest.mark.parametrize("shape,reason", [([3.0], "bad_array"), ([True, 3], "bad_array"), (["3"], "bad_array"),
                                          ([-1, 3], "bad_array"), ([1, 1, 1, 3], "bad_array"), (3, "bad_header")])
def test_shape_entries_must_be_non_negative_integers(shape, reason):
    buf = _raw(2, 1, 1.0, {}, [["accel", "f8", shape]], b"\x00" * 24)
    with pytest.raises(FrameError) as e:
        decode(buf)
    assert e.value.reason == reason


# -- 4. scalar fields: the dataclasses' types and the ranges of docs/online.md ------------------

_FIX = {"lat": 48.1, "lon": 11.5, "alt": 520.0, "status": 1}


@pytest.mark.parametrize("code,fields,field", [
    (3, {**_FIX, "lat": "abc"}, "lat"),
    (3, {**_FIX, "lat": 1e9}, "lat"),
    (3, {**_FIX, "lat": float("nan")}, "lat"),
    (3, {**_FIX, "lat": 90.5}, "lat"),
    (3, {**_FIX, "lon": -180.01}, "lon"),
    (3, {**_FIX, "lon": None}, "lon"),
    (3, {k: v for k, v in _FIX.items() if k != "lat"}, "lat"),  # missing: its default is NaN, no measurement
    (3, {**_FIX, "alt": float("inf")}, "alt"),
    (3, {**_FIX, "alt": "high"}, "alt"),
    (3, {**_FIX, "status": 1.0}, "status"),
    (3, {**_FIX, "status": True}, "status"),
    (3, {**_FIX, "num_satellites": "x"}, "num_satellites"),
    (3, {**_FIX, "num_satellites": 7.5}, "num_satellites"),
    (3, {**_FIX, "num_satellites": -1}, "num_satellites"),
    (3, {**_FIX, "hdop": True}, "hdop"),
    (3, {**_FIX, "hdop": -0.5}, "hdop"),
    (3, {**_FIX, "speed_mps": float("-inf")}, "speed_mps"),
    (3, {**_FIX, "course_rad": "north"}, "course_rad"),
    (3, {**_FIX, "covariance_enu": 5.0}, "covariance_enu"),  # an array field sent as a scalar
    (3, {**_FIX, "frame_id": 7}, "frame_id"),
    (3, {**_FIX, "origin": None}, "origin"),
    (1, {"max_range": float("nan")}, "max_range"),
    (1, {"max_range": "far"}, "max_range"),
    (4, {"child_frame_id": 1}, "child_frame_id"),
    (5, {"label": 3}, "label"),
    (5, {"confidence": 1.5}, "confidence"),
    (5, {"landmark_id": "a"}, "landmark_id"),
    (5, {"landmark_id": 2**70}, "landmark_id"),
])
def test_scalar_fields_are_checked_before_the_ack(code, fields, field):
    arrays, blob = [], b""
    if code == 1:
        arrays, blob = [["points", "f8", [1, 3]]], b"\x00" * 24
    with pytest.raises(FrameError) as e:
        decode(_raw(code, 1, 1.0, fields, arrays, blob))
    assert (e.value.reason, e.value.field) == ("bad_field", field)
    assert e.value.detail.startswith(f"{field}: ") or f".{field}: " in e.value.detail


def test_a_scalar_field_sent_as_an_array_is_bad_field():
    with pytest.raises(FrameError) as e:
        decode(_raw(3, 1, 1.0, {"lon": 11.5}, [["lat", "f8", [1]]], np.array([48.1]).tobytes()))
    assert (e.value.reason, e.value.field) == ("bad_field", "lat")


def test_valid_scalars_still_decode():
    """NaN altitude (NMEA GGA with an empty field: the GNSS frontend puts the fix at height 0), an infinite
    max_range (a driver that gives none), ints where floats are declared, nulls where a field is optional."""
    m = decode(_raw(3, 1, 1.0, {**_FIX, "alt": float("nan"), "lat": 48, "hdop": None, "num_satellites": 9})).msg
    assert np.isnan(m.alt) and m.lat == 48.0 and isinstance(m.lat, float) and m.hdop is None and m.num_satellites == 9
    s = decode(_raw(1, 1, 1.0, {"max_range": float("inf")}, [["points", "f8", [1, 3]]], b"\x00" * 24)).msg
    assert s.max_range == float("inf")
    lm = decode(_raw(5, 1, 1.0, {"label": "cone_blue", "confidence": 0.5, "landmark_id": 4},
                     [["position", "f8", [3]]], b"\x00" * 24)).msg
    assert (lm.label, lm.confidence, lm.landmark_id) == ("cone_blue", 0.5, 4)


# -- 2. relocalization: a rigid transform and positive sigmas -----------------------------------

_POSE = np.eye(4)
_POSE[:3, 3] = [1.0, 2.0, 3.0]
_SIG = [0.05, 0.05, 0.2, 2.0, 2.0, 2.0]


def _scaled():
    P = _POSE.copy()
    P[:3, :3] *= 2.0
    return P


def _reflected():
    P = _POSE.copy()
    P[2, 2] = -1.0
    return P


def _nan_pose():
    P = _POSE.copy()
    P[0, 3] = np.nan
    return P


def _off_row():
    P = _POSE.copy()
    P[3, 0] = 0.1
    return P


_BAD_RELOC = [
    (_scaled().ravel().tolist(), _SIG, "pose", "rotation_not_orthonormal"),
    (np.zeros(16).tolist(), _SIG, "pose", "bad_last_row"),
    (_off_row().ravel().tolist(), _SIG, "pose", "bad_last_row"),
    (_reflected().ravel().tolist(), _SIG, "pose", "rotation_not_proper"),
    (_POSE.ravel().tolist()[:12], _SIG, "pose", "wrong_length"),
    (["1"] * 16, _SIG, "pose", "not_a_number"),
    ("eye", _SIG, "pose", "not_a_list"),
    (_POSE.ravel().tolist(), [float("nan")] * 6, "sigmas", "not_finite"),
    (_POSE.ravel().tolist(), [0.1, 0.1, 0.1, float("inf"), 1.0, 1.0], "sigmas", "not_finite"),
    (_POSE.ravel().tolist(), [0.1, 0.1, 0.0, 1.0, 1.0, 1.0], "sigmas", "not_positive"),
    (_POSE.ravel().tolist(), [0.1, 0.1, -0.1, 1.0, 1.0, 1.0], "sigmas", "not_positive"),
    (_POSE.ravel().tolist(), [0.1] * 5, "sigmas", "wrong_length"),
    (_POSE.ravel().tolist(), [0.1, 0.1, 0.1, 1.0, 1.0, "1"], "sigmas", "not_a_number"),
]


@pytest.mark.parametrize("pose,sigmas,field,reason", _BAD_RELOC)
def test_relocalization_rules(pose, sigmas, field, reason):
    with pytest.raises(RelocalizationError) as e:
        check_relocalization(pose, sigmas)
    assert (e.value.field, e.value.reason) == (field, reason)


def test_relocalization_accepts_rigid_poses_and_the_estimator_applies_the_same_rule():
    from graphloc.online.estimator import OnlineEstimator

    R = Rotation.from_euler("zyx", [1.0, 0.2, -0.1]).as_matrix()
    P = np.eye(4)
    P[:3, :3], P[:3, 3] = R, [5.0, -3.0, 1.0]
    got, sig = check_relocalization(P.tolist(), _SIG)  # a nested 4x4 list too
    np.testing.assert_array_equal(got, P)
    assert sig.tolist() == _SIG and check_relocalization(P.ravel().tolist())[1] is None
    est = OnlineEstimator(sensors=["odom"])
    with pytest.raises(ValueError, match="rotation not orthonormal"):
        est.relocalize(_scaled())
    with pytest.raises(ValueError, match="sigmas must be finite"):
        est.relocalize(P, [float("nan")] * 6)
    est.relocalize(P, _SIG)
    assert est._reloc is not None


# -- journal control records, the state lock ----------------------------------------------------


def _imu_frame(seq: int, t: float | None = None) -> bytes:
    return encode(ImuSample(t=float(seq) if t is None else t, accel=np.zeros(3), gyro=np.zeros(3)), seq)


def test_journal_control_records_keep_the_message_sequence(tmp_path):
    j = Journal(tmp_path, fsync="every")
    j.append(1, ACCEPTED, _imu_frame(1))
    j.append_control(RELOCALIZED, 1, b'{"pose": [], "sigmas": null}')
    j.append(2, REJECTED, b"bad_field: lat")
    j.append_control(QUARANTINED, 1, b"estimator raised: TypeError")
    assert j.last_seq == 2 and j.records == 4
    with pytest.raises(ValueError, match="past the journal's last"):
        j.append_control(QUARANTINED, 3, b"x")
    with pytest.raises(ValueError, match="not a message record"):
        j.append(3, RELOCALIZED, b"x")
    with pytest.raises(ValueError, match="not a control record"):
        j.append_control(ACCEPTED, 1, b"x")
    j.close()
    with open(tmp_path / "journal.bin", "ab") as f:  # a torn relocalization record
        f.write(b"\x30\x00\x00\x00\x02\x00\x00")
    j2 = Journal(tmp_path)
    assert j2.last_seq == 2 and j2.records == 4 and j2.truncated_bytes == 7
    assert [(s, st) for s, st, _ in j2.replay()] == [(1, ACCEPTED), (2, REJECTED)]
    assert [(s, st) for s, st, _ in j2.replay_all()] == [(1, ACCEPTED), (1, RELOCALIZED), (2, REJECTED), (1, QUARANTINED)]
    assert [(s, st, p) for s, st, p in j2.control_records()] == [
        (1, RELOCALIZED, b'{"pose": [], "sigmas": null}'), (1, QUARANTINED, b"estimator raised: TypeError")]
    j2.append(3, ACCEPTED, _imu_frame(3))
    assert [s for s, _, _ in Journal(tmp_path).replay()] == [1, 2, 3]


def test_state_lock_is_exclusive_and_names_the_holder(tmp_path):
    a = StateLock(tmp_path / "s")
    assert (tmp_path / "s" / "daemon.lock").read_text() == f"{os.getpid()}\n"
    with pytest.raises(StateLocked) as e:
        StateLock(tmp_path / "s")  # flock: a second descriptor conflicts, in this process too
    assert e.value.pid == os.getpid() and f"(pid {os.getpid()}," in str(e.value)
    a.release()
    b = StateLock(tmp_path / "s")  # released: free again
    b.release()


def test_port_must_be_a_tcp_port():
    for port in (0, 65536, 99999, -1):
        with pytest.raises(ValueError, match=rf"port {port} is not a TCP port \(1\.\.65535\)"):
            DaemonSettings(port=port).check()
    DaemonSettings(port=65535).check()


# -- 4. a message the estimator raised on is quarantined (in-process Daemon, no estimator process) ---


class _ListQueue(list):
    def put(self, item):
        self.append(item)


def test_a_message_the_estimator_raised_on_is_quarantined_once(tmp_path):
    from graphloc.online.server import Daemon as ServerDaemon

    d = ServerDaemon(DaemonSettings(config=str(CFG), state_dir=str(tmp_path / "state"), sensors=["odom", "imu"]))
    try:
        for s in (1, 2, 3):
            d.journal.append(s, ACCEPTED, _imu_frame(s))
        # what worker.py reports when est.push raises: ("error", "seq N: <traceback>")
        tb = "seq 2: Traceback (most recent call last):\n  File \"x\", line 1\nTypeError: must be real number, not str\n"
        d._on_result(("error", tb))
        d._on_result(("error", tb))  # reported again (a second replay): still one record
        d._on_result(("error", "relocalize: pose: rotation not orthonormal"))  # not a message's
        ctrl = list(d.journal.control_records())
        assert ctrl == [(2, QUARANTINED, b"estimator raised: TypeError: must be real number, not str")]
        assert d.health()["quarantined"] == 1 and d.rejections.counts["quarantined"] == 2
        d._in_q = _ListQueue()
        d._replay_journal()
        assert [(op, seq) for op, seq, *_ in d._in_q] == [("msg", 1), ("msg", 3)]
        assert d.rejections.counts == {"quarantined": 1} and d.replay_left == 2 and d.accepted == {"imu": 2}
    finally:
        asyncio.run(d.stop())
    assert (tmp_path / "state" / "daemon.lock").read_text() == ""  # stopped: lock released


# -- daemons in subprocesses --------------------------------------------------------------------


def _one_line_error(stderr: str) -> str:
    lines = [x for x in stderr.splitlines() if x.strip()]
    assert len(lines) == 1 and "Traceback" not in stderr, stderr
    return lines[0]


def test_second_daemon_on_one_state_folder_refuses_to_start(tmp_path, husky):
    state = tmp_path / "state"
    first = Daemon(state, "--config", str(CFG), "--sensors", "odom,imu").start()
    try:
        asyncio.run(replay_messages(husky[:50], first.url, rate=0.0))
        assert (state / "daemon.lock").read_text() == f"{first.proc.pid}\n"
        t0 = time.monotonic()
        r = subprocess.run([*CLI, "serve", "--port", str(_free_port()), "--state", str(state), "--config", str(CFG),
                            "--sensors", "odom,imu"], cwd=REPO, capture_output=True, text=True, timeout=120)
        assert r.returncode == 2 and time.monotonic() - t0 < 60
        line = _one_line_error(r.stderr)
        assert line == (f"error: state folder {state} is in use by another graphloc daemon (pid {first.proc.pid}, "
                        f"lock {state / 'daemon.lock'}); stop it or give this one another --state")
        assert first.get("/health").json()["status"] == "ok"
        asyncio.run(replay_messages(husky[50:60], first.url, rate=0.0))  # the first one goes on, alone
    finally:
        first.stop()
    assert [s for s, _, _ in Journal(state).replay()] == list(range(1, 61))  # 1..60 once: nobody else appended
    assert (state / "daemon.lock").read_text() == ""


def test_serve_with_a_port_out_of_range_is_a_one_line_error(tmp_path):
    r = subprocess.run([*CLI, "serve", "--port", "99999", "--state", str(tmp_path / "s")], cwd=REPO,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert _one_line_error(r.stderr) == "error: port 99999 is not a TCP port (1..65535)"
    assert not (tmp_path / "s" / "journal.bin").exists()


def test_replay_without_a_daemon_says_what_it_waits_for_and_gives_up(tmp_path):
    port = _free_port()  # nobody listens there
    url = f"ws://127.0.0.1:{port}/ws"
    t0 = time.monotonic()
    r = subprocess.run([*CLI, "replay", str(REPO / "data" / "bags" / "husky_test1.bag"), "--port", str(port),
                        "--wait", "2"], cwd=REPO, capture_output=True, text=True, timeout=120)
    took = time.monotonic() - t0
    assert r.returncode == 2 and "Traceback" not in r.stderr
    lines = [x for x in r.stderr.splitlines() if x.strip()]
    assert len(lines) == 2, r.stderr
    assert lines[0].startswith(f"waiting up to 2 s for a graphloc daemon at {url} (")
    assert lines[0].endswith("); is `graphloc serve` running?")
    assert lines[1].startswith(f"error: gave up after 2 s: no graphloc daemon answered at {url} (")
    assert 2.0 <= took < 60
    r = subprocess.run([*CLI, "replay", str(REPO / "data" / "bags" / "husky_test1.bag"), "--port", "99999"], cwd=REPO,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and _one_line_error(r.stderr) == "error: port 99999 is not a TCP port (1..65535)"


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    d = Daemon(tmp_path_factory.mktemp("hard"), "--config", str(CFG), "--sensors", "odom,imu,gnss", token=TOKEN).start()
    yield d
    d.stop()


def test_bad_shape_and_bad_fields_are_rejected_and_the_connection_stays_open(daemon, husky):
    imu = next(m for m in husky if m.kind == "imu")
    fix = next(m for m in husky if m.kind == "gnss" and m.t > imu.t)
    frames = [
        _raw(2, 1, imu.t, {}, [["accel", "f8", [2**40, 2**40]], ["gyro", "f8", [3]]], b"\x00" * 24),
        encode(imu, 2),
        _raw(3, 3, fix.t, _gnss_fields(fix, lat="abc")),
        _raw(3, 4, fix.t, _gnss_fields(fix, lat=1e9)),
        _raw(3, 5, fix.t, _gnss_fields(fix, alt=float("inf"))),
        encode(fix, 6),
    ]
    replies = asyncio.run(_raw_exchange(daemon.url, frames, TOKEN))
    assert replies[0]["type"] == "welcome" and replies[0]["last_seq"] == 0
    got = [(r["seq"], r["status"], r.get("reason"), r.get("field")) for r in replies[1:]]
    assert got == [(1, "rejected", "bad_shape", "accel"), (2, "ok", None, None), (3, "rejected", "bad_field", "lat"),
                   (4, "rejected", "bad_field", "lat"), (5, "rejected", "bad_field", "alt"), (6, "ok", None, None)]
    assert replies[3]["detail"] == "GnssFix.lat: 'abc' is not a number"
    assert replies[4]["detail"] == "GnssFix.lat: 1000000000.0 outside [-90.0, 90.0]"
    m = daemon.get("/metrics").text
    assert 'graphloc_rejections_total{source="server",reason="bad_shape"} 1' in m
    assert 'graphloc_rejections_total{source="server",reason="bad_field"} 3' in m
    assert 'graphloc_messages_accepted_total{kind="gnss"} 1' in m and 'graphloc_messages_accepted_total{kind="imu"} 1' in m
    # none of them reached the journal as a message: a restart replays two messages and no error
    daemon.stop()
    daemon.start()
    h = _wait_recovered(daemon, 2)
    assert h["errors"] == [] and h["quarantined"] == 0 and h["last_seq"] == 6
    assert _rejections(daemon) == {"bad_shape": 1, "bad_field": 3}
    assert [(s, st) for s, st, _ in Journal(daemon.state).replay_all()] == [
        (1, REJECTED), (2, ACCEPTED), (3, REJECTED), (4, REJECTED), (5, REJECTED), (6, ACCEPTED)]


@pytest.mark.parametrize("pose,sigmas,field,reason", [r for r in _BAD_RELOC if r[3] in (
    "rotation_not_orthonormal", "bad_last_row", "not_finite", "not_positive", "wrong_length")])
def test_relocalize_422_names_the_field(daemon, pose, sigmas, field, reason):
    h = {"Authorization": f"Bearer {TOKEN}", "Content-Type": "application/json"}
    # json.dumps writes NaN / Infinity, which the daemon's JSON reader takes: the sigma check must refuse them
    r = httpx.post(f"http://127.0.0.1:{daemon.port}/relocalize", headers=h, timeout=10,
                   content=json.dumps({"pose": pose, "sigmas": sigmas}))
    assert r.status_code == 422
    assert (r.json()["detail"]["field"], r.json()["detail"]["reason"]) == (field, reason)
    assert daemon.get("/health").json()["relocalizations"] == 0


def test_relocalize_422_for_a_body_that_is_no_pose(daemon):
    h = {"Authorization": f"Bearer {TOKEN}"}
    url = f"http://127.0.0.1:{daemon.port}/relocalize"
    for content, field, reason in ((b"{nope", "body", "not_json"), (b"[1, 2]", "body", "not_an_object"),
                                   (b'{"sigmas": [1, 1, 1, 1, 1, 1]}', "pose", "missing")):
        r = httpx.post(url, headers=h, content=content, timeout=10)
        assert r.status_code == 422 and (r.json()["detail"]["field"], r.json()["detail"]["reason"]) == (field, reason)
    assert not [c for c in Journal(daemon.state).control_records() if c[1] == RELOCALIZED]


def _tum(d: Daemon) -> np.ndarray:
    return np.loadtxt(d.get("/map?format=tum").text.splitlines(), ndmin=2)


def test_relocalization_is_journaled_and_survives_kill9(tmp_path, husky):
    msgs = husky[:1600]
    d = Daemon(tmp_path / "state", "--config", str(CFG), "--sensors", "odom,imu").start()
    try:
        asyncio.run(replay_messages(msgs[:1000], d.url, rate=0.0))
        before = _tum(d)
        P = np.eye(4)
        P[:3, :3] = Rotation.from_quat(before[-1, 4:8]).as_matrix()
        P[:3, 3] = before[-1, 1:4] + [50.0, 0.0, 0.0]  # 50 m east of where the robot thinks it is
        r = httpx.post(f"http://127.0.0.1:{d.port}/relocalize", timeout=10,
                       json={"pose": P.ravel().tolist(), "sigmas": [0.01, 0.01, 0.01, 0.05, 0.05, 0.05]})
        assert r.status_code == 200 and r.json() == {"status": "queued", "journaled": True, "after_seq": 1000}
        asyncio.run(replay_messages(msgs[1000:], d.url, rate=0.0))
        h = d.get("/health").json()
        assert h["last_seq"] == 1600 and h["relocalizations"] == 1
        live = _tum(d)
        steps = np.linalg.norm(np.diff(live[:, 1:4], axis=0), axis=1)
        jump = int(np.argmax(steps))
        assert jump >= len(before) - 1 and steps[jump] > 20.0  # the relocalization moved the pose (~36 m here)
        d.kill9()
        d.start()
        h = _wait_recovered(d, 1600)
        assert h["relocalizations"] == 1 and h["errors"] == [] and h["last_seq"] == 1600
        again = _tum(d)
    finally:
        d.stop()
    # the restarted estimator replayed the relocalization after seq 1000 as the live one took it: same trajectory
    assert again.shape == live.shape
    np.testing.assert_allclose(again, live, rtol=0, atol=1e-4)  # float32 rows of /map
    ctrl = list(Journal(tmp_path / "state").control_records())
    assert [(s, st) for s, st, _ in ctrl] == [(1000, RELOCALIZED)]
    np.testing.assert_allclose(json.loads(ctrl[0][2])["pose"], P.ravel(), rtol=0, atol=1e-12)


def test_a_poison_record_an_older_daemon_journaled_is_quarantined_once(tmp_path, husky):
    """What the daemon before this check acked and journaled: a fix with lat "abc", on which the estimator
    raised after every restart. Now it is quarantined (journaled as such, counted, skipped) and the rest replays."""
    state = tmp_path / "state"
    msgs = husky[:300]
    poison = next(i for i, m in enumerate(msgs) if m.kind == "gnss" and i > 100)
    j = Journal(state)
    for i, m in enumerate(msgs, 1):
        j.append(i, ACCEPTED, _raw(3, i, m.t, _gnss_fields(m, lat="abc")) if i - 1 == poison else encode(m, i))
    j.close()
    d = Daemon(state, "--config", str(CFG), "--sensors", "odom,imu,gnss")
    for restart in range(2):
        d.start()
        try:
            h = _wait_recovered(d, len(msgs) - 1)
            assert h["quarantined"] == 1 and h["errors"] == [] and h["last_seq"] == len(msgs)
            assert _rejections(d) == {"quarantined": 1}
            assert 'graphloc_rejections_total{source="server",reason="quarantined"} 1' in d.get("/metrics").text
        finally:
            d.stop()
        ctrl = list(Journal(state).control_records())
        assert ctrl == [(poison + 1, QUARANTINED, b"bad_field: GnssFix.lat: 'abc' is not a number")], restart
