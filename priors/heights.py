"""Building heights from OSM tags, each with the source it came from.

Order (first that parses wins): ``height`` (metres; ``m``, ``ft``/``'`` units accepted), then
``building:levels`` x metres-per-level, then the tallest ``building:part`` inside the building,
then a configurable default. The source is recorded per building so a consumer can trust a
measured height more than a guessed one. Unparseable tags are counted, not silently ignored.

Implausible tags are counted and ignored too (the next source in the order is used, in the end
the default): a mistyped ``building:levels=1e9`` would otherwise make a 3e9 m wall that every
virtual scan and line-of-sight ray hits. The bounds are above the tallest building there is, the
Burj Khalifa in Dubai: 828 m and 163 floors above ground (CTBUH Skyscraper Center). So a height
over :data:`MAX_HEIGHT_M` = 1000 m or more than :data:`MAX_LEVELS` = 200 levels is a tagging error,
never a building.
"""

from __future__ import annotations

import math
import re
from typing import Optional

from graphloc.core.rejections import Rejections

__all__ = ["HEIGHT_SOURCES", "MAX_HEIGHT_M", "MAX_LEVELS", "parse_height", "parse_levels", "tag_height"]

#: Codes stored in the prior file (index = code).
HEIGHT_SOURCES = ("height", "building:levels", "building:part", "default")

#: Upper bounds of a plausible tag (see the module doc: above the Burj Khalifa's 828 m and 163 floors).
MAX_HEIGHT_M = 1000.0
MAX_LEVELS = 200.0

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
    """'3' or '2.5' (half storeys occur) -> levels; None where not a finite positive number ('inf', 'nan')."""
    try:
        v = float(text.strip().replace(",", "."))
    except ValueError:
        return None
    return v if math.isfinite(v) and v > 0 else None


def tag_height(
    tags: dict[str, str], level_height: float, notes: Rejections, where: str,
    max_height: float = MAX_HEIGHT_M, max_levels: float = MAX_LEVELS,
) -> tuple[Optional[float], Optional[str]]:
    """(height m, source) from one element's own tags, or (None, None) if it has none usable.

    A tag that does not parse, or states more than ``max_height`` metres or ``max_levels`` levels, is
    counted in ``notes`` with its value and skipped, so the caller falls back to the next source."""
    if "height" in tags:
        h = parse_height(tags["height"])
        if h is not None and h <= max_height:
            return h, "height"
        if h is None:
            notes.add("unparseable height tag (ignored)", f"{where}: height={tags['height']!r}")
        else:
            notes.add(f"implausible height tag > {max_height:g} m (ignored)", f"{where}: height={tags['height']!r}")
    if "building:levels" in tags:
        lv = parse_levels(tags["building:levels"])
        if lv is not None and lv <= max_levels:
            return lv * level_height, "building:levels"
        if lv is None:
            notes.add("unparseable building:levels tag (ignored)", f"{where}: building:levels={tags['building:levels']!r}")
        else:
            notes.add(f"implausible building:levels tag > {max_levels:g} (ignored)",
                      f"{where}: building:levels={tags['building:levels']!r}")
    return None, None
