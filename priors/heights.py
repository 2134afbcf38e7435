"""Building heights from OSM tags, each with the source it came from.

Order (first that parses wins): ``height`` (metres; ``m``, ``ft``/``'`` units accepted), then
``building:levels`` x metres-per-level, then the tallest ``building:part`` inside the building,
then a configurable default. The source is recorded per building so a consumer can trust a
measured height more than a guessed one. Unparseable tags are counted, not silently ignored.
"""

from __future__ import annotations

import re
from typing import Optional

from graphloc.core.rejections import Rejections

__all__ = ["HEIGHT_SOURCES", "parse_height", "parse_levels", "tag_height"]

#: Codes stored in the prior file (index = code).
HEIGHT_SOURCES = ("height", "building:levels", "building:part", "default")

_NUM = re.compile(r"^\s*([0-9]+(?:[.,][0-9]+)?)\s*(m|meters?|metres?|ft|feet|')?\s*$", re.IGNORECASE)
_FEET = 0.3048


def parse_height(text: str) -> Optional[float]:
    """'12', '12.5 m', '40 ft', "40'" -> metres; None where it is not a positive length."""
    m = _NUM.match(text)
    if m is None:
        return None
    value = float(m.group(1).replace(",", "."))
    unit = (m.group(2) or "m").lower()
    if unit in ("ft", "feet", "'"):
        value *= _FEET
    return value if value > 0 else None


def parse_levels(text: str) -> Optional[float]:
    """'3' or '2.5' (half storeys occur) -> levels; None where not a positive number."""
    try:
        v = float(text.strip().replace(",", "."))
    except ValueError:
        return None
    return v if v > 0 else None


def tag_height(
    tags: dict[str, str], level_height: float, notes: Rejections, where: str
) -> tuple[Optional[float], Optional[str]]:
    """(height m, source) from one element's own tags, or (None, None) if it has none usable."""
    if "height" in tags:
        h = parse_height(tags["height"])
        if h is not None:
            return h, "height"
        notes.add("unparseable height tag (ignored)", f"{where}: height={tags['height']!r}")
    if "building:levels" in tags:
        lv = parse_levels(tags["building:levels"])
        if lv is not None:
            return lv * level_height, "building:levels"
        notes.add("unparseable building:levels tag (ignored)", f"{where}: building:levels={tags['building:levels']!r}")
    return None, None
