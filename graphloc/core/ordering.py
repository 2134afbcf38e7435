"""The one time-ordering rule: per stream, a stamp must be later than the last one accepted.

Readers (per topic, per data folder, per NMEA epoch), frontends and the drivers' TimeOrderGuard
all ask this: an earlier stamp is ``time_backwards``, an equal one ``duplicate_stamp``.
"""

from __future__ import annotations

from typing import Hashable, Optional

__all__ = ["StampOrder", "TIME_BACKWARDS", "DUPLICATE_STAMP"]

TIME_BACKWARDS = "time_backwards"
DUPLICATE_STAMP = "duplicate_stamp"


class StampOrder:
    """Last accepted stamp per stream key; ``check`` says why a new one is out of order, or accepts it."""

    def __init__(self) -> None:
        self._last: dict[Hashable, float] = {}

    def check(self, t: float, key: Hashable = None) -> Optional[str]:
        """None (and ``t`` becomes the stream's last) when ``t`` is later; else the rejection reason."""
        last = self._last.get(key)
        if last is not None:
            if t < last:
                return TIME_BACKWARDS
            if t == last:
                return DUPLICATE_STAMP
        self._last[key] = t
        return None

    def last(self, key: Hashable = None) -> Optional[float]:
        return self._last.get(key)
