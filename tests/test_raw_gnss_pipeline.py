"""Raw GNSS through the offline pipeline with wheel odometry: the shared initialisation and LM on a known drive."""

from __future__ import annotations

import math

import numpy as np

from graphloc.config import GraphlocConfig
from graphloc.geo import Datum
from graphloc.pipeline import OfflinePipeline
from graphloc.rawgnss.constants import C
from graphloc.rawgnss.corrections import earth_rotation
from graphloc.rawgnss.frames import EnuFrame
from graphloc.types import RawGnssEpoch, WheelOdometry


def _drive(yaw: float = 0.3, noise_m: float = 2.0, seed: int = 0) -> list:
    """20 s east-north-east at 5 m/s: odometry at 10 Hz in its own frame (heading 0), raw epochs at 1 Hz from
    eight satellites with 2 m of pseudorange noise and a 3 km receiver clock bias."""
    frame = EnuFrame(DATUM)
    rng = np.random.default_rng(seed)
    az = np.radians([10, 70, 130, 190, 250, 310, 40, 220])
    el = np.radians([20, 45, 60, 30, 50, 70, 80, 15])
    sat = frame.to_ecef(2.2e7 * np.column_stack([np.sin(az) * np.cos(el), np.cos(az) * np.cos(el), np.sin(el)]))
    n = len(az)
    nan = np.full(n, np.nan)
    msgs = []
    for k in range(201):
        t = 1000.0 + 0.1 * k
        x = 0.5 * k
        odom = np.eye(4)
        odom[0, 3] = x
        msgs.append(WheelOdometry(t=t, pose=odom, twist=np.array([5.0, 0, 0, 0, 0, 0]), origin=f"odom{k}"))
        if k % 10 == 5:
            p = frame.to_ecef(np.array([x * math.cos(yaw), x * math.sin(yaw), 0.0]))
            tau = np.linalg.norm(sat - p, axis=1) / C
            s_tx = earth_rotation(sat, -tau)
            rho = np.linalg.norm(earth_rotation(s_tx, tau) - p, axis=1) + 3000.0 + rng.normal(0, noise_m, n)
            msgs.append(RawGnssEpoch(
                t=t + 0.001, origin=f"raw{k}", gps_time_s=t, constellation=np.array(["gps"] * n, dtype=object),
                sv_id=np.arange(1, n + 1), signal=np.array(["l1"] * n, dtype=object), pseudorange_m=rho,
                pseudorange_sigma_m=np.full(n, noise_m), range_rate_mps=nan, range_rate_sigma_mps=nan,
                cn0_dbhz=np.full(n, 45.0), sat_pos_ecef=s_tx, sat_vel_ecef=np.zeros((n, 3)), sat_clock_m=np.zeros(n),
                sat_clock_drift_mps=np.zeros(n), iono_m=np.zeros(n), tropo_m=np.zeros(n), isrb_m=np.zeros(n)))
    return sorted(msgs, key=lambda m: m.t)


DATUM = Datum(48.136, 10.069, 500.0)


def test_odometry_and_raw_gnss_through_the_pipeline():
    yaw = 0.3
    res = OfflinePipeline(GraphlocConfig(), ["odom", "raw_gnss"], datum=DATUM).run(_drive(yaw))
    tr = res.trajectory
    s = 5.0 * (tr.timestamps - 1000.0)
    truth = np.column_stack([s * math.cos(yaw), s * math.sin(yaw)])
    err = np.linalg.norm(tr.positions[:, :2] - truth, axis=1)
    # measured 0.92 m mean, 2.16 m worst; heading 15.4 deg against 17.2 deg true, from pseudoranges alone
    assert err.mean() < 1.5 and err.max() < 3.0
    heading = math.degrees(math.atan2(tr.poses[-1][1, 0], tr.poses[-1][0, 0]))
    assert abs(heading - math.degrees(yaw)) < 4.0
    fe = res.frontends["raw_gnss"]
    assert fe.accepted == 20 and len(fe.attached()) == 20 and fe.rejections.total() == 0
