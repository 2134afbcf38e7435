"""The daemon run as a service: SIGTERM drains and writes the trajectory so far, a JSON event log with the
messages' sequence numbers, and /health that says degraded (with why) when a sensor goes silent."""

import asyncio
import json
import signal
import threading
import time

import numpy as np
import pytest
from test_online_server import BAG, CFG, Daemon, _raw_exchange, replay_until_a_third_acked

from graphloc.io.source import open_source
from graphloc.io.trajectory_files import read_trajectory
from graphloc.online.journal import Journal
from graphloc.online.liveness import LivenessRules, SensorClock, degraded_reasons
from graphloc.online.protocol import encode
from graphloc.online.replay import replay_messages


@pytest.fixture(scope="module")
def husky():
    return open_source(BAG).read_all()


def _events(text: str) -> list[dict]:
    """Every stderr line as JSON: a line that is not one fails the test (the log is one object a line)."""
    return [json.loads(line) for line in text.splitlines() if line.strip()]


def test_sigterm_writes_the_trajectory_so_far_and_the_restart_loses_nothing(tmp_path, husky):
    N = 3000
    msgs = husky[:N]
    state = tmp_path / "state"
    d = Daemon(state, "--config", str(CFG), "--sensors", "odom,imu,gnss", "--log-format", "json").start()
    try:
        client, th, result = replay_until_a_third_acked(msgs, d)
        d.proc.send_signal(signal.SIGTERM)
        code = d.proc.wait(timeout=60)
        acked_at_term = set(client.acked_seqs)
        log = _events(d.proc.stderr.read().decode())
        traj = read_trajectory(state / "trajectory.tum")
        d.start()
        th.join(timeout=150)
        assert not th.is_alive()
        r = result["r"]
        h = d.health_after(N)
    finally:
        d.stop()
    assert code in (0, -signal.SIGTERM)  # uvicorn re-raises the signal after its graceful stop, as systemd expects
    stopped = [e for e in log if e["event"] == "stopped"]
    assert len(stopped) == 1 and stopped[0]["unprocessed"] == 0  # drained before it stopped
    assert stopped[0]["poses"] == len(traj) >= 10
    # the trajectory so far reaches the last message acknowledged before the signal
    t_last_acked = max(m.t for m in msgs[:max(acked_at_term)])
    assert traj.timestamps[-1] >= t_last_acked - 2.0
    assert traj.datum is not None
    assert {e["event"] for e in log} >= {"started", "serving", "stopped"}
    # resumed: every message journaled exactly once and acknowledged, none lost across the stop
    seqs = [s for s, _, _ in Journal(state).replay()]
    assert seqs == list(range(1, N + 1)) and acked_at_term <= set(seqs)
    assert r.drained and r.stats.acked == N and not r.stats.rejected
    assert h["estimator"]["messages"] == N and h["last_seq"] == N


def test_health_is_degraded_while_a_sensor_is_silent_and_says_which(tmp_path, husky):
    """Real time: 3 s of every sensor, then 4 s without the IMU (odometry and GNSS go on), then nothing."""
    t0 = husky[0].t
    first = [m for m in husky if m.t < t0 + 3.0]
    then = [m for m in husky if t0 + 3.0 <= m.t < t0 + 7.0 and m.kind != "imu"]
    d = Daemon(tmp_path / "state", "--config", str(CFG), "--sensors", "odom,imu,gnss", "--log-format", "json").start()
    polls: list[tuple[float, dict]] = []
    try:
        # a frame out of sequence first: its refusal is an event with its sequence number
        replies = asyncio.run(_raw_exchange(d.url, [encode(first[0], 7)], None))
        assert replies[1]["reason"] == "seq_gap"
        th = threading.Thread(target=lambda: asyncio.run(replay_messages(first + then, d.url, rate=1.0)))
        start = time.monotonic()
        th.start()
        while th.is_alive():
            polls.append((time.monotonic() - start, d.get("/health").json()))
            time.sleep(0.1)
        th.join()
        time.sleep(2.5)  # every sensor stopped: the stream ended, which is not a fault
        end = d.get("/health").json()
    finally:
        d.stop()
    log = _events(d.proc.stderr.read().decode())
    early = [h["status"] for t, h in polls if t < 2.5]
    silent = [(t, h) for t, h in polls if h["status"] == "degraded"]
    assert early and set(early) == {"ok"}
    assert silent, [h["status"] for _, h in polls]
    t_first = silent[0][0]
    assert 3.5 < t_first < 6.0  # the IMU (100 Hz) is silent 1 s after it stops: max(1 s, 10 intervals)
    assert all(any(r.startswith("sensor imu silent") for r in h["degraded_reasons"]) for _, h in silent)
    assert end["status"] == "ok" and end["degraded_reasons"] == []
    gap = [e for e in log if e["event"] == "rejected"]
    assert gap and gap[0]["seq"] == 7 and gap[0]["reason"] == "seq_gap"
    deg = [e for e in log if e["event"] == "degraded"]
    assert deg and any("sensor imu silent" in r for r in deg[0]["reasons"])
    assert any(e["event"] == "recovered" for e in log)


def test_liveness_rules():
    c = SensorClock()
    for k in range(20):
        c.seen("imu", 100.0 + 0.01 * k)
        c.seen("odom", 100.0 + 0.02 * k)
    rules = LivenessRules()
    assert degraded_reasons(c, 100.3, None, rules) == []
    for k in range(20, 120):  # odometry goes on for 2 s more, the IMU stopped at 100.19
        c.seen("odom", 100.0 + 0.02 * k)
    r = degraded_reasons(c, 102.39, None, rules)
    assert len(r) == 1 and r[0].startswith("sensor imu silent for 2.2 s")
    # everything stopped: the stream ended, not a fault
    assert degraded_reasons(c, 110.0, None, rules) == []
    # an estimator 1.5 s behind, and scans shed 3 s ago
    assert degraded_reasons(c, 102.39, 100.89, rules) == [r[0], "estimator behind: the oldest message waiting "
                                                         "was received 1.5 s ago"]
    c.shed(99.39)
    got = degraded_reasons(c, 102.39, None, rules)
    assert got[-1].startswith("estimator behind: LiDAR scans shed 3.0 s ago")
    assert np.isclose(c.median_interval("odom"), 0.02)


def test_event_log_thins_repeats_and_keeps_one_object_a_line():
    import io

    from graphloc.online.events import EventLog, JsonFormatter

    buf = io.StringIO()
    log = EventLog("json", stream=buf)
    shown = [log.emit("rejected", key="rejected:seq_gap", seq=k, reason="seq_gap") for k in range(1, 1201)]
    log.emit("stopped", last_seq=1200)
    lines = [json.loads(x) for x in buf.getvalue().splitlines()]
    # the first 5, then the 10th, 100th and 1000th; each with its running count
    assert [e["seq"] for e in lines if e["event"] == "rejected"] == [1, 2, 3, 4, 5, 10, 100, 1000]
    assert sum(shown) == 8 and lines[-1]["event"] == "stopped" and lines[-1]["last_seq"] == 1200
    assert "n" not in lines[0] and lines[5]["n"] == 10 and lines[6]["n"] == 100
    text = io.StringIO()
    EventLog("text", stream=text).emit("degraded", level="warning", reasons=["sensor imu silent for 2.0 s"])
    assert " WARNING degraded reasons=" in text.getvalue()
    import logging

    rec = logging.LogRecord("uvicorn.error", logging.INFO, __file__, 1, "Started server process [%d]", (42,), None)
    assert json.loads(JsonFormatter().format(rec))["message"] == "Started server process [42]"
    with pytest.raises(ValueError, match="text or json"):
        EventLog("xml")
