"""Map-aided line of sight on a synthetic street canyon: exact counts of blocked, uncertain and clear satellites."""

from __future__ import annotations

import csv
import math

import numpy as np
import shapely

from graphloc.config.raw_gnss import RawGnssConfig
from graphloc.frontend.base import FrontendContext
from graphloc.frontend.raw_gnss import RawGnssFrontend, solve_raw_only
from graphloc.geo import Datum
from graphloc.lines.evaluation import prior_from_polygons
from graphloc.rawgnss import line_of_sight as los
from graphloc.rawgnss.constants import C
from graphloc.rawgnss.corrections import earth_rotation
from graphloc.rawgnss.frames import EnuFrame
from graphloc.types import RawGnssEpoch

DATUM = Datum(48.136, 10.069, 500.0)
# one 20 m block east of the street: x 10..30 m, y -50..50 m (the antenna stands at the origin, 1.5 m up)
BLOCK = shapely.box(10.0, -50.0, 30.0, 50.0)
# half a degree north of the block's north-west corner: the ray passes 0.45 m clear of it
CORNER_AZ = math.degrees(math.atan2(10.0, 50.0)) - 0.5
# (azimuth, elevation) in degrees -> expected decision with a 1.5 m margin:
# east at 30/45 deg: the ray meets the facade 10 m away at 7.3 / 11.5 m, far below the 20 m roof -> NLOS;
# east at 61 deg: 19.5 m at the facade, within the margin of the roof -> uncertain; 70 deg clears it -> LOS;
# 80 deg azimuth, 30 deg: still hits the facade (y = 1.8 m) -> NLOS; grazing the corner -> uncertain;
# west and north are open -> LOS.
SKY = [((90, 30), los.NLOS), ((90, 45), los.NLOS), ((90, 61), los.UNCERTAIN), ((90, 70), los.LOS),
       ((80, 30), los.NLOS), ((CORNER_AZ, 10), los.UNCERTAIN), ((270, 20), los.LOS), ((0, 45), los.LOS),
       ((200, 60), los.LOS), ((135, 75), los.LOS)]


def _prior():
    return prior_from_polygons([BLOCK], DATUM, heights=np.array([20.0]))


def test_classify_map_counts_on_canyon():
    prior = _prior()
    az = np.radians([s[0][0] for s in SKY])
    el = np.radians([s[0][1] for s in SKY])
    heights = prior.data.height[prior.data.edge_building]
    dec = los.classify_map(np.array([0.0, 0.0, 1.5]), az, el, prior.edges, heights, margin_m=1.5)
    assert dec.tolist() == [s[1] for s in SKY]
    assert (dec == los.NLOS).sum() == 3 and (dec == los.UNCERTAIN).sum() == 2 and (dec == los.LOS).sum() == 5
    # without a margin the grazing rays are decided: 61 deg is still under the roof, the corner ray misses it
    dec0 = los.classify_map(np.array([0.0, 0.0, 1.5]), az, el, prior.edges, heights, margin_m=0.0)
    assert (dec0 == los.NLOS).sum() == 4 and (dec0 == los.UNCERTAIN).sum() == 0 and (dec0 == los.LOS).sum() == 6


def test_skyline_sees_the_block():
    prior = _prior()
    az, el = los.skyline(np.array([0.0, 0.0, 1.5]), prior.edges, prior.data.height[prior.data.edge_building])
    east = np.argmin(np.abs(az - math.pi / 2))
    assert abs(el[east] - math.atan2(18.5, 10.0)) < 1e-9  # the 20 m roof 10 m away, from 1.5 m up
    assert el[np.argmin(np.abs(az - 3 * math.pi / 2))] == 0.0


def _epoch(t: float, bias: float = 25.0) -> RawGnssEpoch:
    """Satellites at the canyon's azimuths/elevations, 22 000 km out, exact pseudoranges from the origin."""
    frame = EnuFrame(DATUM)
    az = np.radians([s[0][0] for s in SKY])
    el = np.radians([s[0][1] for s in SKY])
    d = np.column_stack([np.sin(az) * np.cos(el), np.cos(az) * np.cos(el), np.sin(el)])
    rx = frame.to_ecef(np.array([0.0, 0.0, 1.5]))
    sat = frame.to_ecef(2.2e7 * d + np.array([0.0, 0.0, 1.5]))
    tau = np.linalg.norm(sat - rx, axis=1) / C
    # the transmit-time positions are the reception-frame ones rotated back by omega * tau
    sat_tx = earth_rotation(sat, -tau)
    rho = np.linalg.norm(earth_rotation(sat_tx, tau) - rx, axis=1) + bias
    n = len(SKY)
    return RawGnssEpoch(t=t, origin=f"canyon@{t}", gps_time_s=t, constellation=np.array(["gps"] * n, dtype=object),
                        sv_id=np.arange(1, n + 1), signal=np.array(["l1"] * n, dtype=object), pseudorange_m=rho,
                        pseudorange_sigma_m=np.full(n, 1.0), range_rate_mps=np.full(n, np.nan),
                        range_rate_sigma_mps=np.full(n, np.nan), cn0_dbhz=np.full(n, 45.0), sat_pos_ecef=sat_tx,
                        sat_vel_ecef=np.zeros((n, 3)), sat_clock_m=np.zeros(n), sat_clock_drift_mps=np.zeros(n),
                        iono_m=np.zeros(n), tropo_m=np.zeros(n), isrb_m=np.zeros(n))


def test_frontend_excludes_blocked_satellites_and_exports_every_decision(tmp_path):
    cfg = RawGnssConfig(elevation_mask_deg=5.0, nlos_action="exclude")
    fe, pg, values = solve_raw_only([_epoch(100.0), _epoch(101.0)], cfg, datum=DATUM, prior=_prior())
    assert fe.decisions == {"map:los": 10, "map:nlos": 6, "map:uncertain": 4}
    assert fe.summary()["rejected"] == {}
    ep = fe.attached()[0]
    assert int(ep.used.sum()) == 7  # 10 satellites minus the 3 blocked
    # the uncertain ones stay, with a wider sigma
    unc = ep.decision == los.UNCERTAIN
    assert np.allclose(ep.sigma[unc], 2.0 * ep.scr.sigma_m[unc])
    from graphloc.graph.pose_graph import X

    p = values.atPose3(X(0)).translation()
    assert np.linalg.norm(p - np.array([0.0, 0.0, 1.5])) < 0.01  # exact pseudoranges: the origin comes back
    exp = fe.export(pg, values, tmp_path, DATUM)
    rows = list(csv.DictReader(open(tmp_path / exp.files["raw_gnss_satellites"])))
    assert len(rows) == 20
    assert sum(r["line_of_sight"] == "nlos" and r["used"] == "0" for r in rows) == 6
    assert (tmp_path / exp.files["raw_gnss_skyplot"]).stat().st_size > 1000


def test_downweight_keeps_blocked_satellites_with_wider_sigma():
    cfg = RawGnssConfig(elevation_mask_deg=5.0, nlos_action="downweight", nlos_sigma_scale=5.0)
    fe = RawGnssFrontend(cfg, FrontendContext(datum=DATUM, prior=_prior()))
    fe.push(_epoch(100.0))
    ep = fe.epochs[0]
    nl = ep.decision == los.NLOS
    assert int(ep.used.sum()) == 10 and nl.sum() == 3
    assert np.allclose(ep.sigma[nl], 5.0 * ep.scr.sigma_m[nl])


def test_after_optimise_rechecks_from_the_estimate():
    """Moved east of the block by the estimate, the antenna sees east clear and the west satellite blocked."""
    import gtsam

    from graphloc.graph.pose_graph import X

    cfg = RawGnssConfig(elevation_mask_deg=5.0)
    fe, pg, values = solve_raw_only([_epoch(100.0)], cfg, datum=DATUM, prior=_prior())
    ep = fe.attached()[0]
    before = ep.decision.copy()
    old_factor = ep.factor
    moved = gtsam.Values(values)
    moved.update(X(0), gtsam.Pose3(gtsam.Rot3(), gtsam.Point3(40.0, 0.0, 1.5)))
    assert fe.after_optimise(pg, moved, None) is True
    west = [i for i, s in enumerate(SKY) if s[0] == (270, 20)][0]
    assert before[west] == los.LOS and ep.decision[west] == los.NLOS
    assert not ep.used[west] and ep.factor != old_factor and pg.tags[old_factor].endswith(":removed")
    assert sum(fe.decisions.values()) == 10  # each satellite counted once, with its latest decision
    assert fe.after_optimise(pg, moved, None) is False  # nothing changes a second time
