"""Pauses of Python's cyclic garbage collector in this process, by generation.

A collection stops the whole interpreter: in the server it holds up every socket, in the
estimator every message behind the one being processed. No stage timer sees it (it lands inside
whatever was running), so it is counted on its own, through ``gc.callbacks``, and exported in
``/metrics`` (``graphloc_gc_pause_seconds_total``), where a soak can tell it from the daemon's work.
"""

from __future__ import annotations

import gc
import time

__all__ = ["GcPauses"]


class GcPauses:
    """Count, total and longest pause of each generation's collections since start."""

    def __init__(self) -> None:
        self.count = [0, 0, 0]
        self.total = [0.0, 0.0, 0.0]
        self.longest = [0.0, 0.0, 0.0]
        self._t0 = 0.0
        gc.callbacks.append(self._on_gc)

    def _on_gc(self, phase: str, info: dict) -> None:
        if phase == "start":
            self._t0 = time.perf_counter()
            return
        g = min(int(info.get("generation", 2)), 2)
        dt = time.perf_counter() - self._t0
        self.count[g] += 1
        self.total[g] += dt
        self.longest[g] = max(self.longest[g], dt)

    def snapshot(self) -> dict[str, list]:
        return {"count": list(self.count), "total_s": list(self.total), "longest_s": list(self.longest)}

    def close(self) -> None:
        if self._on_gc in gc.callbacks:
            gc.callbacks.remove(self._on_gc)

