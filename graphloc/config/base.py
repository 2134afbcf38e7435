"""What every config section shares: unknown keys and bad values are errors that name the field."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict

__all__ = ["Section", "Vec3", "RobustName"]


class Section(BaseModel):
    """A config section: a user's file names only what differs; a typo, a NaN or an infinity is an error that
    names the field, never a silent default or a run that goes wrong an hour later."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True, allow_inf_nan=False, validate_default=True)


Vec3 = tuple[float, float, float]
RobustName = Literal["none", "huber", "cauchy", "tukey", "dcs", "geman_mcclure"]
