"""Evaluation knows frames: an estimate at another datum is re-expressed in its reference's before scoring,
the absolute and SE3-aligned ATE are both reported, and frames that cannot be related are refused.

Every figure is checked against an independent computation: pyproj's geocentric CRS (EPSG:4979 -> 4978) and
numpy's own rotation to ENU (not graphloc.geo's topocentric pipeline), nearest-stamp pairing and Umeyama by SVD.
"""

import json

import numpy as np
import pytest
from conftest import make_drive
from pyproj import Transformer
from typer.testing import CliRunner

from graphloc.cli import app
from graphloc.eval.evaluate import ate_figures, evaluate
from graphloc.eval.frames import FrameError, enu_rotation, express_in, relate, with_reference_datum
from graphloc.geo import Datum
from graphloc.io.trajectory_files import write_trajectory
from graphloc.types import Trajectory

runner = CliRunner()
A = Datum(60.1715863, 24.94429035, 0.0)      # a prior's datum (the simulator's ground truth is here)
B = Datum(60.1726974, 24.9473739, 15.845)    # a run's first fix, 240 m away and 15.8 m up


def _at(traj: Trajectory, datum) -> Trajectory:
    return Trajectory(traj.timestamps, traj.poses, None, datum, traj.frame)


# --- independent geodesy: ECEF by pyproj's geocentric CRS, ENU by numpy ------------------------

_TO_ECEF = Transformer.from_crs("EPSG:4979", "EPSG:4978", always_xy=True)


def _enu_axes(lat, lon):
    la, lo = np.radians(lat), np.radians(lon)
    return np.array([[-np.sin(lo), np.cos(lo), 0.0],
                     [-np.sin(la) * np.cos(lo), -np.sin(la) * np.sin(lo), np.cos(la)],
                     [np.cos(la) * np.cos(lo), np.cos(la) * np.sin(lo), np.sin(la)]])  # rows: e, n, u in ECEF


def _ecef_of_datum(d: Datum) -> np.ndarray:
    return np.array(_TO_ECEF.transform(d.lon0, d.lat0, d.h0))


def _enu_to_ecef(d: Datum, enu: np.ndarray) -> np.ndarray:
    return _ecef_of_datum(d) + enu @ _enu_axes(d.lat0, d.lon0)


def _ecef_to_enu(d: Datum, ecef: np.ndarray) -> np.ndarray:
    return (ecef - _ecef_of_datum(d)) @ _enu_axes(d.lat0, d.lon0).T


def _independent_ate(est_t, est_p, ref_t, ref_p, max_dt):
    """Nearest reference stamp per estimate pose within max_dt; RMSE unaligned and after Umeyama (SE3)."""
    k = np.clip(np.searchsorted(ref_t, est_t), 1, len(ref_t) - 1)
    k = np.where(np.abs(ref_t[k - 1] - est_t) <= np.abs(ref_t[k] - est_t), k - 1, k)
    ok = np.abs(ref_t[k] - est_t) <= max_dt
    e, r = est_p[ok], ref_p[k[ok]]
    absolute = float(np.sqrt(np.mean(np.sum((e - r) ** 2, axis=1))))
    me, mr = e.mean(0), r.mean(0)
    U, _, Vt = np.linalg.svd((r - mr).T @ (e - me) / len(e))
    S = np.diag([1.0, 1.0, np.sign(np.linalg.det(U) * np.linalg.det(Vt))])
    R = U @ S @ Vt
    aligned = (R @ (e - me).T).T + mr
    d = aligned - r
    return absolute, float(np.sqrt(np.mean(np.sum(d**2, axis=1)))), int(ok.sum()), e - r


def test_re_expression_matches_an_independent_ecef_computation():
    gt, _ = make_drive(300, seed=1)
    src = _at(gt, B)
    out = express_in(src, A)
    want = _ecef_to_enu(A, _enu_to_ecef(B, src.positions))
    assert np.max(np.abs(out.positions - want)) < 1e-6
    # orientation: the body x axis points the same way in ECEF from either frame
    x_src = src.rotations[:, :, 0] @ _enu_axes(B.lat0, B.lon0)
    x_out = out.rotations[:, :, 0] @ _enu_axes(A.lat0, A.lon0)
    assert np.max(np.abs(x_src - x_out)) < 1e-12
    R = enu_rotation(B, A)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-14) and np.degrees(np.arccos((np.trace(R) - 1) / 2)) > 1e-3
    back = express_in(out, B)
    assert np.max(np.abs(back.positions - src.positions)) < 1e-6
    assert np.max(np.abs(back.rotations - src.rotations)) < 1e-12


def test_cross_datum_reference_gives_the_same_ate_as_same_datum():
    gt, est = make_drive(800, seed=3)
    ref = _at(gt, A)
    same = ate_figures(_at(est, A), ref)
    moved = express_in(_at(est, A), B)  # the same estimate, written at another datum
    assert np.max(np.abs(moved.positions - est.positions)) > 100.0  # its numbers really are different
    cross = ate_figures(moved, ref)
    naive = ate_figures(_at(moved, A), ref)  # the old behaviour: coordinates compared as if in one frame
    assert cross["frames"]["estimate_re_expressed_in_reference_datum"]
    for key in ("absolute", "se3"):
        for part in ("horizontal", "vertical", "longitudinal", "lateral"):
            assert abs(cross[key][part]["rmse"] - same[key][part]["rmse"]) < 1e-6
        assert abs(cross[key]["rmse"] - same[key]["rmse"]) < 1e-6
    assert naive["absolute"]["rmse"] > 100.0 > same["absolute"]["rmse"]
    # and a reference at B scoring an estimate at A (the other direction) agrees too
    other = ate_figures(_at(est, A), express_in(ref, B))
    assert abs(other["absolute"]["rmse"] - same["absolute"]["rmse"]) < 1e-6


def test_parts_of_the_error():
    gt, _ = make_drive(400, seed=2)
    P = gt.poses.copy()
    left = np.stack([-gt.rotations[:, 1, 0], gt.rotations[:, 0, 0]], axis=1)
    left /= np.linalg.norm(left, axis=1)[:, None]
    P[:, :2, 3] += 1.0 * left  # 1 m to the left of the reference heading
    P[:, 2, 3] += 0.5          # and 0.5 m up
    fig = ate_figures(Trajectory(gt.timestamps, P), gt)
    a = fig["absolute"]
    assert a["lateral"]["rmse"] == pytest.approx(1.0, abs=1e-9)
    assert a["longitudinal"]["rmse"] == pytest.approx(0.0, abs=1e-9)
    assert a["horizontal"]["rmse"] == pytest.approx(1.0, abs=1e-9) and a["vertical"]["rmse"] == pytest.approx(0.5, abs=1e-9)
    assert a["rmse"] == pytest.approx(np.hypot(1.0, 0.5), abs=1e-9)
    assert a["heading_from"] == "orientation"
    # a position-only reference (a GNSS track): heading from its direction of travel
    pos_only = Trajectory.from_positions(gt.timestamps, gt.positions)
    b = ate_figures(Trajectory(gt.timestamps, P), pos_only)["absolute"]
    assert b["heading_from"] == "travel" and b["lateral"]["rmse"] == pytest.approx(1.0, abs=0.01)
    # in general longitudinal^2 + lateral^2 = horizontal^2
    _, est = make_drive(400, seed=9)
    c = ate_figures(est, gt)["se3"]
    assert c["longitudinal"]["rmse"] ** 2 + c["lateral"]["rmse"] ** 2 == pytest.approx(c["horizontal"]["rmse"] ** 2, rel=1e-9)


def test_frames_that_cannot_be_related():
    gt, est = make_drive(300, seed=4)
    with pytest.raises(FrameError, match="--gt-datum"):
        relate(_at(est, B), gt)
    # the estimate has no datum, the reference has one: the absolute error is withheld, the aligned one is the headline
    fig = ate_figures(est, _at(gt, A))
    assert fig["absolute"] is None and fig["headline"] == "se3" and "no datum" in fig["absolute_unavailable"]
    with pytest.raises(ValueError, match="no unaligned comparison"):
        evaluate(est, _at(gt, A), align="none")
    # neither has a datum (a SLAM run and a KITTI ground truth): both figures, the aligned one first
    fig = ate_figures(est, gt)
    assert fig["absolute"] is not None and fig["headline"] == "se3" and not fig["frames"]["world_anchored"]


def test_reference_datum_sources(tmp_path):
    gt, _ = make_drive(50)
    (tmp_path / "manifest.json").write_text(json.dumps({"datum": A.to_dict()}))
    write_trajectory(gt, tmp_path / "gt.tum")
    ref, source = with_reference_datum(gt, tmp_path / "gt.tum")
    assert ref.datum == A and source == "manifest.json"
    ref, source = with_reference_datum(_at(gt, B), tmp_path / "gt.tum")
    assert ref.datum == B and source == "file"
    with pytest.raises(FrameError, match="--gt-datum says"):
        with_reference_datum(_at(gt, B), tmp_path / "gt.tum", A)
    ref, source = with_reference_datum(gt, tmp_path / "elsewhere" / "gt.tum", B)
    assert ref.datum == B and source == "--gt-datum"


def _ate_rows(output: str) -> list[str]:
    return [ln for ln in output.splitlines() if "ATE " in ln and "RMSE" in ln]


def test_eval_cli_cross_datum_agrees_with_an_independent_computation(tmp_path):
    gt, est = make_drive(1500, seed=6)
    write_trajectory(_at(gt, A), tmp_path / "ground_truth.tum")
    moved = express_in(_at(est, A), B)
    write_trajectory(moved, tmp_path / "est.tum")
    r = runner.invoke(app, ["eval", str(tmp_path / "est.tum"), str(tmp_path / "ground_truth.tum"),
                            "--json", str(tmp_path / "r.json")])
    assert r.exit_code == 0, r.output
    res = json.loads((tmp_path / "r.json").read_text())
    # independent: read both files' numbers and datum lines with numpy/json, ECEF through pyproj
    def load(p):
        rows = np.loadtxt(p, comments="#")
        head = next(ln for ln in p.read_text().splitlines() if ln.startswith("# graphloc-datum "))
        return rows[:, 0], rows[:, 1:4], Datum.from_dict(json.loads(head.split(" ", 2)[2]))

    et, ep, ed = load(tmp_path / "est.tum")
    rt, rp, rd = load(tmp_path / "ground_truth.tum")
    absolute, aligned, n, _ = _independent_ate(et, _ecef_to_enu(rd, _enu_to_ecef(ed, ep)), rt, rp, 0.01)
    assert res["ate"]["n_matched"] == n == 1500
    assert abs(res["ate"]["absolute"]["rmse"] - absolute) < 1e-4
    assert abs(res["ate"]["se3"]["rmse"] - aligned) < 1e-4
    rows = _ate_rows(r.output)
    assert "ATE absolute (no alignment) RMSE" in rows[0]  # world-anchored: the absolute figure is the headline
    assert "ATE SE3-aligned RMSE" in rows[1]
    assert f"{absolute:.4f} m" in rows[0] and f"{aligned:.4f} m" in rows[1]
    assert "re-expressed" in r.output
    # the reference without its datum line: refused in one line, then accepted with --gt-datum or a manifest
    bare = tmp_path / "bare"
    bare.mkdir()
    write_trajectory(gt, bare / "ground_truth.tum")
    r2 = runner.invoke(app, ["eval", str(tmp_path / "est.tum"), str(bare / "ground_truth.tum")])
    assert r2.exit_code == 2 and "--gt-datum" in r2.output and "Traceback" not in r2.output
    r3 = runner.invoke(app, ["eval", str(tmp_path / "est.tum"), str(bare / "ground_truth.tum"), "--gt-datum",
                             f"{A.lat0},{A.lon0},{A.h0}", "--json", str(tmp_path / "r3.json")])
    assert r3.exit_code == 0, r3.output
    assert json.loads((tmp_path / "r3.json").read_text())["ate"]["absolute"]["rmse"] == pytest.approx(absolute, abs=1e-4)
    (bare / "manifest.json").write_text(json.dumps({"datum": A.to_dict()}))
    r4 = runner.invoke(app, ["eval", str(tmp_path / "est.tum"), str(bare / "ground_truth.tum"), "--json", str(tmp_path / "r4.json")])
    assert r4.exit_code == 0, r4.output
    assert json.loads((tmp_path / "r4.json").read_text())["ate"]["absolute"]["rmse"] == pytest.approx(absolute, abs=1e-4)
    r5 = runner.invoke(app, ["eval", str(tmp_path / "est.tum"), str(tmp_path / "ground_truth.tum"), "--gt-datum", "1,2,3"])
    assert r5.exit_code == 2 and "disagrees" not in r5.output and "--gt-datum says" in r5.output


def test_eval_cli_slam_run_headline_is_aligned(tmp_path):
    gt, est = make_drive(600, seed=7)
    write_trajectory(gt, tmp_path / "gt.tum")
    write_trajectory(est, tmp_path / "est.tum")  # no datum: a SLAM run in its own start frame
    r = runner.invoke(app, ["eval", str(tmp_path / "est.tum"), str(tmp_path / "gt.tum")])
    assert r.exit_code == 0, r.output
    rows = _ate_rows(r.output)
    assert "SE3-aligned" in rows[0] and "ATE absolute (unaligned, no datum) RMSE" in rows[1]
    assert "one local frame" in r.output
    write_trajectory(_at(gt, A), tmp_path / "gt_world.tum")
    r = runner.invoke(app, ["eval", str(tmp_path / "est.tum"), str(tmp_path / "gt_world.tum"), "--align", "none"])
    assert r.exit_code == 2 and "no unaligned comparison" in r.output
