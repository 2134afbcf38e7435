"""Latency quantiles over a sliding window, a latency histogram, and the Prometheus text exposition.

The Python prometheus client's Summary has no quantiles, so the window is a bounded deque per
message kind (flat memory) and the quantiles are numpy percentiles of it, rendered in the
text format 0.0.4 (``# HELP``/``# TYPE`` lines, ``name{label="v"} value``).

A sliding window answers "lately", not "over these five minutes": its span depends on each kind's
rate. The histogram (cumulative counts in fine log-spaced buckets, never reset) is what a
Prometheus server turns into a quantile over any interval, ``histogram_quantile(0.99,
rate(graphloc_pose_latency_histogram_seconds_bucket[5m]))``; ``histogram_quantile`` here does the
same on two scrapes' difference, for benches without a Prometheus server.
"""

from __future__ import annotations

import bisect
from collections import deque
from typing import Iterable, Optional, Sequence

import numpy as np

__all__ = ["LatencyStats", "render_prometheus", "LATENCY_BUCKETS", "histogram_quantile", "parse_histogram"]

# 0.1 ms to ~13 s in 5 % steps: a quantile interpolated within a bucket is off by at most 5 %, and
# typically far less, which a "flat within 10 %" check needs; 241 buckets a kind
LATENCY_BUCKETS: tuple[float, ...] = tuple(float(f"{1e-4 * 1.05 ** k:.6g}") for k in range(241))


class LatencyStats:
    """Receipt-to-pose seconds per message kind, last ``window`` samples each, plus running counts."""

    def __init__(self, window: int = 20000, histogram: bool = True) -> None:
        self.window = int(window)
        self.histogram = histogram  # the stage summaries are rendered without one: no bucket work for them
        self.samples: dict[str, deque] = {}
        self.count: dict[str, int] = {}
        self.total: dict[str, float] = {}
        self.hist: dict[str, list[int]] = {}  # per bucket of LATENCY_BUCKETS, plus one for +Inf; not cumulative

    def add(self, kind: str, seconds: float) -> None:
        d = self.samples.get(kind)
        if d is None:
            d = self.samples[kind] = deque(maxlen=self.window)
            if self.histogram:
                self.hist[kind] = [0] * (len(LATENCY_BUCKETS) + 1)
        d.append(float(seconds))
        if self.histogram:
            self.hist[kind][bisect.bisect_left(LATENCY_BUCKETS, seconds)] += 1  # le: a value on a bound is in it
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


def histogram_quantile(q: float, bounds: Sequence[float], counts: Sequence[float]) -> float:
    """Prometheus' histogram_quantile: the q-quantile from per-bucket (not cumulative) counts over
    ``bounds`` (upper edges; a last count is the +Inf bucket), linear within the bucket it falls in."""
    c = np.cumsum(np.asarray(counts, float))
    if len(c) == 0 or c[-1] <= 0:
        return float("nan")
    rank = q * c[-1]
    b = int(np.searchsorted(c, rank, side="left"))
    if b >= len(bounds):  # in the +Inf bucket: the highest finite bound, as Prometheus answers
        return float(bounds[-1])
    lo = 0.0 if b == 0 else float(bounds[b - 1])
    below = 0.0 if b == 0 else c[b - 1]
    inside = c[b] - below
    return lo + (float(bounds[b]) - lo) * ((rank - below) / inside if inside > 0 else 1.0)


def parse_histogram(metrics_text: str, name: str = "graphloc_pose_latency_histogram_seconds") -> dict[str, np.ndarray]:
    """{kind: per-bucket counts (LATENCY_BUCKETS, then +Inf)} from a scrape's cumulative ``_bucket`` lines."""
    cum: dict[str, list[float]] = {}
    prefix = name + "_bucket{"
    for line in metrics_text.splitlines():
        if line.startswith(prefix):
            lab, v = line[len(prefix):].split("} ")
            kind = lab.split('kind="')[1].split('"')[0]
            cum.setdefault(kind, []).append(float(v))
    return {k: np.diff(np.asarray(v), prepend=0.0) for k, v in cum.items()}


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
    if kinds and latency.histogram:
        out += ["# HELP graphloc_pose_latency_histogram_seconds Message receipt to pose out, cumulative since start.",
                "# TYPE graphloc_pose_latency_histogram_seconds histogram"]
        les = [f"{b:.6g}" for b in LATENCY_BUCKETS] + ["+Inf"]
        per_kind = {k: latency.hist[k] for k in kinds}
        per_kind["all"] = [sum(col) for col in zip(*per_kind.values())]
        for kind, counts in per_kind.items():
            run = 0
            for le, n in zip(les, counts):
                run += n
                out.append(f"graphloc_pose_latency_histogram_seconds_bucket{_labels({'kind': kind, 'le': le})} {run}")
            n_all = sum(latency.count.values()) if kind == "all" else latency.count.get(kind, 0)
            s_all = sum(latency.total.values()) if kind == "all" else latency.total.get(kind, 0.0)
            out.append(f"graphloc_pose_latency_histogram_seconds_sum{_labels({'kind': kind})} {s_all:.6g}")
            out.append(f"graphloc_pose_latency_histogram_seconds_count{_labels({'kind': kind})} {n_all}")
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
