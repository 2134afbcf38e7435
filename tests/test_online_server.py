"""The daemon as a subprocess on 127.0.0.1: rejections with reasons, HTTP views, token, kill -9 and resume, the live page."""

import asyncio
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import pytest
from conftest import BUNDLED, REPO, bavaria_drive

from graphloc.io.source import open_source
from graphloc.online.client import DaemonClient
from graphloc.online.journal import Journal
from graphloc.online.protocol import encode
from graphloc.online.replay import replay_messages
from graphloc.online.server import DaemonSettings

BAG = BUNDLED / "bags" / "husky_test1.bag"
CFG = BUNDLED / "configs" / "husky.yaml"
TOKEN = "test-token-0123456789"
CHROMIUM = Path("/usr/bin/chromium")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Daemon:
    """``graphloc serve`` in a subprocess (python -m graphloc.online.cli), stopped by its pid."""

    def __init__(self, state: Path, *args: str, token: str | None = None) -> None:
        self.port = _free_port()
        self.state, self.args, self.token = state, args, token
        self.proc = None

    def start(self) -> "Daemon":
        cmd = [sys.executable, "-m", "graphloc.online.cli", "serve", "--port", str(self.port), "--state", str(self.state), *self.args]
        env = dict(os.environ, GRAPHLOC_TOKEN=self.token) if self.token else dict(os.environ)
        env.pop("GRAPHLOC_TOKEN", None) if not self.token else None
        self.proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            try:
                h = self.get("/health").json()
                if h.get("status") in ("ok", "recovering"):
                    return self
            except (httpx.HTTPError, json.JSONDecodeError):
                pass
            if self.proc.poll() is not None:
                raise RuntimeError(self.proc.stderr.read().decode())
            time.sleep(0.2)
        raise RuntimeError("daemon did not come up")

    def get(self, path: str, **kw):
        h = {"Authorization": f"Bearer {self.token}"} if self.token else {}
        return httpx.get(f"http://127.0.0.1:{self.port}{path}", headers=h, timeout=10, **kw)

    def health_after(self, n: int) -> dict:
        """/health once the estimator has processed ``n`` messages (its counters follow its last result within a
        moment), or the last answer after 5 s."""
        for _ in range(50):
            h = self.get("/health").json()
            if h["estimator"]["messages"] == n:
                break
            time.sleep(0.1)
        return h

    @property
    def url(self) -> str:
        return f"ws://127.0.0.1:{self.port}/ws"

    def kill9(self) -> None:
        os.kill(self.proc.pid, signal.SIGKILL)
        self.proc.wait(timeout=10)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.proc.kill()


@pytest.fixture(scope="module")
def husky():
    return open_source(BAG).read_all()


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    d = Daemon(tmp_path_factory.mktemp("d1"), "--config", str(CFG), "--sensors", "odom,imu,gnss", token=TOKEN).start()
    yield d
    d.stop()


async def _raw_exchange(url: str, frames: list, token: str) -> list[dict]:
    import websockets

    out = []
    async with websockets.connect(url, additional_headers={"Authorization": f"Bearer {token}"}) as ws:
        out.append(json.loads(await ws.recv()))  # welcome
        for f in frames:
            await ws.send(f)
            out.append(json.loads(await asyncio.wait_for(ws.recv(), 10)))
    return out


def test_malformed_and_out_of_order_rejected_with_reasons(daemon, husky):
    imu = [m for m in husky if m.kind == "imu"][:3]
    frames = [b"nonsense", encode(imu[0], 5), encode(imu[1], 1), encode(imu[0], 2), encode(imu[1], 2),
              encode(imu[2], 3), "{not json", json.dumps({"type": "dance"})]
    replies = asyncio.run(_raw_exchange(daemon.url, frames, TOKEN))
    assert replies[0]["type"] == "welcome" and replies[0]["last_seq"] == 0
    got = [(r.get("seq"), r.get("status"), r.get("reason")) for r in replies[1:]]
    assert got == [(None, "rejected", "truncated_frame"), (5, "rejected", "seq_gap"), (1, "ok", None),
                   (2, "rejected", "time_backwards"), (2, "duplicate", None), (3, "ok", None),
                   (None, "rejected", "bad_control_message"), (None, "rejected", "unknown_control_message")]
    assert daemon.get("/health").json()["status"] == "ok"
    m = daemon.get("/metrics").text
    for reason, n in (("truncated_frame", 1), ("seq_gap", 1), ("time_backwards", 1), ("bad_control_message", 1)):
        assert f'graphloc_rejections_total{{source="server",reason="{reason}"}} {n}' in m
    assert 'graphloc_messages_accepted_total{kind="imu"} 2' in m
    # collector pauses of both processes (the estimator's arrive with its next counters, within a second)
    deadline = time.monotonic() + 10
    while 'graphloc_gc_pause_seconds_total{process="estimator",generation="2"}' not in m and time.monotonic() < deadline:
        time.sleep(0.2)
        m = daemon.get("/metrics").text
    for proc in ("server", "estimator"):
        for g in range(3):
            assert f'graphloc_gc_collections_total{{process="{proc}",generation="{g}"}} ' in m
            assert f'graphloc_gc_pause_seconds_total{{process="{proc}",generation="{g}"}} ' in m


async def _negotiated_extensions(url: str, compress: bool) -> list[str]:
    c = DaemonClient(url, token=TOKEN, compress=compress)
    await c.connect()
    try:
        return [type(e).__name__ for e in c._ws.protocol.extensions]
    finally:
        await c.close()


def test_client_sends_uncompressed_unless_asked(daemon):
    """permessage-deflate costs ~45 ms of sender CPU per VLP-16 sweep: off unless the link is slow."""
    assert asyncio.run(_negotiated_extensions(daemon.url, False)) == []
    assert asyncio.run(_negotiated_extensions(daemon.url, True)) == ["PerMessageDeflate"]


def test_http_needs_the_token_and_off_loopback_needs_one(daemon):
    assert httpx.get(f"http://127.0.0.1:{daemon.port}/health").status_code == 401
    assert httpx.get(f"http://127.0.0.1:{daemon.port}/health?token=wrong-token-000000").status_code == 401
    assert daemon.get("/health").status_code == 200
    with pytest.raises(ValueError, match="needs a token"):
        DaemonSettings(host="0.0.0.0").check()
    DaemonSettings(host="0.0.0.0", token=TOKEN).check()
    r = subprocess.run([sys.executable, "-m", "graphloc.online.cli", "serve", "--host", "0.0.0.0"], cwd=REPO,
                       capture_output=True, text=True, env={k: v for k, v in os.environ.items() if k != "GRAPHLOC_TOKEN"})
    assert r.returncode == 2 and "needs a token" in r.stderr


def replay_until_a_third_acked(msgs: list, d: Daemon) -> tuple[DaemonClient, threading.Thread, dict]:
    """Stream ``msgs`` to ``d`` as fast as acknowledged, in a thread that survives the daemon's restarts; return
    once a third are acknowledged (the moment a test stops the daemon). ``result["r"]``: the replay's result."""
    client = DaemonClient(d.url, window=32, reconnect_timeout_s=90)
    result: dict = {}

    def run():
        result["r"] = asyncio.run(replay_messages(msgs, d.url, rate=0.0, client=client, drain_timeout_s=120))

    th = threading.Thread(target=run)
    th.start()
    deadline = time.monotonic() + 60
    while client.stats.acked < len(msgs) // 3 and time.monotonic() < deadline:
        time.sleep(0.01)
    return client, th, result


def test_kill9_restart_loses_no_acknowledged_message(tmp_path, husky):
    N = 3000
    msgs = husky[:N]
    d = Daemon(tmp_path / "state", "--config", str(CFG), "--sensors", "odom,imu,gnss").start()
    acked_at_kill: set = set()
    try:
        client, th, result = replay_until_a_third_acked(msgs, d)
        d.kill9()
        acked_at_kill = set(client.acked_seqs)
        time.sleep(0.5)
        d.start()
        th.join(timeout=150)
        assert not th.is_alive()
        r = result["r"]
        assert r.drained and r.stats.reconnects >= 1 and r.stats.resent >= 1
        h = d.health_after(N)
    finally:
        d.stop()
    assert len(acked_at_kill) >= N // 3
    seqs = [s for s, _, _ in Journal(tmp_path / "state").replay()]
    assert seqs == list(range(1, N + 1))  # every message journaled exactly once, in order
    assert acked_at_kill <= set(seqs)
    assert r.stats.acked == N and not r.stats.rejected
    assert h["estimator"]["messages"] == N  # the restarted estimator replayed the journal, then the rest
    assert h["last_seq"] == N and h["estimator"]["aligned"]


SIM_YAML = """
sensors:
  lidar: {extrinsic: {xyz: [0.0, 0.0, 1.9]}}
  imu: {extrinsic: {xyz: [0.8, 0.2, 0.6]}, orientation: none, preintegration: true}
  gnss: {lever_arm: [0.3, 0.0, 1.7]}
online:
  lidar_queue_max: 1000
"""


def simulated_drive(out: Path, length: float = 120.0, columns: int = 450):
    """A short KISS-ICP drive through the bundled Bavarian extract (10 Hz LiDAR, 100 Hz IMU, 5 Hz GNSS)."""
    res = bavaria_drive(out, length, columns)
    (out / "daemon.yaml").write_text(SIM_YAML)
    return res


@pytest.mark.skipif(not CHROMIUM.exists(), reason="needs Debian's chromium: apt-get install -y chromium")
def test_live_page_in_headless_chromium(tmp_path):
    from priors import load_prior

    sim = simulated_drive(tmp_path / "sim")
    prior = sim.files["map_published_prior"]
    n_rings = len(load_prior(prior).outline_rings())
    d = Daemon(tmp_path / "state", "--config", str(tmp_path / "sim" / "daemon.yaml"), "--prior", str(prior)).start()
    try:
        msgs = open_source(sim.bag).read_all()
        asyncio.run(replay_messages(msgs[:1200], d.url, rate=0.0))
        live = d.get("/live").json()
        assert live["n"] > 20 and live["pose"]["frame"] == "world"
        page_url = f"http://127.0.0.1:{d.port}/"
        flags = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
                 "--disable-sync", "--no-first-run", f"--user-data-dir={tmp_path / 'chrome'}", "--virtual-time-budget=4000"]
        dom = subprocess.run([str(CHROMIUM), *flags, "--dump-dom", page_url], capture_output=True, text=True, timeout=60).stdout
        # the page's script ran: it drew every building of the prior and the whole published trajectory
        assert f'data-buildings="{n_rings}"' in dom and n_rings > 20
        assert f'data-points="{live["n"]}"' in dom
        assert 'id="status"><span class="ok">ok</span> · frame world' in dom
        assert "gnss: " in dom or "none</td>" in dom  # the rejection table is filled
        shot = tmp_path / "live.png"
        subprocess.run([str(CHROMIUM), *flags, "--window-size=1200,800", f"--screenshot={shot}", page_url],
                       capture_output=True, timeout=60)
        assert shot.stat().st_size > 10_000
    finally:
        d.stop()
