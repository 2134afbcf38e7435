"""The live map page: one self-contained HTML file (inline JS, canvas), no tiles, no network but /live and /map.

It draws the prior's building outlines, the published trajectory, the current pose with its
2-sigma position ellipse (the pose covariance's translation block is in the body frame, so it is
rotated by the pose before drawing) and the rejection counters, polling the daemon 4 times a second.
"""

from __future__ import annotations

import json
from importlib import resources
from typing import Optional

__all__ = ["live_page_html"]


def live_page_html(token: Optional[str] = None) -> str:
    html = resources.files("graphloc.online").joinpath("static/live.html").read_text(encoding="utf-8")
    return html.replace("__TOKEN__", json.dumps(token or ""))
