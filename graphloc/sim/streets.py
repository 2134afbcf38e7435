"""The drivable street graph in the local ENU frame: centre lines, carriageway widths, speed limits.

Widths come from OSM ``width`` or ``lanes`` (3.25 m a lane) and else from the road class; speed
limits from ``maxspeed`` (km/h, or mph when it says so) and else from the class. The centre lines are
densified into points with a KD-tree so the terrain can ask "how far from the nearest crown, and how
wide is that road" for a million ground vertices in one vectorised query.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np
import shapely
from scipy.spatial import cKDTree

from ..geo import Datum

__all__ = ["StreetNetwork", "CLASS_WIDTH", "CLASS_SPEED_KMH"]

#: carriageway width (m) by highway class when OSM gives neither width nor lanes.
CLASS_WIDTH = {"motorway": 11.0, "trunk": 10.0, "primary": 9.0, "secondary": 8.0, "tertiary": 7.0,
               "unclassified": 6.0, "residential": 6.0, "living_street": 5.0, "service": 4.5, "road": 6.0}
#: urban default speed (km/h) by class when there is no maxspeed tag.
CLASS_SPEED_KMH = {"motorway": 80.0, "trunk": 70.0, "primary": 50.0, "secondary": 50.0, "tertiary": 50.0,
                   "unclassified": 40.0, "residential": 40.0, "living_street": 10.0, "service": 20.0, "road": 30.0}
_NUM = re.compile(r"([0-9]+(?:\.[0-9]+)?)")


def _first(v):
    return v[0] if isinstance(v, (list, tuple)) and v else v


def _road_class(hw) -> str:
    hw = str(_first(hw) or "road")
    base = hw[: -len("_link")] if hw.endswith("_link") else hw
    return base if base in CLASS_WIDTH else "road"


def _parse_width(d: dict, cls: str) -> float:
    w = _first(d.get("width"))
    if w is not None:
        m = _NUM.search(str(w))
        if m and 2.0 <= float(m.group(1)) <= 40.0:
            return float(m.group(1))
    lanes = _first(d.get("lanes"))
    if lanes is not None:
        m = _NUM.search(str(lanes))
        if m and 1 <= float(m.group(1)) <= 10:
            n = float(m.group(1))
            # one-way lanes counts are per carriageway, lanes on two-way roads are the total
            return max(3.25 * n, 3.5)
    return CLASS_WIDTH[cls]


def _parse_speed(d: dict, cls: str) -> float:
    s = _first(d.get("maxspeed"))
    if s is not None:
        m = _NUM.search(str(s))
        if m:
            v = float(m.group(1))
            if "mph" in str(s):
                v *= 1.609344
            if 5 <= v <= 150:
                return v / 3.6
    return CLASS_SPEED_KMH[cls] / 3.6


@dataclass
class StreetNetwork:
    """Edges of the drivable graph in ENU with width and speed; built by :meth:`from_graph`."""

    graph: object  # networkx MultiDiGraph (osmnx, lon/lat)
    datum: Datum
    edge_keys: list[tuple]  # (u, v, k)
    edge_xy: list[np.ndarray]  # ENU polyline per edge, oriented u -> v
    half_width: np.ndarray
    speed_limit: np.ndarray  # m/s
    node_xy: dict
    node_degree: dict  # undirected degree: junctions have >= 3

    @classmethod
    def from_graph(cls, G, datum: Datum) -> "StreetNetwork":
        node_xy = {}
        ids = list(G.nodes)
        lon = np.array([G.nodes[n]["x"] for n in ids])
        lat = np.array([G.nodes[n]["y"] for n in ids])
        enu = datum.to_enu(lat, lon)
        for n, p in zip(ids, enu):
            node_xy[n] = p[:2]
        keys, polys, hw, sp = [], [], [], []
        for u, v, k, d in G.edges(keys=True, data=True):
            if "geometry" in d:
                c = np.asarray(d["geometry"].coords)
                xy = datum.to_enu(c[:, 1], c[:, 0])[:, :2]
                if np.linalg.norm(xy[0] - node_xy[u]) > np.linalg.norm(xy[-1] - node_xy[u]):
                    xy = xy[::-1]
            else:
                xy = np.vstack([node_xy[u], node_xy[v]])
            cls_ = _road_class(d.get("highway"))
            keys.append((u, v, k))
            polys.append(xy)
            hw.append(0.5 * _parse_width(d, cls_))
            sp.append(_parse_speed(d, cls_))
        und = G.to_undirected(as_view=True)
        deg = {n: len(set(und.neighbors(n)) - {n}) for n in G.nodes}
        return cls(G, datum, keys, polys, np.asarray(hw), np.asarray(sp), node_xy, deg)

    def __post_init__(self) -> None:
        pts, owner = [], []
        for i, xy in enumerate(self.edge_xy):
            d = _densify(xy, 0.5)
            pts.append(d)
            owner.append(np.full(len(d), i))
        self._pts = np.vstack(pts) if pts else np.zeros((0, 2))
        self._owner = np.concatenate(owner) if owner else np.zeros(0, int)
        self._tree = cKDTree(self._pts)

    def nearest(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distance (m) to the nearest centre line and that road's half width, for points (N, 2)."""
        d, i = self._tree.query(np.asarray(xy)[:, :2], k=1, workers=-1)
        return d, self.half_width[self._owner[i]]

    def road_polygon(self):
        """Union of all carriageways (centre lines buffered by their half width)."""
        lines = [shapely.buffer(shapely.LineString(xy), hw, cap_style="round") for xy, hw in zip(self.edge_xy, self.half_width)]
        return shapely.union_all(lines)

    def bounds(self) -> tuple[float, float, float, float]:
        return (*self._pts.min(axis=0), *self._pts.max(axis=0))


def _densify(xy: np.ndarray, step: float) -> np.ndarray:
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 0:
        return xy[:1]
    q = np.linspace(0, s[-1], max(2, int(np.ceil(s[-1] / step)) + 1))
    return np.column_stack([np.interp(q, s, xy[:, 0]), np.interp(q, s, xy[:, 1])])
