"""Stream a log to a running daemon at ``rate`` x real time and record the poses it sends back.

Any log graphloc reads (``io.source.open_source``) can be replayed; messages are paced by their
timestamps (``rate`` 0 means as fast as the daemon acknowledges). The result keeps the client's
own figures (sent, acknowledged, rejected by reason, resent after reconnects, round-trip times)
next to the poses, so a replay is also a measurement.
"""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Optional
from urllib.parse import urlsplit

import numpy as np

from ..types import Stamped, Trajectory
from .client import ClientStats, DaemonClient
from .state import PoseOut, PoseStore

__all__ = ["replay", "replay_messages", "ReplayResult", "poses_trajectory", "connect_waiting", "check_url"]


@dataclass
class ReplayResult:
    poses: PoseStore
    stats: ClientStats
    wall_s: float
    messages: int
    drained: bool

    def round_trip_ms(self) -> dict[str, dict[str, float]]:
        out = {}
        for k, v in self.stats.round_trip.items():
            a = np.asarray(v) * 1e3
            out[k] = {"n": int(len(a)), "p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99))}
        return out

    def keyframe_trajectory(self, datum=None) -> Trajectory:
        return poses_trajectory(self.poses.of("keyframe"), datum)


def poses_trajectory(poses: list[PoseOut], datum=None) -> Trajectory:
    """Poses as a Trajectory, time-sorted, one per stamp (a resent message may be answered twice)."""
    by_t = {}
    for p in poses:
        by_t[p.t] = p
    ts = sorted(by_t)
    T = np.stack([by_t[t].pose for t in ts]) if ts else np.zeros((0, 4, 4))
    covs = None
    if ts and all(by_t[t].cov is not None for t in ts):
        covs = np.stack([by_t[t].cov for t in ts])
    return Trajectory(np.asarray(ts), T, covariances=covs, datum=datum)


def check_url(url: str) -> None:
    """ValueError unless ``url`` is a ws:// or wss:// URL with a host and a valid port (it would fail at once, not
    after the connection wait)."""
    try:
        u = urlsplit(url)
        _ = u.port  # urllib checks the range when asked
    except ValueError as exc:
        raise ValueError(f"{url}: not a daemon URL ({exc})") from None
    if u.scheme not in ("ws", "wss") or not u.hostname:
        raise ValueError(f"{url}: not a daemon URL (ws://host:port/ws)")


def _why(exc: BaseException, url: str) -> str:
    """The client's reason without its "cannot reach the daemon at URL: " preamble."""
    text = str(exc)
    return text.split(f"{url}: ", 1)[1] if f"{url}: " in text else text


async def connect_waiting(c: DaemonClient, wait_s: float, say: Optional[Callable[[str], None]] = None) -> int:
    """Connect ``c``; when no daemon answers at once, say what is awaited and where, try for ``wait_s``, then give
    up with a ConnectionError that names the URL and the last reason. Returns the daemon's last journaled seq."""
    keep = c.reconnect_timeout_s

    async def attempt(timeout_s: float) -> int:
        c.reconnect_timeout_s = timeout_s
        try:
            return await c.connect()
        except asyncio.TimeoutError:  # a socket answered but sent no welcome
            raise ConnectionError(f"{c.url}: connected, but no welcome from a graphloc daemon") from None
        finally:
            c.reconnect_timeout_s = keep

    try:
        return await attempt(0.0)
    except ConnectionError as exc:
        first = _why(exc, c.url)
    if say is not None:
        say(f"waiting up to {wait_s:g} s for a graphloc daemon at {c.url} ({first}); is `graphloc serve` running?")
    try:
        return await attempt(wait_s)
    except ConnectionError as exc:
        raise ConnectionError(f"gave up after {wait_s:g} s: no graphloc daemon answered at {c.url} "
                              f"({_why(exc, c.url)})") from None


async def replay_messages(messages: Iterable[Stamped], url: str, rate: float = 1.0, token: Optional[str] = None,
                          window: int = 256, max_messages: Optional[int] = None, reconnect_timeout_s: float = 60.0,
                          drain_timeout_s: float = 300.0, client: Optional[DaemonClient] = None,
                          say: Optional[Callable[[str], None]] = None) -> ReplayResult:
    """``reconnect_timeout_s``: how long to wait for the daemon, at the start (saying so through ``say``) and
    after a lost connection."""
    if rate < 0:
        raise ValueError("rate must be >= 0 (0: as fast as acknowledged)")
    check_url(url)
    c = client or DaemonClient(url, token=token, window=window, reconnect_timeout_s=reconnect_timeout_s)
    try:
        await connect_waiting(c, c.reconnect_timeout_s, say)
    except BaseException:
        await c.close()
        raise
    t_wall0 = time.perf_counter()
    t_log0 = None
    n = 0
    try:
        for msg in messages:
            if max_messages is not None and n >= max_messages:
                break
            if t_log0 is None:
                t_log0 = msg.t
            if rate > 0:
                due = t_wall0 + (msg.t - t_log0) / rate
                wait = due - time.perf_counter()
                if wait > 0:
                    await asyncio.sleep(wait)
            await c.send(msg)
            n += 1
        drained = await c.drain(drain_timeout_s)
    finally:
        await c.close()
    return ReplayResult(c.poses, c.stats, time.perf_counter() - t_wall0, n, drained)


def replay(log: str | Path, url: str = "ws://127.0.0.1:8765/ws", rate: float = 1.0, out: Optional[str | Path] = None,
           token: Optional[str] = None, fmt: Optional[str] = None, max_messages: Optional[int] = None,
           window: int = 256, imu_out: Optional[str | Path] = None, wait_s: float = 60.0,
           say: Optional[Callable[[str], None]] = None) -> ReplayResult:
    """Replay a log file; writes the keyframe poses to ``out`` (TUM) and the IMU-rate ones to ``imu_out``.

    ``wait_s``: how long to wait for the daemon (``say`` hears that it waits, and for what URL)."""
    from ..io.source import open_source
    from ..io.trajectory_files import write_trajectory

    check_url(url)
    src = open_source(log, fmt)
    res = asyncio.run(replay_messages(iter(src), url, rate, token, window, max_messages, reconnect_timeout_s=wait_s,
                                      say=say))
    if out is not None:
        write_trajectory(res.keyframe_trajectory(), Path(out))
    if imu_out is not None:
        write_trajectory(poses_trajectory(res.poses.of("imu")), Path(imu_out))
    return res
