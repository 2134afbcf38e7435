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
from typing import Iterable, Optional

import numpy as np

from ..types import Stamped, Trajectory
from .client import ClientStats, DaemonClient
from .state import PoseOut, PoseStore

__all__ = ["replay", "replay_messages", "ReplayResult", "poses_trajectory"]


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


async def replay_messages(messages: Iterable[Stamped], url: str, rate: float = 1.0, token: Optional[str] = None,
                          window: int = 256, max_messages: Optional[int] = None, reconnect_timeout_s: float = 60.0,
                          drain_timeout_s: float = 300.0, client: Optional[DaemonClient] = None) -> ReplayResult:
    if rate < 0:
        raise ValueError("rate must be >= 0 (0: as fast as acknowledged)")
    c = client or DaemonClient(url, token=token, window=window, reconnect_timeout_s=reconnect_timeout_s)
    await c.connect()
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
           window: int = 256, imu_out: Optional[str | Path] = None) -> ReplayResult:
    """Replay a log file; writes the keyframe poses to ``out`` (TUM) and the IMU-rate ones to ``imu_out``."""
    from ..io.source import open_source
    from ..io.trajectory_files import write_trajectory

    src = open_source(log, fmt)
    res = asyncio.run(replay_messages(iter(src), url, rate, token, window, max_messages))
    if out is not None:
        write_trajectory(res.keyframe_trajectory(), Path(out))
    if imu_out is not None:
        write_trajectory(poses_trajectory(res.poses.of("imu")), Path(imu_out))
    return res
