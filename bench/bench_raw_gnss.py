"""Raw GNSS on real phone and receiver data: horizontal error of each solution path, and the NLOS test's agreement.

    .venv/bin/python bench/bench_raw_gnss.py [--data /work/shared/data/gnss_logs_gnss_lib_py]

GSDC 2022 (device_gnss.csv) and GSDC 2021 (Pixel 4 derived): per epoch, the horizontal error against the
file's ground truth of (a) the file's own WLS baseline (2022 only: ``WlsPosition*``), (b) our single-epoch
WLS (``rawgnss.wls`` after screening), (c) the raw-GNSS graph with no other sensor (pseudorange + Doppler,
and pseudorange only; and for 2022, GPS only, with satellite states recomputed from the day's broadcast
ephemeris ``data/gnss_raw/brdc1190.21n`` against the file's own GPS states, the file's iono/tropo kept in
both), (d) the phone's own fixes (the loosely coupled path's input; 2021 GnssLogger ``Fix``
records, scored against the ground truth nearest in time within 0.5 s: the phone stands still there).
Mean, p50, p95 in metres, and our WLS against the baseline.

smartLoc Berlin (u-blox RAWX with per-satellite NLOS labels): the no-map C/N0 test's precision and recall
against the labels, for a sweep of thresholds. The file carries no ephemeris, so the elevation half of the
test cannot run there (no satellite positions): C/N0 only, said in the output.

Speed: the time one epoch's vectorised pseudorange factor takes to linearise.

Ground truth is used only to score, never as an input. Wall time is printed at the end.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
import warnings
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from graphloc.config.raw_gnss import RawGnssConfig  # noqa: E402
from graphloc.frontend.raw_gnss import solve_raw_only  # noqa: E402
from graphloc.graph.pose_graph import X  # noqa: E402
from graphloc.io.raw_gnss_android import GsdcDerived2021, GsdcDeviceGnss  # noqa: E402
from graphloc.io.raw_gnss_ubx import SmartLocCsv  # noqa: E402
from graphloc.rawgnss import line_of_sight as los  # noqa: E402
from graphloc.rawgnss.ephemeris import BroadcastEphemeris  # noqa: E402
from graphloc.rawgnss.frames import EnuFrame, geodetic_to_ecef  # noqa: E402

warnings.simplefilter("ignore")


def _stats(e: list[float]) -> str:
    if not e:
        return "      n/a"
    a = np.asarray(e)
    return f"{a.mean():6.2f} {np.percentile(a, 50):6.2f} {np.percentile(a, 95):6.2f}  (n={len(a)})"


def _gsdc(name: str, epochs: list, gt_t: np.ndarray, gt_ecef: np.ndarray, fixes: dict,
          nav: Path | None = None) -> None:
    print(f"\n== {name}: {len(epochs)} epochs, {sum(e.n_sat for e in epochs)} signal rows")
    print(f"{'path':44s} {'mean':>6s} {'p50':>6s} {'p95':>6s}   horizontal error vs ground truth [m]")
    rows: dict[str, list[float]] = {"file's WLS baseline": [], "our single-epoch WLS": [],
                                    "raw graph: pseudorange + Doppler": [], "raw graph: pseudorange only": [],
                                    "phone's own fixes (loosely coupled input)": []}
    wls_vs_base: list[float] = []
    results = {}
    for label, cfg in (("raw graph: pseudorange + Doppler", RawGnssConfig()),
                       ("raw graph: pseudorange only", RawGnssConfig(doppler=False))):
        results[label] = solve_raw_only(epochs, cfg)
    if nav is not None:
        # the states a raw log lacks, from the day's broadcast ephemeris (GPS only in that file)
        eph = BroadcastEphemeris([nav])
        n3 = lambda e: np.full((e.n_sat, 3), np.nan)  # noqa: E731
        stripped = [eph.fill(dataclasses.replace(e, sat_pos_ecef=n3(e), sat_vel_ecef=n3(e), sat_clock_m=n3(e)[:, 0],
                                                 sat_clock_drift_mps=n3(e)[:, 0])) for e in epochs]
        label = "raw graph, states from brdc ephemeris (GPS)"
        rows[label] = []
        results[label] = solve_raw_only(stripped, RawGnssConfig())
        label = "raw graph, the file's states, GPS only"
        rows[label] = []
        results[label] = solve_raw_only([e.subset(e.constellation == "gps") for e in epochs], RawGnssConfig())
    fe, _, values = results["raw graph: pseudorange + Doppler"]
    frame = EnuFrame(fe.context.datum)

    def err(t: float, enu: np.ndarray, tol: float = 0.01) -> float:
        j = int(np.argmin(np.abs(gt_t - t)))
        if abs(gt_t[j] - t) > tol:
            return float("nan")
        return float(np.linalg.norm((enu - frame.to_enu(gt_ecef[j]))[:2]))

    for ep in fe.attached():
        raw = ep.scr.epoch
        if raw.receiver_ecef is not None:
            rows["file's WLS baseline"].append(err(ep.t, frame.to_enu(raw.receiver_ecef)))
            wls_vs_base.append(float(np.linalg.norm((ep.enu - frame.to_enu(raw.receiver_ecef))[:2])))
        rows["our single-epoch WLS"].append(err(ep.t, ep.enu))
    for label, (f, _, v) in results.items():
        f_frame = EnuFrame(f.context.datum)
        for ep in f.attached():
            rows[label].append(err(ep.t, frame.to_enu(f_frame.to_ecef(v.atPose3(X(ep.key_index)).translation()))))
    for t, ecef in fixes.items():
        # fixes are stamped on whole seconds, the ground truth at .442: the nearest within 0.5 s (the phone stands still)
        rows["phone's own fixes (loosely coupled input)"].append(err(t, frame.to_enu(ecef), tol=0.5))
    for label, e in rows.items():
        e = [x for x in e if np.isfinite(x)]
        print(f"{label:44s} {_stats(e)}")
    if wls_vs_base:
        print(f"our WLS vs the file's baseline, horizontal: mean {np.mean(wls_vs_base):.2f} m, "
              f"max {np.max(wls_vs_base):.2f} m")
    print(f"screening rejections: {dict(fe.rejections.counts)}")


def _smartloc(path: Path) -> None:
    src = SmartLocCsv(path)
    eps = src.read_all()
    cn0 = np.concatenate([e.cn0_dbhz for e in eps])
    lab = np.concatenate([src.nlos_labels[e.t] for e in eps])
    known = lab != 2
    print(f"\n== smartLoc Berlin 1: {len(eps)} epochs, {len(cn0)} satellites, {int((lab == 1).sum())} labelled NLOS, "
          f"{int((lab == 0).sum())} LOS, {int((~known).sum())} unlabelled")
    print("C/N0 test only (no ephemeris in the file: no elevation); NLOS = C/N0 < threshold")
    print(f"{'threshold dB-Hz':>16s} {'precision':>10s} {'recall':>8s} {'F1':>6s}")
    default = RawGnssConfig().nlos_cn0_dbhz
    for thr in (25, 30, 35, 40, 45):
        dec = los.classify_signal(np.full(len(cn0), np.nan), cn0, thr, 0.0, 0.0)[known]
        y = lab[known] == 1
        tp = int(((dec == los.NLOS) & y).sum())
        p = tp / max(int((dec == los.NLOS).sum()), 1)
        r = tp / max(int(y.sum()), 1)
        f1 = 2 * p * r / max(p + r, 1e-12)
        mark = "  <- default" if thr == default else ""
        print(f"{thr:16.0f} {p:10.3f} {r:8.3f} {f1:6.3f}{mark}")


def _speed(epochs: list) -> None:
    """Cost of one epoch's pseudorange factor: one Python call per linearisation, whatever its satellite count."""
    fe, pg, values = solve_raw_only(epochs, RawGnssConfig())
    ep = fe.attached()[0]
    f = pg.graph.at(ep.factor)
    n = 2000
    t0 = time.perf_counter()
    for _ in range(n):
        f.linearize(values)
    dt = (time.perf_counter() - t0) / n
    k = int(ep.used.sum())
    print(f"\n== speed: one GSDC epoch's pseudorange factor ({k} satellites) linearises in {dt * 1e6:.0f} us "
          f"({dt * 1e6 / k:.1f} us per satellite), mean of {n}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path("/work/shared/data/gnss_logs_gnss_lib_py"))
    a = ap.parse_args()
    t0 = time.time()
    from gnss_lib_py.parsers.android import AndroidRawFixes
    from gnss_lib_py.parsers.google_decimeter import AndroidGroundTruth2021, AndroidGroundTruth2022

    print("ground truth is used only to score")
    d22 = a.data / "google_decimeter_2022"
    gt = AndroidGroundTruth2022(str(d22 / "ground_truth.csv"))
    _gsdc("GSDC 2022 device_gnss.csv", GsdcDeviceGnss(d22 / "device_gnss.csv").read_all(),
          np.asarray(gt["unix_millis"], float) / 1000.0,
          np.stack([np.asarray(gt[r], float) for r in ("x_rx_gt_m", "y_rx_gt_m", "z_rx_gt_m")], 1), {},
          nav=REPO / "data" / "gnss_raw" / "brdc1190.21n")
    d21 = a.data / "google_decimeter_2021"
    gt = AndroidGroundTruth2021(str(d21 / "Pixel4_ground_truth.csv"))
    eps21 = GsdcDerived2021(d21 / "Pixel4_derived.csv").read_all()
    gps_ms = np.asarray(gt["gps_millis"], float)
    # the epochs' stamps are UTC: put the ground truth on the same clock through the same conversion
    from graphloc.io.raw_gnss_common import gps_millis_to_unix_s

    fixes = {}
    try:
        fx = AndroidRawFixes(str(d21 / "Pixel4_GnssLog.txt"))
        for i in range(len(fx)):
            if str(fx["fix_provider", i]) == "gnss":
                fixes[float(fx["unix_millis", i]) / 1000.0] = geodetic_to_ecef(
                    float(fx["lat_rx_deg", i]), float(fx["lon_rx_deg", i]), float(fx["alt_rx_m", i]))
    except (KeyError, ValueError) as exc:
        print(f"(phone fixes not read: {exc})")
    _gsdc("GSDC 2021 Pixel 4 derived", eps21, gps_millis_to_unix_s(gps_ms),
          np.stack([np.asarray(gt[r], float) for r in ("x_rx_gt_m", "y_rx_gt_m", "z_rx_gt_m")], 1), fixes)
    _smartloc(a.data / "smartloc" / "tu_chemnitz_berlin_1_raw.csv")
    _speed(GsdcDeviceGnss(d22 / "device_gnss.csv").read_all())
    print(f"\nwall time {time.time() - t0:.1f} s")


if __name__ == "__main__":
    main()
