"""Ground truth: a drive along a path with a speed profile, as smooth 6-DoF poses at any time.

Two steps with one job each:

- :func:`plan_street_route` picks a route on the drivable graph (osmnx/networkx shortest paths
  through seeded waypoints, no U-turns at the joins), a loop back to the start or A to B of the
  requested length, and reports the junctions it crosses and the speed limit along it;
- :class:`Drive` turns any planar path into motion: the path is smoothed and offset into the lane,
  a speed profile respects the speed limit, the lateral-acceleration limit in curves, acceleration
  and braking limits and stops; height, pitch and roll come from the terrain under the four wheels
  (low-passed like a suspension). Poses are cubic splines in arc length and arc length is piecewise
  quadratic in time, so the pose, velocity and acceleration are continuous at any query time: the
  IMU differentiates the same function that the LiDAR samples and the TUM file records.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Optional

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.ndimage import gaussian_filter1d
from scipy.spatial.transform import Rotation

from ..config.sim import RouteConfig

__all__ = ["PlannedPath", "plan_street_route", "Drive"]


@dataclass
class PlannedPath:
    """A planar path (ENU, m) with per-vertex speed limit, the arc lengths of stops, and its origin."""

    xy: np.ndarray
    speed_limit: np.ndarray
    stops_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    closed: bool = False
    nodes: list = field(default_factory=list)
    turnarounds: int = 0


def plan_street_route(streets, cfg: RouteConfig, rng: np.random.Generator) -> PlannedPath:
    """A route of ``cfg.length`` metres on the street graph (``cfg.mode``: ``ab`` or ``loop``).

    Legs are shortest paths to seeded random junctions; a waypoint whose leg would begin by turning
    back on the edge just driven is refused, so the car never makes a U-turn mid-route. ``ab`` is cut
    at exactly the length; ``loop`` closes with the shortest way home once the outbound legs are long
    enough, so its length is the nearest the graph allows (the manifest records the true figure).
    """
    import networkx as nx

    G = streets.graph
    edge_index = {}
    for i, (u, v, k) in enumerate(streets.edge_keys):
        j = edge_index.get((u, v))
        if j is None or len(streets.edge_xy[i]) and _plen(streets.edge_xy[i]) < _plen(streets.edge_xy[j]):
            edge_index[(u, v)] = i
    nodes = sorted(G.nodes)
    junctions = [n for n in nodes if streets.node_degree[n] != 2] or nodes
    start = junctions[int(rng.integers(len(junctions)))]
    target = cfg.length + (0.0 if cfg.mode == "loop" else 4 * cfg.smoothing + 20.0)
    seq = [start]
    total = 0.0
    plen = lambda path: sum(_plen(streets.edge_xy[edge_index[(a, b)]]) for a, b in zip(path[:-1], path[1:]))  # noqa: E731
    failures = 0
    while total < target and failures < 200:
        cur = seq[-1]
        wp = junctions[int(rng.integers(len(junctions)))]
        if wp == cur:
            failures += 1
            continue
        try:
            leg = nx.shortest_path(G, cur, wp, weight="length")
        except nx.NetworkXNoPath:
            failures += 1
            continue
        if len(seq) >= 2 and leg[1] == seq[-2] and streets.node_degree[cur] > 1 and failures < 150:
            failures += 1
            continue
        if cfg.mode == "loop":
            home = nx.shortest_path(G, wp, start, weight="length")
            if total + plen(leg) + plen(home) >= cfg.length or failures >= 150:
                seq += leg[1:] + home[1:]
                total += plen(leg) + plen(home)
                break
        seq += leg[1:]
        total += plen(leg)
    if total <= 0:
        raise ValueError("the street graph has no route: fewer than two connected junctions")
    pts, lim, node_s = [], [], []
    s_acc = 0.0
    n_turns = 0
    for q, (a, b) in enumerate(zip(seq[:-1], seq[1:])):
        i = edge_index[(a, b)]
        xy = streets.edge_xy[i]
        if q > 0 and seq[q - 1] == b:
            # a dead end: turn round on a balloon loop (a turning circle) instead of reversing
            cur = np.vstack(pts)
            loop = turnaround_loop(cur[-1], cur[-1] - cur[-2], cfg.turn_radius)
            pts.append(loop[1:])
            lim.append(np.full(len(loop) - 1, min(streets.speed_limit[i], 15.0 / 3.6)))
            s_acc += _plen(loop)
            n_turns += 1
        node_s.append((a, s_acc))
        s_acc += _plen(xy)
        pts.append(xy if not pts else xy[1:])
        lim.append(np.full(len(xy) if len(pts) == 1 else len(xy) - 1, streets.speed_limit[i]))
    node_s.append((seq[-1], s_acc))
    xy = np.vstack(pts)
    stops = np.array([s for n, s in node_s[1:-1] if streets.node_degree[n] >= 3 and rng.random() < cfg.stop_prob])
    return PlannedPath(xy, np.concatenate(lim), stops, closed=(cfg.mode == "loop"), nodes=seq, turnarounds=n_turns)


def turnaround_loop(p: np.ndarray, heading: np.ndarray, radius: float, step: float = 0.25) -> np.ndarray:
    """A balloon turn at a dead end: right 60 deg, left 300 deg, right 60 deg on circles of ``radius``.

    The three circle centres form an equilateral triangle, so the loop leaves from and returns to
    ``p`` on the same line, heading back: what a car does in a turning circle.
    """
    h0 = float(np.arctan2(heading[1], heading[0]))
    th = np.pi / 3
    kap = np.concatenate([np.full(int(round(radius * th / step)), -1.0 / radius),
                          np.full(int(round(radius * (np.pi + 2 * th) / step)), 1.0 / radius),
                          np.full(int(round(radius * th / step)), -1.0 / radius)])
    ds = np.full(len(kap), step)
    # exact arc lengths so each arc turns exactly its angle
    n1, n2 = int(round(radius * th / step)), int(round(radius * (np.pi + 2 * th) / step))
    ds[:n1] = radius * th / n1
    ds[n1:n1 + n2] = radius * (np.pi + 2 * th) / n2
    ds[n1 + n2:] = radius * th / (len(kap) - n1 - n2)
    yaw = h0 + np.concatenate([[0.0], np.cumsum(kap * ds)])
    mid = 0.5 * (yaw[:-1] + yaw[1:])
    # chord of each small arc: heading at the arc midpoint, length 2 r sin(dphi/2) ~ ds
    xy = np.vstack([[0.0, 0.0], np.cumsum(np.column_stack([np.cos(mid), np.sin(mid)]) * ds[:, None], axis=0)])
    return xy + p


def _plen(xy: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(xy, axis=0), axis=1).sum())


def _resample(xy: np.ndarray, step: float, extra: Optional[np.ndarray] = None):
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-6])
    xy = xy[keep]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    q = np.linspace(0.0, s[-1], max(2, int(np.ceil(s[-1] / step)) + 1))
    out = np.column_stack([np.interp(q, s, xy[:, 0]), np.interp(q, s, xy[:, 1])])
    if extra is None:
        return out, q, s[-1]
    return out, q, s[-1], np.interp(q, s, extra[keep])


class Drive:
    """Smooth 6-DoF ground truth along a planned path over a terrain (``height_fn(xy) -> z``).

    ``half_width_fn(xy)`` (optional) caps the lane offset so the car stays on the carriageway.
    ``length`` cuts the path (A to B of an exact length). Time starts at 0; the simulator adds its
    start clock when writing messages.
    """

    STEP = 0.25  # m between arc-length knots

    def __init__(self, path: PlannedPath, cfg: RouteConfig, height_fn: Callable[[np.ndarray], np.ndarray],
                 half_width_fn: Optional[Callable[[np.ndarray], np.ndarray]] = None, length: Optional[float] = None,
                 start_speed: float = 0.0, end_speed: float = 0.0) -> None:
        self.cfg = cfg
        h = self.STEP
        xy, s_raw, L_raw, vlim = _resample(path.xy, h, path.speed_limit)
        mode = "wrap" if path.closed else "nearest"
        sig = cfg.smoothing / h
        for _ in range(2):
            xy = np.column_stack([gaussian_filter1d(xy[:, k], sig, mode=mode) for k in range(2)])
        if cfg.lane_offset > 0:
            t = np.gradient(xy, axis=0)
            t /= np.linalg.norm(t, axis=1, keepdims=True) + 1e-12
            right = np.column_stack([t[:, 1], -t[:, 0]])
            off = np.full(len(xy), cfg.lane_offset)
            if half_width_fn is not None:
                off = np.clip(np.minimum(off, half_width_fn(xy) - 1.0), 0.0, None)
                off = gaussian_filter1d(off, sig, mode=mode)
            xy = xy + right * off[:, None]
            xy = np.column_stack([gaussian_filter1d(xy[:, k], sig / 2, mode=mode) for k in range(2)])
        xy, s, L, vlim = _resample(xy, h, vlim)
        stops = np.asarray(path.stops_s, dtype=np.float64) * (L / max(L_raw, 1e-9))
        if length is not None:
            if length > L:
                raise ValueError(f"route is {L:.0f} m, shorter than the {length:.0f} m asked for")
            n = int(np.floor(length / h)) + 1
            xy, s, vlim = xy[:n], s[:n], vlim[:n]
            stops = stops[stops < s[-1] - 5.0]
        self.length = float(s[-1])
        self.closed = path.closed and length is None
        bc = "periodic" if self.closed and np.linalg.norm(xy[0] - xy[-1]) < 1e-6 else "not-a-knot"
        if bc == "periodic":
            xy[-1] = xy[0]
        self._sx = CubicSpline(s, xy, axis=0, bc_type=bc)
        d1, d2 = self._sx(s, 1), self._sx(s, 2)
        yaw = np.unwrap(np.arctan2(d1[:, 1], d1[:, 0]))
        kappa = (d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / np.maximum(np.linalg.norm(d1, axis=1) ** 3, 1e-9)
        self.s_knots = s
        self.kappa = kappa
        # height, pitch, roll from the four wheel contacts, low-passed over distance (suspension)
        Lb, W = cfg.wheelbase, cfg.track_width
        c, sn = np.cos(yaw), np.sin(yaw)
        fwd, left = np.column_stack([c, sn]), np.column_stack([-sn, c])
        zs = {}
        for name, a, b in (("fl", Lb / 2, W / 2), ("fr", Lb / 2, -W / 2), ("rl", -Lb / 2, W / 2), ("rr", -Lb / 2, -W / 2)):
            zs[name] = height_fn(xy + a * fwd + b * left)
        z = 0.25 * (zs["fl"] + zs["fr"] + zs["rl"] + zs["rr"])
        pitch = np.arctan2(0.5 * (zs["rl"] + zs["rr"] - zs["fl"] - zs["fr"]), Lb)
        roll = np.arctan2(0.5 * (zs["fl"] + zs["rl"] - zs["fr"] - zs["rr"]), W)
        if cfg.suspension_length > 0:
            sg = cfg.suspension_length / h
            z, pitch, roll = (gaussian_filter1d(a, sg, mode=mode) for a in (z, pitch, roll))
        zbc = bc if bc == "periodic" else "not-a-knot"
        if zbc == "periodic":
            z[-1], pitch[-1], roll[-1] = z[0], pitch[0], roll[0]
        self._sz = CubicSpline(s, np.column_stack([z, pitch, roll]), axis=0, bc_type=zbc)
        # speed profile on the knots
        v = np.minimum(vlim, cfg.max_speed)
        v = np.minimum(v, np.sqrt(cfg.max_lateral_accel / np.maximum(np.abs(kappa), 1e-6)))
        v[0] = min(v[0], start_speed)
        v[-1] = min(v[-1], end_speed)
        stop_idx = np.clip(np.round(stops / h).astype(int), 1, len(s) - 2) if len(stops) else np.zeros(0, int)
        v[stop_idx] = 0.0
        ds = np.diff(s)  # the knots are evenly spaced, a little under STEP
        for i in range(1, len(v)):
            v[i] = min(v[i], np.sqrt(v[i - 1] ** 2 + 2 * cfg.max_accel * ds[i - 1]))
        for i in range(len(v) - 2, -1, -1):
            v[i] = min(v[i], np.sqrt(v[i + 1] ** 2 + 2 * cfg.max_brake * ds[i]))
        if np.any((v[:-1] + v[1:]) <= 0):
            raise ValueError("speed profile stalls: two consecutive knots at zero speed")
        # knot times, with the dwell of each stop inserted as a zero-speed segment
        dt = 2 * ds / (v[:-1] + v[1:])
        seg_s0 = list(s[:-1])
        seg_v0, seg_v1, seg_dt = list(v[:-1]), list(v[1:]), list(dt)
        if cfg.stop_duration_s > 0 and len(stop_idx):
            for j in sorted(stop_idx, reverse=True):
                seg_s0.insert(j, s[j])
                seg_v0.insert(j, 0.0)
                seg_v1.insert(j, 0.0)
                seg_dt.insert(j, cfg.stop_duration_s)
        self._seg_s0 = np.asarray(seg_s0)
        self._seg_v0 = np.asarray(seg_v0)
        self._seg_dt = np.asarray(seg_dt)
        self._seg_a = (np.asarray(seg_v1) - self._seg_v0) / self._seg_dt
        self._seg_t0 = np.concatenate([[0.0], np.cumsum(self._seg_dt)[:-1]])
        self.duration = float(self._seg_t0[-1] + self._seg_dt[-1])
        self.v_knots = v
        self.n_stops = int(len(stop_idx))

    # --- time -> arc length ----------------------------------------------------------------------
    def arc_length(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(s, ds/dt, d2s/dt2) at times ``t`` (s in [0, length])."""
        t = np.clip(np.asarray(t, dtype=np.float64), 0.0, self.duration)
        i = np.clip(np.searchsorted(self._seg_t0, t, side="right") - 1, 0, len(self._seg_t0) - 1)
        tau = t - self._seg_t0[i]
        a = self._seg_a[i]
        sdot = self._seg_v0[i] + a * tau
        s = self._seg_s0[i] + self._seg_v0[i] * tau + 0.5 * a * tau ** 2
        return np.clip(s, 0.0, self.length), sdot, a

    # --- poses -----------------------------------------------------------------------------------
    def poses(self, t: np.ndarray) -> np.ndarray:
        """world_T_body (N, 4, 4) at times ``t`` (seconds from the start of the drive)."""
        s, _, _ = self.arc_length(t)
        xy = self._sx(s)
        d1 = self._sx(s, 1)
        yaw = np.arctan2(d1[:, 1], d1[:, 0])
        zpr = self._sz(s)
        T = np.tile(np.eye(4), (len(s), 1, 1))
        T[:, :3, :3] = Rotation.from_euler("ZYX", np.column_stack([yaw, zpr[:, 1], zpr[:, 2]])).as_matrix()
        T[:, 0, 3], T[:, 1, 3], T[:, 2, 3] = xy[:, 0], xy[:, 1], zpr[:, 0]
        return T

    def sensor_poses(self, t: np.ndarray, body_T_sensor: np.ndarray) -> np.ndarray:
        return self.poses(t) @ body_T_sensor

    def sensor_velocity(self, t: np.ndarray, body_T_sensor: np.ndarray, h: float = 1e-4) -> np.ndarray:
        """World-frame velocity of the sensor origin (lever arm included), by a central difference
        of the (C2) pose function with a step far below any motion time scale."""
        t = np.asarray(t, dtype=np.float64)
        p1 = self.sensor_poses(t + h, body_T_sensor)[:, :3, 3]
        p0 = self.sensor_poses(t - h, body_T_sensor)[:, :3, 3]
        return (p1 - p0) / (2 * h)

    def position_xy(self, s: np.ndarray) -> np.ndarray:
        return self._sx(np.clip(s, 0.0, self.length))
