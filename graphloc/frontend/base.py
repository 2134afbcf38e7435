"""What every frontend is: it takes messages of one kind and, when a keyframe is made, adds factors.

Frontends know nothing of each other nor of files (DESIGN.md). The driver (offline pipeline or
daemon) pushes time-ordered messages, asks motion frontends for a prediction to seed the new
pose, then lets every frontend add its factors for the interval that just closed.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field
from typing import Any, ClassVar, Optional

import gtsam

from ..geo import Datum
from ..graph.pose_graph import PoseGraph
from ..io.errors import Rejections
from ..types import Stamped

__all__ = ["Frontend", "FrontendContext"]


@dataclass
class FrontendContext:
    """What frontends share through the driver: the datum (set by a prior, a config or the first fix)."""

    datum: Optional[Datum] = None
    extras: dict[str, Any] = field(default_factory=dict)


class Frontend(abc.ABC):
    kind: ClassVar[str] = ""  # message kind consumed (Stamped.kind)
    kinds: ClassVar[tuple[str, ...]] = ()  # several kinds; empty means (kind,)
    tag: ClassVar[str] = ""  # sensor tag on the factors it adds
    is_motion_source: ClassVar[bool] = False  # can predict relative motion between two times
    is_absolute: ClassVar[bool] = False  # ties the graph to the world (GNSS, map)
    needs_nav_states: ClassVar[bool] = False  # wants velocity and bias variables on keyframes

    def __init__(self, context: FrontendContext) -> None:
        self.context = context
        self.rejections = Rejections()
        self.accepted = 0

    @abc.abstractmethod
    def push(self, msg: Stamped) -> None:
        """Validate and buffer one message; a bad one is counted in ``rejections``, never raised."""

    def consumed_kinds(self) -> tuple[str, ...]:
        """Message kinds this frontend reads (an instance may widen them from its config)."""
        return tuple(self.kinds) or (self.kind,)

    def keyframe_time(self, msg: Stamped) -> float:
        """The time a keyframe made on ``msg`` stands for (a deskewed sweep stands for its middle)."""
        return msg.t

    def predict(self, t0: float, t1: float) -> Optional[gtsam.Pose3]:
        """Body motion body(t0)_T_body(t1), or None when this frontend cannot tell."""
        return None

    def on_keyframe(self, pg: PoseGraph, i: int) -> None:
        """Keyframe i was just added at pg.times[i]; add factors for the interval ending there."""

    def finalize(self, pg: PoseGraph) -> None:
        """The stream ended: attach or reject whatever is still pending."""

    def after_optimise(self, pg: PoseGraph, values: gtsam.Values, covariances) -> bool:
        """Look at the estimate (e.g. gate outliers); True if the graph changed and needs re-optimising."""
        return False

    def absolute_yaw(self) -> bool:
        """Whether this frontend constrains heading in the world frame by itself."""
        return False

    def summary(self) -> dict[str, Any]:
        return {"accepted": self.accepted, "rejected": self.rejections.to_dict()}
