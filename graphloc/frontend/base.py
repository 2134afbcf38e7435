"""What every frontend is: it takes messages of one kind and, when a keyframe is made, adds factors.

Frontends know nothing of each other nor of files (docs/architecture.md). They meet only through
capabilities the driver wires by what is offered, never by name:

* hints (``Hints``): a frontend ``offers()`` callables (a motion, rotation, acceleration or
  orientation prediction) and declares which it ``consumes``; ``capabilities.wire`` gives each
  consumer the best offer of the *other* frontends (lowest ``hint_rank`` first, falling back to
  the next when one cannot tell);
* ``world_anchor()``: a frontend that ties the graph to the world with absolute positions (GNSS)
  returns an object the shared initialisation (``graphloc.anchoring``) aligns the start with;
* ``forget_before(t, i)``: the daemon's memory bound;
* ``export(pg, values, out_dir, datum)``: a frontend's own output files and summary entries.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, ClassVar, Optional, Protocol, Sequence

import gtsam
import numpy as np

from ..core.rejections import Rejections
from ..geo import Datum
from ..graph.pose_graph import PoseGraph
from ..types import Stamped

if TYPE_CHECKING:  # pragma: no cover
    from priors import BuildingPrior

__all__ = ["Frontend", "FrontendContext", "Hints", "HINT_NAMES", "Export", "WorldAnchor", "AnchorFix"]

MotionFn = Callable[[float, float], Optional[gtsam.Pose3]]
MotionManyFn = Callable[[float, Sequence[float]], list]
RotationFn = Callable[[float, float], Optional[gtsam.Rot3]]
AccelFn = Callable[[float, float], Optional[float]]
OrientationFn = Callable[[float], Optional[np.ndarray]]


@dataclass
class Hints:
    """Predictions one frontend can give another; None where nobody offers one."""

    motion: Optional[MotionFn] = None  # body(t0)_T_body(t1)
    motion_many: Optional[MotionManyFn] = None  # body(t0)_T_body(t) for each t of a sorted list
    rotation: Optional[RotationFn] = None  # body(t0)_R_body(t1) from a gyro
    forward_accel: Optional[AccelFn] = None  # mean forward specific force over [t0, t1], m/s^2
    orientation: Optional[OrientationFn] = None  # world_R_body at t (an AHRS), for seeding


HINT_NAMES: tuple[str, ...] = tuple(Hints.__dataclass_fields__)


@dataclass
class FrontendContext:
    """What the driver shares with every frontend: the datum and the maps it was given, typed.

    ``datum`` is set by a prior, a config or the first fix; ``prior`` is a building-line prior the
    CLI or daemon loaded; ``point_map`` a saved map's points (world frame) for scan-to-map
    matching; ``world_anchored`` turns true once the online estimator has tied the graph to the
    world (frontends that match against world-frame maps start then). ``defer_work``: the driver
    publishes each keyframe's pose before it asks for the work a frontend could do later
    (``Frontend.run_deferred``); the daemon sets it so that heavy per-keyframe work (building lines)
    stays off the path from a scan to its pose.
    """

    datum: Optional[Datum] = None
    prior: Optional["BuildingPrior"] = None
    point_map: Optional[np.ndarray] = None
    world_anchored: bool = False
    defer_work: bool = False


@dataclass
class Export:
    """What a frontend adds to a run's output folder: files by name, summary entries, report inputs."""

    files: dict[str, str] = field(default_factory=dict)
    summary: dict[str, Any] = field(default_factory=dict)
    report: dict[str, Any] = field(default_factory=dict)  # e.g. "fixes": (N, 3) ENU array to draw


class AnchorFix(Protocol):
    """One absolute position attached to a keyframe (a GNSS fix)."""

    t: float
    enu: np.ndarray
    cov: np.ndarray
    key_index: Optional[int]
    lever: Optional[np.ndarray]
    factor: Optional[int]
    origin: str


class WorldAnchor(Protocol):
    """A frontend's absolute positions, as the shared initialisation and gate read them."""

    course_min_distance_m: float
    vertical: str  # "full", "weak" or "off": how far the anchor's height is trusted

    def attached(self) -> list: ...

    def initial_alignment(self, pg: PoseGraph, rotate: bool = True) -> Optional[gtsam.Pose3]: ...

    def position_of(self, msg: Stamped, datum: Optional[Datum]) -> Optional[tuple[np.ndarray, float]]: ...

    def gate(self, pg: PoseGraph, values: Optional[gtsam.Values], pose_cov: Callable[[int], Optional[np.ndarray]],
             probability: float, since_factor: int = 0, reason: str = "gated_chi2") -> int: ...


class Frontend(abc.ABC):
    kind: ClassVar[str] = ""  # message kind consumed (Stamped.kind)
    kinds: ClassVar[tuple[str, ...]] = ()  # several kinds; empty means (kind,)
    tag: ClassVar[str] = ""  # sensor tag on the factors it adds
    is_absolute: ClassVar[bool] = False  # ties the graph to the world (GNSS, map)
    needs_nav_states: ClassVar[bool] = False  # wants velocity and bias variables on keyframes
    consumes: ClassVar[tuple[str, ...]] = ()  # hint names (Hints fields) this frontend reads from others
    hint_rank: ClassVar[int] = 100  # among several offers of one hint, the lowest rank is asked first

    def __init__(self, context: FrontendContext) -> None:
        self.context = context
        self.rejections = Rejections()
        self.accepted = 0
        self.hints = Hints()  # what the driver wired from the other frontends' offers

    @abc.abstractmethod
    def push(self, msg: Stamped) -> None:
        """Validate and buffer one message; a bad one is counted in ``rejections``, never raised."""

    def consumed_kinds(self) -> tuple[str, ...]:
        """Message kinds this frontend reads (an instance may widen them from its config)."""
        return tuple(self.kinds) or (self.kind,)

    def offers(self) -> Hints:
        """The predictions this frontend can give others (fields left None: none)."""
        return Hints()

    def keyframe_time(self, msg: Stamped) -> Optional[float]:
        """The time a keyframe made on ``msg`` stands for (a deskewed sweep: its last point); None: no opinion."""
        return None

    def on_keyframe(self, pg: PoseGraph, i: int) -> None:
        """Keyframe i was just added at pg.times[i]; add factors for the interval ending there."""

    def finalize(self, pg: PoseGraph) -> None:
        """The stream ended: attach or reject whatever is still pending."""

    def pending_work(self) -> int:
        """Units of deferred keyframe work waiting (only with ``context.defer_work``)."""
        return 0

    def run_deferred(self, pg: PoseGraph, before: Optional[int] = None) -> bool:
        """Do the oldest unit of deferred work (its factors join the graph's next update), if it belongs to a
        keyframe before ``before`` (None: any); False when there is none."""
        return False

    def after_optimise(self, pg: PoseGraph, values: gtsam.Values, covariances) -> bool:
        """Look at the estimate (e.g. gate outliers); True if the graph changed and needs re-optimising."""
        return False

    def absolute_yaw(self) -> bool:
        """Whether this frontend constrains heading in the world frame by itself."""
        return False

    def world_anchor(self) -> Optional[WorldAnchor]:
        """Absolute positions that tie the start to the world (GNSS); None for relative sensors."""
        return None

    def dense_poses(self, pg: PoseGraph, values: gtsam.Values) -> Optional[tuple[np.ndarray, np.ndarray]]:
        """(times, 4x4 poses) denser than the keyframes (every registered scan), or None."""
        return None

    def forget_before(self, t: float, i_keep: int) -> Optional[int]:
        """Drop history before time ``t`` / keyframe ``i_keep`` that no later factor can use (the daemon's
        memory bound); how many entries went, or None when this frontend keeps nothing that grows."""
        return None

    def export(self, pg: PoseGraph, values: gtsam.Values, out_dir: Path, datum: Optional[Datum]) -> Export:
        """This frontend's own output files (written into ``out_dir``) and summary entries."""
        return Export()

    def stage_ms(self) -> dict[str, float]:
        """Mean milliseconds per call of each of its stages (cheap: the daemon reports it in /metrics)."""
        return {}

    def summary(self) -> dict[str, Any]:
        return {"accepted": self.accepted, "rejected": self.rejections.to_dict()}
