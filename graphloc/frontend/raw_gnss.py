"""Raw GNSS, tightly coupled: each satellite's pseudorange and Doppler in the graph, the map saying which are seen.

Why below the fix: a receiver's fix in a street canyon mixes its NLOS satellites into metres of error
for minutes, and with two or three satellites in sight it gives no fix at all. Here each epoch is
screened per satellite (``rawgnss.screening``: no ephemeris, weak, kilometres off the epoch's
consensus, below the mask: each counted), each satellite is tested for line of sight (rays through
the prior's extruded buildings; C/N0 and elevation where there is no prior), and the epoch becomes
one pseudorange factor and one Doppler factor over its satellites (``rawgnss.factors``), with a
clock-bias variable per constellation and epoch tied by a random walk around the clock drift.

The map test first runs from the epoch's own single-epoch solution (all there is before the graph);
after each batch optimisation it runs again from the estimated antenna (``after_optimise``), and an
epoch whose decisions changed gets its factors rebuilt: in a canyon the epoch's own solution is what
its NLOS satellites pull off, the fused estimate is not.

Every decision is kept per satellite and written by ``export()`` (``raw_gnss_satellites.csv``) with
a sky plot of the last epoch against the buildings' skyline when there is a prior. The shared
initialisation reads the epochs' own solutions as its anchor positions (``world_anchor``).
"""

from __future__ import annotations

import csv
import math
from collections import Counter
from pathlib import Path
from typing import Callable, Optional

import gtsam
import numpy as np

from ..config.raw_gnss import RawGnssConfig
from ..core.ordering import StampOrder
from ..geo import Datum
from ..graph.pose_graph import PoseGraph, V, X
from ..rawgnss import line_of_sight as los
from ..rawgnss.factors import clock_factor, cv_position_factor, pseudorange_error, pseudorange_factor, range_rate_factor
from ..rawgnss.frames import EnuFrame
from ..rawgnss.screening import ScreenedEpoch, screen_epoch
from ..types import RawGnssEpoch, Stamped
from .base import Export, Frontend, FrontendContext

__all__ = ["RawGnssFrontend"]

_MAX_GROUPS = 32
_WEAK_BIAS_M = 3.0e5  # 1 ms: only keeps a clock group with no satellite in use determined
_WEAK_DRIFT_MPS = 1.0e3


def _bias_key(epoch: int, slot: int) -> int:
    return gtsam.Symbol("c", epoch * _MAX_GROUPS + slot).key()


def _drift_key(epoch: int) -> int:
    return gtsam.Symbol("d", epoch).key()


def _vel_key(k: int) -> int:
    return gtsam.Symbol("u", k).key()


class _Epoch:
    """One accepted epoch: its screening, LOS decisions, and where it went in the graph."""

    __slots__ = ("t", "index", "scr", "decision", "used", "sigma", "enu", "cov", "origin", "key_index", "lever",
                 "factor", "doppler_factor", "groups", "slots", "sat_enu", "sat_vel_enu", "bias0")

    def __init__(self, t: float, index: int, scr: ScreenedEpoch, origin: str) -> None:
        self.t, self.index, self.scr, self.origin = t, index, scr, origin
        n = scr.epoch.n_sat
        self.decision = np.full(n, -1, dtype=np.int64)  # -1: screened out
        self.used = np.zeros(n, dtype=bool)
        self.sigma = scr.sigma_m.copy()
        self.enu: Optional[np.ndarray] = None  # the epoch's own solution, ENU (for alignment and the report)
        self.cov = np.eye(3) * 25.0
        self.key_index: Optional[int] = None
        self.lever: Optional[np.ndarray] = None
        self.factor: Optional[int] = None  # the pseudorange factor (what the shared anchoring reads)
        self.doppler_factor: Optional[int] = None
        self.groups: list[str] = []
        self.slots: list[int] = []
        self.sat_enu = np.zeros((0, 3))
        self.sat_vel_enu = np.zeros((0, 3))
        self.bias0: dict[str, float] = {}


class RawGnssFrontend(Frontend):
    kind = "raw_gnss"
    tag = "raw_gnss"
    is_absolute = True
    consumes = ("motion",)  # to place an epoch between keyframes

    def __init__(self, cfg: RawGnssConfig, context: FrontendContext) -> None:
        super().__init__(context)
        self.cfg = cfg
        self.lever = np.asarray(cfg.lever_arm, dtype=np.float64)
        self.epochs: list[_Epoch] = []
        self._pending: list[_Epoch] = []
        self._order = StampOrder()
        self._slots: dict[str, int] = {}
        self._last_pos: Optional[np.ndarray] = None  # ECEF of the last solution: screens the next epoch
        self._frame: Optional[EnuFrame] = None
        self._vel_keys: set[int] = set()
        self._n_epochs = 0  # names the epochs' clock keys, so dropping old epochs renames nothing
        self._last_attached: Optional[_Epoch] = None
        self.los_rechanged = 0  # satellites whose decision the estimate changed (after_optimise)
        self.decisions: Counter = Counter()  # per satellite: los / nlos / uncertain, how they were decided
        self.course_min_distance_m = 5.0
        self.vertical = "full"

    # -- input -------------------------------------------------------------------------------

    def push(self, msg: Stamped) -> None:
        if not isinstance(msg, RawGnssEpoch):
            return
        why = self._order.check(msg.t)
        if why is not None:
            self.rejections.add(why, msg.origin)
            return
        scr = screen_epoch(msg, self.cfg, approx_ecef=self._last_pos)
        for reason in set(scr.reason) - {""}:
            self.rejections.add(str(reason), msg.origin, int((scr.reason == reason).sum()))
        if not scr.ok or scr.position_ecef is None:
            self.rejections.add(f"epoch_{scr.why}", msg.origin)
            self.rejections.add("satellite_in_unsolved_epoch", msg.origin, scr.n_kept)
            return
        if scr.n_kept == 0:
            self.rejections.add("epoch_no_satellite_left", msg.origin)
            return
        if self.context.datum is None:
            self.context.datum = EnuFrame.at_ecef(scr.position_ecef).datum
        if self._frame is None or self._frame.datum != self.context.datum:
            self._frame = EnuFrame(self.context.datum)
        ep = _Epoch(msg.t, self._n_epochs, scr, msg.origin)
        self._n_epochs += 1
        ep.enu = self._frame.to_enu(scr.position_ecef)
        if scr.wls is not None and scr.wls.covariance is not None:
            R = self._frame.R
            ep.cov = R @ scr.wls.covariance @ R.T
            ep.bias0 = dict(scr.wls.bias_m)
        ep.sat_enu = self._frame.to_enu(scr.sat_ecef)
        ep.sat_vel_enu = self._frame.vec_to_enu(scr.sat_vel_ecef)
        self._classify(ep, ep.enu)
        self._last_pos = scr.position_ecef
        self.epochs.append(ep)
        self._pending.append(ep)
        self.accepted += 1

    def _classify(self, ep: _Epoch, antenna_enu: np.ndarray) -> None:
        """LOS decision per kept satellite, and the sigma and use it earns (config: exclude or down-weight)."""
        c, scr = self.cfg, ep.scr
        keep = scr.keep
        dec = np.full(len(keep), -1, dtype=np.int64)
        how = "off"
        if c.los_mode == "map" and self.context.prior is not None and len(self.context.prior.edges):
            prior = self.context.prior
            ant = np.array([antenna_enu[0], antenna_enu[1], c.antenna_height_m])
            if prior.building_at(ant[None, :2])[0] >= 0:
                self.rejections.add("los_antenna_inside_building", ep.origin)
                how = "inside_building"
            else:
                cand = prior.edges_within(ant[:2], c.los_max_range_m)
                heights = prior.data.height[prior.data.edge_building[cand]]
                dec[keep] = los.classify_map(ant, scr.az_rad[keep], scr.el_rad[keep], prior.edges[cand], heights,
                                             c.map_margin_m, c.los_max_range_m)
                how = "map"
        elif c.los_mode == "signal":
            how = "signal"
        elif c.los_mode == "map":
            how = "no_map"
        if how == "signal":
            dec[keep] = los.classify_signal(scr.el_rad[keep], scr.epoch.cn0_dbhz[keep], c.nlos_cn0_dbhz,
                                            math.radians(c.nlos_elevation_deg), c.nlos_cn0_low_el_dbhz)
        elif how != "map":
            dec[keep] = los.LOS
        sigma = scr.sigma_m.copy()
        used = keep.copy()
        nlos = dec == los.NLOS
        if c.nlos_action == "exclude":
            used &= ~nlos
        else:
            sigma[nlos] *= c.nlos_sigma_scale
        sigma[dec == los.UNCERTAIN] *= c.uncertain_sigma_scale
        ep.decision, ep.used, ep.sigma = dec, used, sigma
        for d, name in los.DECISION_NAMES.items():
            self.decisions[f"{how}:{name}"] += int((dec == d).sum())

    # -- factors -----------------------------------------------------------------------------

    def _slot(self, group: str) -> int:
        if group not in self._slots:
            if len(self._slots) >= _MAX_GROUPS:
                raise ValueError(f"more than {_MAX_GROUPS} receiver clock groups")
            self._slots[group] = len(self._slots)
        return self._slots[group]

    def _lever_at(self, pg: PoseGraph, ep: _Epoch) -> Optional[tuple[int, np.ndarray]]:
        k, dt = pg.nearest(ep.t)
        if abs(dt) <= self.cfg.max_keyframe_dt_s:
            return k, self.lever
        motion = self.hints.motion
        if motion is None or abs(dt) > self.cfg.max_motion_dt_s:
            return None
        tk = pg.times[k]
        d = motion(tk, ep.t) if dt > 0 else motion(ep.t, tk)
        if d is None:
            return None
        delta = d if dt > 0 else d.inverse()
        return k, np.asarray(delta.transformFrom(self.lever))

    def _attach(self, pg: PoseGraph, ep: _Epoch) -> None:
        """Clock keys for every clock group the epoch kept (a weak prior each: a group whose satellites are all
        blocked stays determined), then the range factors over the satellites it uses, then the clock links."""
        at = self._lever_at(pg, ep)
        if at is None:
            self.rejections.add("no_keyframe_within_dt", ep.origin)
            self.accepted -= 1
            return
        if not ep.used.any():
            self.rejections.add("epoch_all_satellites_blocked", ep.origin)
            self.accepted -= 1
            return
        ep.key_index, ep.lever = at
        prev = self._last_attached
        kept = np.flatnonzero(ep.scr.keep)
        names = sorted(set(str(g) for g in ep.scr.groups[kept]))
        ep.groups, ep.slots = names, [self._slot(g) for g in names]
        ant = ep.enu if ep.enu is not None else np.zeros(3)
        for g, s in zip(names, ep.slots):
            if g in ep.bias0:
                b0 = ep.bias0[g]
            else:  # the epoch's own solution did not see this group (too few satellites): its median residual
                m = kept[ep.scr.groups[kept] == g]
                b0 = float(np.median(ep.scr.rho_m[m] - np.linalg.norm(ep.sat_enu[m] - ant, axis=1)))
            kk = _bias_key(ep.index, s)
            pg.values.insert(kk, np.array([b0]))
            pg.add(gtsam.PriorFactorVector(kk, np.array([b0]), gtsam.noiseModel.Isotropic.Sigma(1, _WEAK_BIAS_M)),
                   self.tag + "_clock")
        dkey = _drift_key(ep.index)
        d0 = self._drift_guess(ep, prev)
        pg.values.insert(dkey, np.array([d0]))
        pg.add(gtsam.PriorFactorVector(dkey, np.array([d0]), gtsam.noiseModel.Isotropic.Sigma(1, _WEAK_DRIFT_MPS)),
               self.tag + "_clock")
        self._add_range_factors(pg, ep)
        self._add_clock(pg, ep, prev, dkey)
        self._last_attached = ep

    def _add_range_factors(self, pg: PoseGraph, ep: _Epoch) -> None:
        """The epoch's pseudorange factor (and Doppler factor) over the satellites it uses now."""
        c = self.cfg
        idx = np.flatnonzero(ep.used)
        groups = [str(g) for g in ep.scr.groups[idx]]
        names = sorted(set(groups))
        bkeys = [_bias_key(ep.index, self._slots[g]) for g in names]
        col = np.array([names.index(g) for g in groups], dtype=np.int64)
        ep.factor = pg.add(pseudorange_factor(X(ep.key_index), bkeys, ep.sat_enu[idx], ep.scr.rho_m[idx], ep.sigma[idx],
                                              col, ep.lever, c.robust, c.robust_k), self.tag, t=ep.t, origin=ep.origin,
                           satellites=int(len(idx)))
        self._add_doppler(pg, ep)

    def _drift_guess(self, ep: _Epoch, prev: Optional[_Epoch]) -> float:
        if prev is None or not prev.bias0 or not ep.bias0:
            return 0.0
        common = set(prev.bias0) & set(ep.bias0)
        if not common:
            return 0.0
        g = sorted(common)[0]
        return (ep.bias0[g] - prev.bias0[g]) / max(ep.t - prev.t, 1e-3)

    def _add_doppler(self, pg: PoseGraph, ep: _Epoch) -> None:
        c = self.cfg
        k = ep.key_index
        ep.doppler_factor = None
        rr = ep.scr.epoch.range_rate_mps
        idx = np.flatnonzero(ep.used & np.isfinite(rr) & np.all(np.isfinite(ep.scr.epoch.sat_vel_ecef), axis=1))
        if not c.doppler or len(idx) < 1:
            return
        if pg.has_nav_states and pg.values.exists(V(k)):
            vkey = V(k)
        else:
            vkey = _vel_key(k)
            if vkey not in self._vel_keys:
                pg.values.insert(vkey, np.zeros(3))
                self._vel_keys.add(vkey)
                kp = _vel_key(k - 1) if k > 0 else None
                if kp is not None and kp in self._vel_keys:
                    dt = pg.times[k] - pg.times[k - 1]
                    sig = max(0.5 * c.velocity_accel_sigma_mps2 * dt * dt, 1e-3)
                    pg.add(cv_position_factor(X(k - 1), X(k), kp, vkey, dt, sig), self.tag + "_motion")
                    pg.add(gtsam.BetweenFactorVector(kp, vkey, np.zeros(3),
                                                     gtsam.noiseModel.Isotropic.Sigma(3, c.velocity_accel_sigma_mps2 * dt)),
                           self.tag + "_motion")
        sig = np.where(np.isfinite(ep.scr.epoch.range_rate_sigma_mps[idx]), ep.scr.epoch.range_rate_sigma_mps[idx], 1.0)
        sig = np.maximum(sig, c.range_rate_sigma_floor_mps) * np.where(ep.decision[idx] == los.NLOS, c.nlos_sigma_scale, 1.0)
        # satellite clock drift is added to the measured rate, as the satellite clock is to the range
        rr_c = rr[idx] + np.where(np.isfinite(ep.scr.epoch.sat_clock_drift_mps[idx]), ep.scr.epoch.sat_clock_drift_mps[idx], 0.0)
        ep.doppler_factor = pg.add(range_rate_factor(X(k), vkey, _drift_key(ep.index), ep.sat_enu[idx], ep.sat_vel_enu[idx],
                                                     rr_c, sig, ep.lever, c.robust, c.robust_k), self.tag + "_doppler", t=ep.t,
                                   origin=ep.origin)

    def _add_clock(self, pg: PoseGraph, ep: _Epoch, prev: Optional[_Epoch], dkey: int) -> None:
        c = self.cfg
        if prev is None:
            return
        dt = ep.t - prev.t
        jump = False
        d_ep, d_prev = ep.scr.epoch.clock_discontinuity, prev.scr.epoch.clock_discontinuity
        if d_ep is not None and d_prev is not None and d_ep != d_prev:
            jump = True
        common = [g for g in ep.groups if g in prev.groups]
        if not jump and common and ep.bias0 and prev.bias0:
            g = next((g for g in common if g in ep.bias0 and g in prev.bias0), None)
            if g is not None:
                pred = prev.bias0[g] + dt * pg.values.atVector(_drift_key(prev.index))[0]
                jump = abs(ep.bias0[g] - pred) > c.clock_jump_m and abs(ep.bias0[g] - prev.bias0[g]) > c.clock_jump_m
        if jump:
            self.rejections.add("clock_jump", ep.origin)
            return
        pdk = _drift_key(prev.index)
        pg.add(gtsam.BetweenFactorVector(pdk, dkey, np.zeros(1),
                                         gtsam.noiseModel.Isotropic.Sigma(1, c.clock_drift_rw_mps2 * math.sqrt(dt))),
               self.tag + "_clock")
        sig = c.clock_bias_rw_mps * math.sqrt(dt)
        for g in common:
            pg.add(clock_factor(_bias_key(prev.index, self._slots[g]), _bias_key(ep.index, self._slots[g]), pdk, dkey,
                                dt, sig), self.tag + "_clock")

    def on_keyframe(self, pg: PoseGraph, i: int) -> None:
        t = pg.times[i]
        keep = []
        for ep in self._pending:
            if ep.t <= t + self.cfg.max_keyframe_dt_s:
                self._attach(pg, ep)
            else:
                keep.append(ep)
        self._pending = keep

    def finalize(self, pg: PoseGraph) -> None:
        for ep in self._pending:
            self._attach(pg, ep)
        self._pending = []

    # -- the shared initialisation reads the epochs' own solutions as anchor positions -------

    def attached(self) -> list[_Epoch]:
        return [e for e in self.epochs if e.factor is not None]

    def world_anchor(self) -> "RawGnssFrontend":
        return self

    def initial_alignment(self, pg: PoseGraph, rotate: bool = True) -> Optional[gtsam.Pose3]:
        """world_T_odom from the epochs' own solutions: a Cauchy-weighted planar fit (yaw only if ``rotate``)."""
        eps = [e for e in self.attached() if e.enu is not None]
        if len(eps) < 2:
            return None
        src = np.stack([pg.pose(e.key_index).transformFrom(e.lever) for e in eps])
        dst = np.stack([e.enu for e in eps])
        yaw, tr = 0.0, np.median(dst[:, :2] - src[:, :2], axis=0)
        for _ in range(30):
            cy, sy = math.cos(yaw), math.sin(yaw)
            Rm = np.array([[cy, -sy], [sy, cy]])
            r = np.linalg.norm(src[:, :2] @ Rm.T + tr - dst[:, :2], axis=1)
            w = 1.0 / (1.0 + (r / (2.385 * max(1.0, 1.4826 * float(np.median(r))))) ** 2)
            ms, md = (w[:, None] * src[:, :2]).sum(0) / w.sum(), (w[:, None] * dst[:, :2]).sum(0) / w.sum()
            if rotate:
                H = ((src[:, :2] - ms) * w[:, None]).T @ (dst[:, :2] - md)
                yaw = math.atan2(H[0, 1] - H[1, 0], H[0, 0] + H[1, 1])
            cy, sy = math.cos(yaw), math.sin(yaw)
            tr = md - np.array([[cy, -sy], [sy, cy]]) @ ms
        z = float(np.median(dst[:, 2] - src[:, 2]))
        return gtsam.Pose3(gtsam.Rot3.Yaw(yaw), gtsam.Point3(float(tr[0]), float(tr[1]), z))

    def position_of(self, msg: Stamped, datum: Optional[Datum]) -> Optional[tuple[np.ndarray, float]]:
        """A raw epoch's own single-epoch solution (ENU) and horizontal sigma, or None when it has none."""
        if not isinstance(msg, RawGnssEpoch) or datum is None:
            return None
        scr = screen_epoch(msg, self.cfg, approx_ecef=self._last_pos)
        if not scr.ok or scr.wls is None:
            return None
        enu = EnuFrame(datum).to_enu(scr.position_ecef)
        return enu, float(math.sqrt(max(np.trace(scr.wls.covariance[:2, :2]) / 2, 1e-6)))

    def gate(self, pg: PoseGraph, values: Optional[gtsam.Values], pose_cov: Callable[[int], Optional[np.ndarray]],
             probability: float, since_factor: int = 0, reason: str = "gated_chi2") -> int:
        """Nothing to gate as a whole: each satellite already carries its own kernel."""
        return 0

    def after_optimise(self, pg: PoseGraph, values: gtsam.Values, covariances) -> bool:
        """Map test again from the estimated antenna: an epoch's own solution is what NLOS satellites pull off in
        a canyon, the fused estimate is not. An epoch whose decisions changed gets its range factors rebuilt."""
        if self.cfg.los_mode != "map" or self.context.prior is None or not len(self.context.prior.edges):
            return False
        changed = 0
        for ep in self.attached():
            if not values.exists(X(ep.key_index)):
                continue
            old = (ep.decision.copy(), ep.used.copy(), ep.sigma.copy())
            before = Counter(self.decisions)
            self._classify(ep, values.atPose3(X(ep.key_index)).transformFrom(ep.lever))
            if np.array_equal(old[0], ep.decision) or not ep.used.any():
                if not np.array_equal(old[0], ep.decision):
                    # every satellite blocked from the estimate: keep the last decision's factors, not an empty epoch
                    self.rejections.add("los_recheck_left_no_satellite", ep.origin)
                ep.decision, ep.used, ep.sigma = old
                self.decisions = before
                continue
            for d, name in los.DECISION_NAMES.items():  # count each satellite once: its latest decision
                self.decisions[f"map:{name}"] -= int((old[0] == d).sum())
            changed += int((old[0] != ep.decision).sum())
            pg.remove(ep.factor)
            if ep.doppler_factor is not None:
                pg.remove(ep.doppler_factor)
            self._add_range_factors(pg, ep)
        self.los_rechanged += changed
        return changed > 0

    def forget_before(self, t: float, i_keep: int) -> int:
        pending = set(id(e) for e in self._pending)
        keep = [e for e in self.epochs if e.t >= t or id(e) in pending or e is self._last_attached]
        n = len(self.epochs) - len(keep)
        self.epochs = keep
        return n

    # -- outputs ----------------------------------------------------------------------------

    def satellite_rows(self) -> list[dict]:
        """One row per satellite per epoch: what was decided and why."""
        rows = []
        for ep in self.epochs:
            e, scr = ep.scr.epoch, ep.scr
            for i in range(e.n_sat):
                d = int(ep.decision[i])
                rows.append({
                    "t": f"{ep.t:.3f}", "constellation": e.constellation[i], "sv_id": int(e.sv_id[i]),
                    "signal": e.signal[i], "cn0_dbhz": f"{e.cn0_dbhz[i]:.1f}",
                    "azimuth_deg": f"{math.degrees(scr.az_rad[i]):.2f}" if len(scr.az_rad) else "",
                    "elevation_deg": f"{math.degrees(scr.el_rad[i]):.2f}" if len(scr.el_rad) else "",
                    "screening": scr.reason[i] or "kept",
                    "line_of_sight": los.DECISION_NAMES.get(d, ""),
                    "used": int(bool(ep.used[i]) and ep.factor is not None),
                    "sigma_m": f"{ep.sigma[i]:.2f}"})
        return rows

    def residuals(self, values: gtsam.Values) -> np.ndarray:
        """Per used satellite: pseudorange residual (m) at the estimate, all epochs concatenated."""
        out = []
        for ep in self.attached():
            idx = np.flatnonzero(ep.used)
            b = np.array([values.atVector(_bias_key(ep.index, s))[0] for s in ep.slots])
            col = np.array([ep.groups.index(str(g)) for g in ep.scr.groups[idx]])
            err, _, _ = pseudorange_error(values.atPose3(X(ep.key_index)), b, ep.sat_enu[idx], ep.scr.rho_m[idx], col,
                                          ep.lever)
            out.append(err)
        return np.concatenate(out) if out else np.zeros(0)

    def export(self, pg: PoseGraph, values: gtsam.Values, out_dir: Path, datum: Optional[Datum]) -> Export:
        if not self.epochs:
            return Export()
        out_dir = Path(out_dir)
        rows = self.satellite_rows()
        path = out_dir / "raw_gnss_satellites.csv"
        with open(path, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
        files = {"raw_gnss_satellites": path.name}
        sky = self._skyplot(out_dir / "raw_gnss_skyplot.png", values)
        if sky is not None:
            files["raw_gnss_skyplot"] = sky.name
        r = self.residuals(values)
        summary = {"raw_gnss_epochs_attached": len(self.attached()),
                   "raw_gnss_satellites_used": int(sum(int(e.used.sum()) for e in self.attached())),
                   "raw_gnss_line_of_sight": dict(self.decisions),
                   "raw_gnss_pseudorange_residual_rms_m": float(np.sqrt(np.mean(r**2))) if len(r) else None}
        att = self.attached()
        report = {"fixes": np.stack([e.enu for e in att])} if att else {}
        return Export(files=files, summary=summary, report=report)

    def _skyplot(self, path: Path, values: gtsam.Values) -> Optional[Path]:
        """The last attached epoch's satellites by decision, over the skyline of the prior's buildings."""
        att = self.attached()
        if not att:
            return None
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        ep = att[-1]
        fig = plt.figure(figsize=(5, 5))
        ax = fig.add_subplot(projection="polar")
        ax.set_theta_zero_location("N")
        ax.set_theta_direction(-1)
        prior = self.context.prior
        if prior is not None and len(prior.edges) and values.exists(X(ep.key_index)):
            p = values.atPose3(X(ep.key_index)).transformFrom(ep.lever)
            ant = np.array([p[0], p[1], self.cfg.antenna_height_m])
            cand = prior.edges_within(ant[:2], self.cfg.los_max_range_m)
            az, el = los.skyline(ant, prior.edges[cand], prior.data.height[prior.data.edge_building[cand]],
                                 max_range_m=self.cfg.los_max_range_m)
            ax.fill_between(np.append(az, az[0]), 90, 90 - np.degrees(np.append(el, el[0])), color="0.6",
                            label="buildings")
        colours = {los.LOS: "tab:green", los.NLOS: "tab:red", los.UNCERTAIN: "tab:orange", -1: "0.5"}
        for d, col in colours.items():
            m = ep.decision == d
            if m.any() and len(ep.scr.az_rad):
                ax.scatter(ep.scr.az_rad[m], 90 - np.degrees(ep.scr.el_rad[m]), c=col, s=30,
                           label=los.DECISION_NAMES.get(d, "screened out"))
        ax.set_rlim(0, 90)
        ax.set_yticks([0, 30, 60, 90], ["90", "60", "30", "0"])
        ax.legend(loc="lower left", fontsize=7)
        ax.set_title(f"satellites at t = {ep.t:.1f} s")
        fig.savefig(path, dpi=80)
        plt.close(fig)
        return path

    def summary(self) -> dict:
        out = super().summary()
        out["line_of_sight"] = dict(self.decisions)
        return out


def solve_raw_only(epochs: list[RawGnssEpoch], cfg: Optional[RawGnssConfig] = None, datum: Optional[Datum] = None,
                   prior=None) -> tuple[RawGnssFrontend, PoseGraph, gtsam.Values]:
    """The raw-GNSS-only graph: a keyframe at each epoch, this frontend's factors, batch LM.

    What a GNSS-only run is (no other sensor gives motion), for the benches and the tests; with
    other sensors the GraphBuilder makes the keyframes. The attitude is not observable from
    pseudoranges at a zero lever arm: a loose rotation prior per keyframe keeps it determined.
    """
    fe = RawGnssFrontend(cfg or RawGnssConfig(), FrontendContext(datum=datum, prior=prior))
    pg = PoseGraph()
    rot_prior = gtsam.noiseModel.Diagonal.Sigmas(np.array([0.1, 0.1, 0.1, 1e4, 1e4, 1e4]))
    for msg in epochs:
        n_before = len(fe._pending)
        fe.push(msg)
        if len(fe._pending) == n_before:
            continue
        ep = fe._pending[-1]
        if pg.times and ep.t <= pg.times[-1]:
            continue
        i = pg.add_keyframe(ep.t, gtsam.Pose3(gtsam.Rot3(), gtsam.Point3(*ep.enu)))
        pg.add(gtsam.PriorFactorPose3(X(i), pg.pose(i), rot_prior), "prior")
        fe.on_keyframe(pg, i)
    fe.finalize(pg)
    if not len(pg):
        return fe, pg, pg.values
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(100)
    values = gtsam.LevenbergMarquardtOptimizer(pg.graph, pg.values, params).optimize()
    return fe, pg, values
