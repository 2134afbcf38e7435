"""Config of the landmark frontend (cones, trees): detection, colour, association, SLAM or localization."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict


class LandmarkConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)

    enabled: bool = True
