"""How an estimate is compared with a reference trajectory."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from .base import Section

__all__ = ["EvalConfig"]


class EvalConfig(Section):
    align: Literal["se3", "sim3", "none"] = "se3"
    max_dt_s: float = Field(0.01, gt=0.0, description="time tolerance when pairing estimate and reference poses")
    rpe_delta: float = Field(1.0, gt=0.0)
    rpe_unit: Literal["frames", "m"] = "frames"
