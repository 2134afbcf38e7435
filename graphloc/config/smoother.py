"""The back end: which smoother, its iterations, gating rounds, and the gauge prior."""

from __future__ import annotations

import math

from pydantic import Field

from .base import Section

__all__ = ["SmootherConfig"]


class SmootherConfig(Section):
    """The batch pipeline's Levenberg-Marquardt (the daemon's iSAM2 fixed-lag smoother is tuned in ``online``)."""

    max_iterations: int = Field(100, ge=1)
    relative_error_tol: float = Field(1e-6, gt=0.0)
    gating_rounds: int = Field(2, ge=0, description="optimise, gate GNSS, re-optimise: this many times")
    marginals: bool = True
    prior_sigma_rot: float = Field(1e-3, gt=0.0, description="gauge prior on the first pose when nothing ties the "
                                   "run to the world (odometry frame): rotation sigma, rad")
    prior_sigma_trans: float = Field(1e-3, gt=0.0, description="the same prior's translation sigma, m")
    anchored_prior_sigmas: tuple[float, float, float, float, float, float] = Field(
        (0.5, 0.5, math.pi, 100.0, 100.0, 100.0), description="prior on the first pose once absolute positions "
        "(GNSS) tie the run to the world: roll, pitch, yaw (rad), east, north, up (m); loose, only to keep the "
        "system determined, the fixes hold the world")
    absolute_yaw_prior_sigma: float = Field(0.5, gt=0.0, description="yaw sigma of the first pose's prior when a "
                                            "frontend constrains heading in the world (an AHRS with full orientation)")
    attitude_prior_sigma: float = Field(0.5, gt=0.0, description="roll and pitch sigma of the first pose's prior when "
                                        "an AHRS seeds the start's attitude")
    unanchored_height_sigma: float = Field(0.5, gt=0.0, description="up sigma of the anchored prior when fix altitude "
                                           "is not used (gnss.vertical: off): the start height is the only vertical anchor")
