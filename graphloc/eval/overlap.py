"""Which poses an estimate and its reference are compared on: stamps in order, one common span, one thinning.

Every metric of ``evaluate`` must see the same part of the drive. Why this module: the time-matched metrics
(ATE, RPE, segment errors) only ever see the span both tracks cover, while the ordered nearest-neighbour
distance took every pose of both, each thinned by its own stride. An estimate of the first third of a drive
was then matched one-to-one against the whole reference (tens of metres where the ATE was zero), and one
repeated reference line changed the reference's stride and with it the figure. Here both tracks are:

1. put in time order by the project's one rule (``core.ordering.StampOrder``): a stamp equal to the last
   kept one is ``duplicate_stamp``, an earlier one ``time_backwards``; the pose is dropped (the first at a
   stamp is kept) and counted, and the counts go into the output;
2. cut to the span both cover (:class:`Overlap`, which also says how much of the reference that is);
3. thinned, when the ordered-NN assignment would be too large, on one time grid for both (the first pose
   of each bin of one common width), never each by its own pose count.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from ..core.ordering import StampOrder
from ..core.rejections import Rejections
from ..types import Trajectory

__all__ = ["Overlap", "crop", "in_time_order", "thin_common", "time_overlap"]


def in_time_order(traj: Trajectory, name: str = "") -> tuple[Trajectory, Rejections]:
    """``traj`` without the poses whose stamp is not later than the last kept one, and those counted by reason
    (``duplicate_stamp``, ``time_backwards``; examples name the pose's index and stamp)."""
    rej = Rejections()
    order = StampOrder()
    keep = np.ones(len(traj), dtype=bool)
    for i, t in enumerate(traj.timestamps):
        why = order.check(float(t))
        if why is not None:
            keep[i] = False
            rej.add(why, f"{name + ' ' if name else ''}pose {i} at t={float(t):.9f}")
    return (traj if keep.all() else traj.subset(keep)), rej


@dataclass
class Overlap:
    """The time span both tracks cover, and how much of each it holds.

    ``reference_fraction``: the share of the reference's time span the estimate covers (1.0 when the
    estimate spans all of it); ``*_poses``: poses of each inside the span (within ``slack`` of its ends).
    ``seconds`` is negative when the tracks do not meet at all.
    """

    t0: float
    t1: float
    seconds: float
    reference_fraction: float
    reference_poses: int
    estimate_poses: int
    n_ref: int
    n_est: int
    slack: float

    def to_dict(self) -> dict:
        return asdict(self)


def time_overlap(est: Trajectory, ref: Trajectory, slack: float = 0.0) -> Overlap:
    """The common span of two time-ordered tracks (``in_time_order`` first); ``slack``: the pairing tolerance,
    by which a pose may lie outside the span and still count in it."""
    if len(est) == 0 or len(ref) == 0:
        return Overlap(0.0, 0.0, -1.0, 0.0, 0, 0, len(ref), len(est), slack)
    te, tr = est.timestamps, ref.timestamps
    t0, t1 = max(float(te[0]), float(tr[0])), min(float(te[-1]), float(tr[-1]))
    span_r = float(tr[-1] - tr[0])
    seconds = t1 - t0
    if span_r > 0:
        frac = float(np.clip(seconds / span_r, 0.0, 1.0))
    else:
        frac = 1.0 if seconds >= -slack else 0.0

    def inside(t: np.ndarray) -> int:
        return int(np.count_nonzero((t >= t0 - slack) & (t <= t1 + slack))) if seconds >= -slack else 0

    return Overlap(t0, t1, seconds, frac, inside(tr), inside(te), len(ref), len(est), slack)


def crop(traj: Trajectory, ov: Overlap) -> Trajectory:
    """The poses of ``traj`` inside the overlap (within its slack)."""
    t = traj.timestamps
    return traj.subset((t >= ov.t0 - ov.slack) & (t <= ov.t1 + ov.slack))


def _first_per_bin(traj: Trajectory, t0: float, width: float) -> Trajectory:
    b = np.floor((traj.timestamps - t0) / width).astype(np.int64)
    keep = np.ones(len(b), dtype=bool)
    keep[1:] = b[1:] != b[:-1]
    return traj.subset(keep)


def thin_common(a: Trajectory, b: Trajectory, max_poses: int = 3000) -> tuple[Trajectory, Trajectory, float]:
    """Both tracks thinned on one time grid when either has more than ``max_poses`` poses (else as they are).

    The grid's bin width is the common span over ``max_poses``; each track keeps its first pose in each
    bin, so a track already sparser than the grid keeps every pose, and both are thinned by time, not by
    their own pose counts (which a repeated or a missing line would change). Returns the two tracks and
    the bin width (0.0: not thinned)."""
    if max(len(a), len(b)) <= max_poses or min(len(a), len(b)) == 0:
        return a, b, 0.0
    t0 = min(float(a.timestamps[0]), float(b.timestamps[0]))
    t1 = max(float(a.timestamps[-1]), float(b.timestamps[-1]))
    width = (t1 - t0) / max_poses
    if width <= 0:
        return a, b, 0.0
    # a bin a hair wider than span / max_poses, so the last stamp does not open bin max_poses + 1
    width *= 1.0 + 1e-9
    return _first_per_bin(a, t0, width), _first_per_bin(b, t0, width), width
