"""Latency quantiles over a sliding window, and the Prometheus text exposition of the daemon's figures.

The Python prometheus client's Summary has no quantiles, so the window is a bounded deque per
message kind (flat memory) and the quantiles are numpy percentiles of it, rendered in the
text format 0.0.4 (``# HELP``/``# TYPE`` lines, ``name{label="v"} value``).
"""

from __future__ import annotations

from collections import deque
from typing import Iterable, Optional

import numpy as np

__all__ = ["LatencyStats", "render_prometheus"]


class LatencyStats:
    """Receipt-to-pose seconds per message kind, last ``window`` samples each, plus running counts."""

    def __init__(self, window: int = 20000) -> None:
        self.window = int(window)
        self.samples: dict[str, deque] = {}
        self.count: dict[str, int] = {}
        self.total: dict[str, float] = {}

    def add(self, kind: str, seconds: float) -> None:
        d = self.samples.get(kind)
        if d is None:
            d = self.samples[kind] = deque(maxlen=self.window)
        d.append(float(seconds))
        self.count[kind] = self.count.get(kind, 0) + 1
        self.total[kind] = self.total.get(kind, 0.0) + float(seconds)

    def quantiles(self, kind: Optional[str] = None, qs: Iterable[float] = (0.5, 0.99)) -> dict[float, float]:
        if kind is None:
            vals = np.concatenate([np.asarray(d) for d in self.samples.values()]) if self.samples else np.zeros(0)
        else:
            vals = np.asarray(self.samples.get(kind, ()))
        if len(vals) == 0:
            return {q: float("nan") for q in qs}
        return {q: float(np.quantile(vals, q)) for q in qs}


def _labels(d: dict) -> str:
    if not d:
        return ""
    inner = ",".join(f'{k}="{str(v).replace(chr(92), chr(92) * 2).replace(chr(34), chr(92) + chr(34))}"' for k, v in d.items())
    return "{" + inner + "}"


def render_prometheus(latency: LatencyStats, gauges: dict[str, tuple[str, list[tuple[dict, float]]]],
                      counters: dict[str, tuple[str, list[tuple[dict, float]]]],
                      stages: Optional[LatencyStats] = None) -> str:
    """Text format: a summary ``graphloc_pose_latency_seconds`` by kind (plus kind="all"), the stage summary
    ``graphloc_stage_latency_seconds`` by kind and stage (samples keyed "kind:stage"), then gauges and counters."""
    out = ["# HELP graphloc_pose_latency_seconds Message receipt to pose out, sliding window.",
           "# TYPE graphloc_pose_latency_seconds summary"]
    kinds = sorted(latency.samples)
    for kind in kinds + ["all"]:
        qs = latency.quantiles(None if kind == "all" else kind)
        for q, v in qs.items():
            out.append(f"graphloc_pose_latency_seconds{_labels({'kind': kind, 'quantile': q})} {v:.6g}")
        n = sum(latency.count.values()) if kind == "all" else latency.count.get(kind, 0)
        s = sum(latency.total.values()) if kind == "all" else latency.total.get(kind, 0.0)
        out.append(f"graphloc_pose_latency_seconds_sum{_labels({'kind': kind})} {s:.6g}")
        out.append(f"graphloc_pose_latency_seconds_count{_labels({'kind': kind})} {n}")
    if stages is not None and stages.samples:
        out += ["# HELP graphloc_stage_latency_seconds Where the latency goes: queue_wait (receipt to the estimator "
                "taking the message), estimator (its processing), result_return (back to the server).",
                "# TYPE graphloc_stage_latency_seconds summary"]
        for key in sorted(stages.samples):
            kind, _, stage = key.partition(":")
            for q, v in stages.quantiles(key).items():
                out.append(f"graphloc_stage_latency_seconds{_labels({'kind': kind, 'stage': stage, 'quantile': q})} {v:.6g}")
    for name, (help_, rows) in gauges.items():
        out += [f"# HELP {name} {help_}", f"# TYPE {name} gauge"]
        out += [f"{name}{_labels(lab)} {v:.6g}" for lab, v in rows]
    for name, (help_, rows) in counters.items():
        out += [f"# HELP {name} {help_}", f"# TYPE {name} counter"]
        out += [f"{name}{_labels(lab)} {v:.6g}" for lab, v in rows]
    return "\n".join(out) + "\n"
