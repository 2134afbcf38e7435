"""Formula Student cone tracks: layout CSV, 3D cone models and the track centre line.

Layout files (eufs_sim / FSDS): ``tag,x,y,direction,x_variance,y_variance,xy_covariance`` with tags
blue, yellow, orange, big_orange, car_start (the start pose, ``direction`` its heading) and midpoint;
the header may be missing (FSDS) or repeated inside the file (eufs ``track_created.csv``: two layouts
concatenated), and a repeated header row is skipped and counted. A bad number is a LogReadError that
names the line and field.

Cones (FSG rules, D 8.1): small cones 228 x 228 mm base, 325 mm high: blue with a white stripe,
yellow with a black stripe, orange with a white stripe; big orange cones 285 x 285 mm, 505 mm high with
two white stripes. Stripes are separate materials, so a LiDAR sees the intensity pattern by which
cone colour is classified (bright-dark-bright on blue, dark band on yellow).
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np
import shapely
from scipy.ndimage import gaussian_filter1d
from scipy.spatial import cKDTree

from ..core.rejections import LogReadError, Rejections
from .meshes import Mesh, banded_frustum, box, material

__all__ = ["ConeLayout", "CONE_MODELS", "read_layout", "cone_meshes", "centre_line"]

CONE_TAGS = ("blue", "yellow", "orange", "big_orange")


@dataclass(frozen=True)
class ConeModel:
    base: float  # square base side, m
    height: float
    body: str
    stripes: tuple[tuple[float, float, str], ...]  # (from, to) as height fractions, material


CONE_MODELS = {
    "blue": ConeModel(0.228, 0.325, "cone_blue", ((0.40, 0.62, "stripe_white"),)),
    "yellow": ConeModel(0.228, 0.325, "cone_yellow", ((0.40, 0.62, "stripe_black"),)),
    "orange": ConeModel(0.228, 0.325, "cone_orange", ((0.40, 0.62, "stripe_white"),)),
    "big_orange": ConeModel(0.285, 0.505, "cone_orange", ((0.33, 0.47, "stripe_white"), (0.60, 0.74, "stripe_white"))),
}


@dataclass
class ConeLayout:
    tags: np.ndarray  # (N,) str
    xy: np.ndarray  # (N, 2) m
    start: Optional[tuple[float, float, float]]  # x, y, heading
    source: str
    rejections: Rejections = field(default_factory=Rejections)

    def of(self, tag: str) -> np.ndarray:
        return self.xy[self.tags == tag]


def read_layout(path: Path | str) -> ConeLayout:
    path = Path(path)
    if not path.is_file():
        raise LogReadError(path, "no such layout file")
    rej = Rejections()
    tags, xy, start = [], [], None
    with path.open(newline="") as fh:
        for lineno, row in enumerate(csv.reader(fh), start=1):
            if not row or not "".join(row).strip():
                continue
            tag = row[0].strip()
            if tag == "tag":
                if lineno > 1:
                    rej.add("repeated header row (skipped)", f"line {lineno}")
                continue
            if len(row) < 3:
                raise LogReadError(path, f"{len(row)} columns, need at least tag,x,y", record=f"line {lineno}")
            try:
                x, y = float(row[1]), float(row[2])
            except ValueError:
                raise LogReadError(path, f"not a number: {row[1]!r}, {row[2]!r}", record=f"line {lineno}", field="x,y") from None
            if not (np.isfinite(x) and np.isfinite(y)):
                raise LogReadError(path, "non-finite coordinate", record=f"line {lineno}", field="x,y")
            if tag == "car_start":
                try:
                    heading = float(row[3]) if len(row) > 3 and row[3].strip() else 0.0
                except ValueError:
                    raise LogReadError(path, f"not a number: {row[3]!r}", record=f"line {lineno}", field="direction") from None
                if start is None:
                    start = (x, y, heading)
                else:
                    rej.add("second car_start row (ignored)", f"line {lineno}")
                continue
            if tag not in CONE_TAGS:
                rej.add(f"tag {tag!r} is not a cone (skipped)", f"line {lineno}")
                continue
            tags.append(tag)
            xy.append((x, y))
    if not tags:
        raise LogReadError(path, "no cones in the layout", field="tag")
    return ConeLayout(np.asarray(tags), np.asarray(xy, dtype=np.float64), start, str(path), rej)


CONE_SIDES = 64  # facets of a cone body: round to 0.06 mm at the 2D scan height (16 facets: 1.0 mm)


def cone_meshes(layout: ConeLayout, height_fn, first_obj: int = 1, sides: int = CONE_SIDES) -> list[Mesh]:
    """One banded frustum on a square base plate per cone, standing on the ground.

    Why 64 facets: an FSG cone is round, and a polygon with its vertices on the body radius has its
    faces inside it: beams spread evenly across a small cone at the RPLidar's height (r = 55 mm) hit
    it 1.0 mm late with 16 facets, 0.06 mm with 64 (tests/test_sim_track.py).
    Every detector takes the cone as round, so with 16 facets every cone came out 0.9 mm beyond its
    true centre (noise-free re-cast of the FSDS_Training 2D sweeps, flat over 2-9 m), and that constant
    radial offset expanded the SLAM map by 3e-4 (FSDS_Training, 2D, 3 laps: 3.4e-4 -> 0.4e-4 with the
    0.9 mm taken out of the same detections).
    """
    out = []
    z = height_fn(layout.xy)
    for i, (tag, (x, y), zi) in enumerate(zip(layout.tags, layout.xy, z)):
        m = CONE_MODELS[str(tag)]
        plate = 0.02
        oid = first_obj + i
        c = np.array([x, y, zi])
        out.append(box(c, (m.base, m.base, plate), 0.0, material(m.body), oid))
        bands = [(a, b, material(s)) for a, b, s in m.stripes]
        out.append(banded_frustum(c + [0, 0, plate], 0.42 * m.base, 0.08 * m.base, m.height - plate, bands,
                                  material(m.body), oid, sides=sides))
    return out


def _order_loop(pts: np.ndarray, start_xy: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """Order boundary cones into a loop by nearest-neighbour chaining, beginning near the start and
    stepping first in the direction of travel."""
    n = len(pts)
    tree = cKDTree(pts)
    i0 = int(tree.query(start_xy)[1])
    order = [i0]
    used = np.zeros(n, bool)
    used[i0] = True
    d = heading
    for _ in range(n - 1):
        cur = pts[order[-1]]
        cand = np.where(~used)[0]
        vec = pts[cand] - cur
        dist = np.linalg.norm(vec, axis=1)
        # prefer cones ahead (no doubling back along the same boundary)
        cosang = (vec @ d) / np.maximum(dist, 1e-9)
        score = dist * np.where(cosang > -0.3, 1.0, 3.0)
        j = cand[int(np.argmin(score))]
        step = pts[j] - cur
        d = step / max(np.linalg.norm(step), 1e-9)
        order.append(j)
        used[j] = True
    return pts[order]


def centre_line(layout: ConeLayout, spacing: float = 0.5, smoothing: float = 1.5) -> np.ndarray:
    """Closed centre line (M, 2), the midpoint between the blue and yellow boundaries, in the
    direction of travel (blue on the left), starting nearest the car_start pose."""
    blue, yellow = layout.of("blue"), layout.of("yellow")
    if len(blue) < 3 or len(yellow) < 3:
        raise LogReadError(layout.source, f"need at least 3 blue and 3 yellow cones for a closed track, "
                                          f"got {len(blue)} blue and {len(yellow)} yellow", field="tag")
    if layout.start is not None:
        sx, sy, hd = layout.start
        start = np.array([sx, sy])
        heading = np.array([np.cos(hd), np.sin(hd)])
    else:
        start = 0.5 * (blue[0] + yellow[cKDTree(yellow).query(blue[0])[1]])
        heading = np.array([1.0, 0.0])
    ob, oy = _order_loop(blue, start, heading), _order_loop(yellow, start, heading)
    for name, o in (("blue", ob), ("yellow", oy)):
        # a closed boundary returns to its first cone within a few cone spacings (a skidpad's figure eight,
        # chained nearest-first, within six); a strip (acceleration, a straight) ends its whole length away,
        # and laps of it would drive through its cones
        step = np.linalg.norm(np.diff(o, axis=0), axis=1)
        close = float(np.linalg.norm(o[-1] - o[0]))
        if close > 8.0 * float(np.median(step)) + 2.0:
            raise LogReadError(layout.source, f"an open layout, not a closed track: its {name} boundary ends "
                                              f"{close:.1f} m from where it starts (cone spacing "
                                              f"{float(np.median(step)):.1f} m); laps need a loop", field="tag")
    bl = shapely.LinearRing(ob)
    yl = shapely.LinearRing(oy)
    n = max(50, int(bl.length / spacing))
    pb = np.array([bl.interpolate(f, normalized=True).coords[0] for f in np.linspace(0, 1, n, endpoint=False)])
    py = np.array([yl.interpolate(yl.project(shapely.Point(p))).coords[0] for p in pb])
    mid = 0.5 * (pb + py)
    sig = smoothing / spacing
    mid = np.column_stack([gaussian_filter1d(mid[:, k], sig, mode="wrap") for k in range(2)])
    # direction: blue on the left of travel
    t = np.roll(mid, -1, axis=0) - mid
    left = np.column_stack([-t[:, 1], t[:, 0]])
    if np.mean(np.einsum("ij,ij->i", left, pb - mid)) < 0:
        mid = mid[::-1]
    i0 = int(np.argmin(np.linalg.norm(mid - start, axis=1)))
    mid = np.roll(mid, -i0, axis=0)
    return np.vstack([mid, mid[:1]])
