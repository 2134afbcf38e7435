"""Is the daemon keeping up, and is every sensor still talking? The reasons ``/health`` says "degraded".

Why these two: a localization service that answers with a pose while its IMU has stopped, or while its
estimator is seconds behind the sensors, is answering with something stale; whoever drives the vehicle
needs to know that from ``/health``, not from the trajectory afterwards.

- **A sensor went silent**: its newest message is older than ``max(min_s, intervals x its median
  interval)`` while the stream is alive (some other kind arrived within that time). When every kind stops,
  the stream has ended (the log ran out, the client disconnected): that is "idle", not a fault.
- **The estimator is behind**: the oldest message waiting for it was received more than ``behind_s`` ago,
  or LiDAR scans were shed (the scan queue full) within the last ``shed_window_s``.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

__all__ = ["SensorClock", "LivenessRules", "degraded_reasons"]


@dataclass(frozen=True)
class LivenessRules:
    silent_min_s: float = 1.0
    silent_intervals: float = 10.0
    behind_s: float = 1.0
    shed_window_s: float = 10.0


@dataclass
class SensorClock:
    """Receipt times (monotonic seconds) per message kind: the newest and the last ``keep`` intervals."""

    keep: int = 50
    last: dict[str, float] = field(default_factory=dict)
    intervals: dict[str, deque] = field(default_factory=dict)
    last_shed: Optional[float] = None

    def seen(self, kind: str, now: float) -> None:
        prev = self.last.get(kind)
        if prev is not None:
            self.intervals.setdefault(kind, deque(maxlen=self.keep)).append(now - prev)
        self.last[kind] = now

    def shed(self, now: float) -> None:
        self.last_shed = now

    def median_interval(self, kind: str) -> Optional[float]:
        d = self.intervals.get(kind)
        return float(np.median(d)) if d else None


def degraded_reasons(clock: SensorClock, now: float, oldest_pending: Optional[float], rules: LivenessRules) -> list[str]:
    """Why the daemon is degraded now (empty: it is not), each reason one short sentence."""
    out = []
    if clock.last:
        newest = max(clock.last.values())
        for kind, t in sorted(clock.last.items()):
            m = clock.median_interval(kind)
            limit = max(rules.silent_min_s, rules.silent_intervals * m) if m is not None else None
            if limit is None:
                continue
            quiet = now - t
            if quiet > limit and now - newest <= limit:
                out.append(f"sensor {kind} silent for {quiet:.1f} s (median interval {m * 1e3:.0f} ms; the other "
                           f"sensors still arrive)")
    if oldest_pending is not None and now - oldest_pending > rules.behind_s:
        out.append(f"estimator behind: the oldest message waiting was received {now - oldest_pending:.1f} s ago")
    if clock.last_shed is not None and now - clock.last_shed <= rules.shed_window_s:
        out.append(f"estimator behind: LiDAR scans shed {now - clock.last_shed:.1f} s ago (scan queue full)")
    return out
