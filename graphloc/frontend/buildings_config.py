"""Config of the OSM building-line frontend (virtual 2D scan, RDP lines, matching, factors)."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict


class BuildingLinesConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)

    enabled: bool = True
