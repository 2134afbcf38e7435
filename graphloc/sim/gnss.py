"""GNSS fixes with an urban-canyon model driven by the buildings around the antenna.

The receiver is simulated at the pseudorange level, because that is where a canyon does its harm:

- a seeded sky of satellites (elevation uniform in sin(el) above the mask, azimuths drifting
  slowly as real orbits do) is tested for line of sight from the antenna with one ray per satellite
  against the same world mesh the LiDAR sees;
- a satellite in view has a pseudorange error of a Gauss-Markov part (atmosphere, orbit) and white
  noise, both scaled by 1/sin(el); a blocked one is either lost or tracked through a reflection
  (NLOS) with a positive extra path drawn when it goes behind a building (a jump) and held while it
  stays there: twice the distance to the blocking facade times cos(el) (a reflection off a wall
  about as far away) plus an exponential spread;
- the fix is the weighted least-squares solution of the linearised pseudorange equations (east,
  north, up, clock) with elevation weights, so the position error is the real DOP-amplified
  mixture of these errors; with fewer than ``min_satellites`` tracked there is no fix (outage).

The reported covariance is what a receiver can know: DOP times the larger of the nominal sigma
and the post-fit residual sigma. NLOS biases are partly absorbed by the clock and the solution, so
the covariance is optimistic exactly where a real receiver's is. The sky-view factor (open fraction
of the hemisphere, solid-angle weighted) is reported per epoch for analysis and outage placement.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..config.sim import GnssConfig

__all__ = ["GnssData", "Sky", "simulate_gnss", "sky_view_factor"]


@dataclass
class Sky:
    """Satellite directions: elevation (rad), azimuth at t=0 (rad, from north clockwise), drift rad/s."""

    elevation: np.ndarray
    azimuth0: np.ndarray
    drift: np.ndarray

    @classmethod
    def random(cls, cfg: GnssConfig, rng: np.random.Generator) -> "Sky":
        n = cfg.n_satellites
        smin = np.sin(np.radians(cfg.elevation_mask_deg))
        el = np.arcsin(rng.uniform(smin, 1.0, n))
        az = rng.uniform(0, 2 * np.pi, n)
        drift = np.radians(rng.uniform(-0.5, 0.5, n)) / 60.0  # ~0.5 deg per minute
        return cls(el, az, drift)

    def unit_vectors(self, t: float) -> np.ndarray:
        """ENU unit vectors from the receiver to each satellite at time t."""
        az = self.azimuth0 + self.drift * t
        ce = np.cos(self.elevation)
        return np.column_stack([ce * np.sin(az), ce * np.cos(az), np.sin(self.elevation)])


@dataclass
class GnssData:
    t: np.ndarray
    enu: np.ndarray  # (N, 3) reported antenna position (NaN where no fix)
    cov: np.ndarray  # (N, 3, 3) reported ENU covariance
    truth: np.ndarray  # (N, 3) true antenna position
    fix: np.ndarray  # bool
    reason: np.ndarray  # "" | "too few satellites" | "denied (configured outage)"
    n_los: np.ndarray
    n_nlos: np.ndarray
    sky_view: np.ndarray  # open-sky fraction at the antenna, 0..1


def _hemisphere(cfg: GnssConfig) -> tuple[np.ndarray, np.ndarray]:
    el = np.radians(np.linspace(cfg.elevation_mask_deg, 90.0, cfg.sky_elevations + 1)[:-1]
                    + 0.5 * (90.0 - cfg.elevation_mask_deg) / cfg.sky_elevations)
    az = np.linspace(0, 2 * np.pi, cfg.sky_azimuths, endpoint=False)
    E, A = np.meshgrid(el, az, indexing="ij")
    d = np.column_stack([(np.cos(E) * np.sin(A)).ravel(), (np.cos(E) * np.cos(A)).ravel(), np.sin(E).ravel()])
    w = np.cos(E).ravel()
    return d, w / w.sum()


def sky_view_factor(world, points: np.ndarray, cfg: GnssConfig) -> np.ndarray:
    """Open-sky fraction above the mask at each point (N, 3), one ray cast for all points."""
    d, w = _hemisphere(cfg)
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if world is None or not len(pts):
        return np.ones(len(pts))
    occ = world.occluded(np.repeat(pts, len(d), axis=0), np.tile(d, (len(pts), 1))).reshape(len(pts), len(d))
    return 1.0 - occ.astype(np.float64) @ w


def simulate_gnss(world, antenna_fn, duration: float, cfg: GnssConfig, rng: np.random.Generator,
                  denied_fn=None) -> GnssData:
    """Fixes at ``cfg.rate_hz`` for ``antenna_fn(times) -> (N, 3)`` true antenna positions.

    ``denied_fn(times) -> bool`` marks epochs inside a configured outage.
    """
    dt = 1.0 / cfg.rate_hz
    t = np.arange(0.0, duration, dt)
    n = len(t)
    truth = antenna_fn(t)
    sky = Sky.random(cfg, rng)
    ns = len(sky.elevation)
    # line of sight for every epoch and satellite, one cast
    U = np.stack([sky.unit_vectors(ti) for ti in t])  # (n, ns, 3)
    if world is not None:
        d_block = world.cast(np.repeat(truth, ns, axis=0), U.reshape(-1, 3)).t.reshape(n, ns)
    else:
        d_block = np.full((n, ns), np.inf)
    blocked = np.isfinite(d_block)
    svf = sky_view_factor(world, truth, cfg)
    sig0 = np.sqrt(cfg.pseudorange_sigma ** 2 + cfg.pseudorange_gm_sigma ** 2)
    phi = np.exp(-dt / cfg.pseudorange_gm_tau_s)
    gm = np.zeros((n, ns))
    g = rng.standard_normal(ns) * cfg.pseudorange_gm_sigma
    drive_noise = rng.standard_normal((n, ns)) * cfg.pseudorange_gm_sigma * np.sqrt(1 - phi ** 2)
    for k in range(n):
        gm[k] = g
        g = phi * g + drive_noise[k]
    white = rng.standard_normal((n, ns)) * cfg.pseudorange_sigma
    recv_draw = rng.random((n, ns))
    # extra path of a reflection off a facade about as far as the blocker: 2 d cos(el), plus a spread
    geo = 2.0 * np.where(blocked, d_block, 0.0) * np.cos(sky.elevation)[None, :]
    bias_draw = geo + (rng.exponential(cfg.nlos_bias_mean, (n, ns)) if cfg.nlos_bias_mean > 0 else 0.0)
    inv_sin = 1.0 / np.sin(sky.elevation)
    enu = np.full((n, 3), np.nan)
    cov = np.full((n, 3, 3), np.nan)
    fix = np.zeros(n, bool)
    reason = np.full(n, "", dtype=object)
    n_los = (~blocked).sum(axis=1)
    n_nlos = np.zeros(n, int)
    denied = denied_fn(t) if denied_fn is not None else np.zeros(n, bool)
    prev_blocked = np.zeros(ns, bool)
    bias = np.zeros(ns)  # > 0: tracked through a reflection with this extra path; -1: lost
    for k in range(n):
        b = blocked[k]
        # a satellite that goes behind a building is tracked via a reflection or lost, decided once
        start = b & ~prev_blocked
        bias = np.where(start, np.where(recv_draw[k] < cfg.nlos_receive_prob, bias_draw[k], -1.0), bias)
        bias = np.where(b, bias, 0.0)
        prev_blocked = b
        tracked_nlos = b & (bias > 0)
        use = ~b | tracked_nlos
        n_nlos[k] = int(tracked_nlos.sum())
        if denied[k]:
            reason[k] = "denied (configured outage)"
            continue
        if use.sum() < cfg.min_satellites:
            reason[k] = "too few satellites"
            continue
        u = U[k, use]
        err = (gm[k, use] + white[k, use]) * inv_sin[use] + np.where(tracked_nlos[use], bias[use], 0.0)
        G = np.column_stack([-u, np.ones(len(u))])
        w = np.sin(sky.elevation[use]) ** 2
        GtW = G.T * w
        Q = np.linalg.inv(GtW @ G)
        dx = Q @ (GtW @ err)
        # rho = |sat - p| + clock, d rho / d p = -u: an error err makes the solution move by dx[:3]
        res = err - G @ dx
        dof = len(u) - 4
        s2 = float(res @ (w * res)) / dof if dof > 0 else sig0 ** 2
        enu[k] = truth[k] + dx[:3]
        cov[k] = max(sig0 ** 2, s2) * Q[:3, :3]
        fix[k] = True
    return GnssData(t, enu, cov, truth, fix, reason, n_los, n_nlos, svf)
