"""Bad inputs to the command line and the daemon, each fed for real and held to its outcome in numbers:

a run owns its output folder (no file of an earlier run survives; someone else's folder is refused);
``graphloc eval`` compares every metric on one overlap, says how much of the reference that is, and drops
and counts repeated stamps; ``optimise`` refuses a bad ``-o`` or a ground truth with no time overlap in one
line, exit code 2, leaving no folder; a refused ``/map/export`` leaves nothing; ``graphloc info`` lists
every rejected record; a relocalization accepted just before a kill -9 is applied after the restart.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import subprocess
from functools import reduce
from pathlib import Path
from typing import Iterator

import httpx
import numpy as np
import pytest
from conftest import make_drive
from test_online_hardening import _tum, _wait_recovered
from test_online_server import BAG, CFG, Daemon
from typer.testing import CliRunner

from graphloc.cli import app
from graphloc.io.source import open_source
from graphloc.io.trajectory_files import read_trajectory, write_trajectory
from graphloc.online.journal import RELOCALIZED, Journal
from graphloc.online.protocol import decode, encode
from graphloc.online.replay import replay_messages
from graphloc.online.server import DaemonSettings
from graphloc.online.worker import build_estimator

runner = CliRunner()

# what an odometry-only run (no datum) writes, and nothing else
ODOM_RUN_FILES = ["config.yaml", "keyframes.tum", "report.html", "summary.json", "trajectory.kitti",
                  "trajectory.kitti.times.txt", "trajectory.tum"]


# -- tiny logs, written here ----------------------------------------------------------------------


def _nmea(body: str) -> str:
    return f"${body}*{reduce(lambda a, c: a ^ ord(c), body, 0):02X}\n"


def _ddmm(v: float, width: int) -> str:
    d = int(abs(v))
    return f"{d:0{width}d}{(abs(v) - d) * 60:07.4f}"


def _gga_rmc(i: int) -> tuple[str, str]:
    """A fix a second, 12:00:00 + i s on 31 March 2013, moving north-east at about 3 m/s."""
    lat, lon = 48.1 + i * 2e-5, 11.5 + i * 3e-5
    t = f"12{i // 60:02d}{i % 60:02d}.00"
    pos = f"{_ddmm(lat, 2)},N,{_ddmm(lon, 3)},E"
    return (_nmea(f"GPGGA,{t},{pos},1,08,0.9,520.0,M,47.0,M,,"),
            _nmea(f"GPRMC,{t},A,{pos},5.0,45.0,310313,,,A"))


def gnss_log(path: Path, n: int = 60) -> Path:
    path.write_text("".join(s for i in range(n) for s in _gga_rmc(i)))
    return path


def odom_log(path: Path, n: int = 200) -> Path:
    """CARMEN ODOM lines at 10 Hz from t = 1000 s, 0.5 m/s straight ahead: no GNSS, no datum."""
    path.write_text("".join(f"ODOM {0.05 * i:.4f} 0.0 0.0 0.5 0.0 0.0 {1000 + 0.1 * i:.6f} host {1000 + 0.1 * i:.6f}\n"
                            for i in range(n)))
    return path


def _listing(folder: Path) -> list[str]:
    return sorted(os.listdir(folder))


def _error_lines(output: str) -> list[str]:
    return [ln for ln in output.splitlines() if ln.startswith("error:")]


# -- a run owns its output folder --------------------------------------------------------------


def test_a_run_replaces_its_folder_whole_and_refuses_someone_elses(tmp_path):
    gnss, odom = gnss_log(tmp_path / "fixes.nmea"), odom_log(tmp_path / "wheels.clf")
    run = tmp_path / "run"
    r = runner.invoke(app, ["optimise", str(gnss), "--sensors", "gnss", "-o", str(run)])
    assert r.exit_code == 0, r.output
    assert {"trajectory.geojson", "trajectory.kitti.datum.json"} <= set(_listing(run))
    (run / "map.ply").write_bytes(b"ply\n")  # what a LiDAR run would have left there too

    r = runner.invoke(app, ["optimise", str(odom), "--sensors", "odom", "-o", str(run)])
    assert r.exit_code == 0, r.output
    assert _listing(run) == ODOM_RUN_FILES  # no geojson, no datum sidecar, no map of the earlier run
    assert read_trajectory(run / "trajectory.kitti").datum is None  # reads back in the odometry frame it is in
    summary = json.loads((run / "summary.json").read_text())
    assert sorted(Path(p).name for p in summary["files"].values()) == sorted(
        ["trajectory.tum", "trajectory.kitti", "keyframes.tum", "config.yaml", "summary.json", "report.html"])
    assert all(Path(p).parent == run for p in summary["files"].values())  # named where they are, not staged
    assert _listing(tmp_path) == ["fixes.nmea", "run", "wheels.clf"]  # no staging folder left beside it

    # a folder with someone else's files: refused, untouched; --overwrite replaces it whole
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep me\n")
    r = runner.invoke(app, ["optimise", str(odom), "--sensors", "odom", "-o", str(mine)])
    assert r.exit_code == 2 and len(_error_lines(r.output)) == 1
    assert "not empty and not an earlier graphloc run" in r.output and "--overwrite" in r.output
    assert _listing(mine) == ["notes.txt"] and (mine / "notes.txt").read_text() == "keep me\n"
    r = runner.invoke(app, ["optimise", str(odom), "--sensors", "odom", "-o", str(mine), "--overwrite"])
    assert r.exit_code == 0, r.output
    assert _listing(mine) == ODOM_RUN_FILES
    assert _listing(tmp_path) == ["fixes.nmea", "mine", "run", "wheels.clf"]


# -- eval: one overlap for every metric, repeated stamps counted --------------------------------


def _eval(tmp_path: Path, est: Path, ref: Path, *args: str) -> tuple[dict, str]:
    out = tmp_path / "r.json"
    r = runner.invoke(app, ["eval", str(est), str(ref), "--json", str(out), *args])
    assert r.exit_code == 0, r.output
    return json.loads(out.read_text()), r.output


def _with_line_repeated(src: Path, dst: Path, k: int) -> Path:
    """``src`` with its k-th pose line written twice (the same stamp twice)."""
    lines = src.read_text().splitlines(keepends=True)
    at = [i for i, ln in enumerate(lines) if not ln.startswith("#")][k]
    dst.write_text("".join(lines[: at + 1] + [lines[at]] + lines[at + 1:]))
    return dst


def test_eval_on_one_overlap_with_repeated_stamps_counted(tmp_path):
    gt, est = make_drive(3000, seed=5)  # 10 Hz from t = 1000 s, 300 s
    write_trajectory(gt, tmp_path / "gt.tum")
    write_trajectory(gt.subset(np.arange(1000)), tmp_path / "gt_first.tum")
    write_trajectory(est.subset(np.arange(1000)), tmp_path / "est_first.tum")
    write_trajectory(est, tmp_path / "est.tum")
    dup = _with_line_repeated(tmp_path / "gt.tum", tmp_path / "gt_dup.tum", 1500)

    # the first 1000 of 3000 poses: a third of the reference, and the ordered NN on that third alone
    short, printed = _eval(tmp_path, tmp_path / "est_first.tum", tmp_path / "gt.tum")
    ov = short["overlap"]
    assert (ov["reference_poses"], ov["estimate_poses"], ov["n_ref"], ov["n_est"]) == (1000, 1000, 3000, 1000)
    assert ov["reference_fraction"] == pytest.approx(99.9 / 299.9, abs=1e-9)
    assert "overlap with the reference" in printed and "33.3 %" in printed
    assert short["n_matched"] == 1000 and short["ordered_nn_poses"] == {"estimate": 1000, "reference": 1000,
                                                                          "thinning_bin_s": 0.0}
    cut, _ = _eval(tmp_path, tmp_path / "est_first.tum", tmp_path / "gt_first.tum")  # the reference cut by hand
    assert short["ordered_nn_m"] == cut["ordered_nn_m"] and short["ate_m"] == cut["ate_m"]
    assert short["ordered_nn_m"]["mean"] < 0.5  # not 42 m: the estimate is not stretched over the whole drive
    # the reference's own first third as the estimate: zero by every metric
    exact, _ = _eval(tmp_path, tmp_path / "gt_first.tum", tmp_path / "gt.tum", "--align", "none")
    assert exact["ate_m"]["max"] == 0.0 and exact["ordered_nn_m"]["max"] == 0.0

    # one reference line twice: dropped and counted, every figure as without it
    for est_file in ("est.tum", "est_first.tum"):
        clean, _ = _eval(tmp_path, tmp_path / est_file, tmp_path / "gt.tum")
        twice, printed = _eval(tmp_path, tmp_path / est_file, dup)
        assert twice["rejected"] == {"estimate": {}, "reference": {"duplicate_stamp": 1}}
        assert clean["rejected"] == {"estimate": {}, "reference": {}}
        assert twice["n_ref"] == 3000 and twice["overlap"]["n_ref"] == 3000
        for key in ("ate_m", "ordered_nn_m", "rpe", "kitti_relative", "n_matched"):
            assert twice[key] == clean[key], key
        assert "reference poses dropped" in printed and "duplicate_stamp x1" in printed
    # the same stamp twice in the estimate: counted on its side
    both, _ = _eval(tmp_path, _with_line_repeated(tmp_path / "est.tum", tmp_path / "est_dup.tum", 10), dup)
    assert both["rejected"] == {"estimate": {"duplicate_stamp": 1}, "reference": {"duplicate_stamp": 1}}
    assert both["n_est"] == 3000 and both["n_matched"] == 3000


def test_eval_thins_both_tracks_on_one_time_grid(tmp_path):
    """6000 poses each, one reference line repeated: both are thinned by one time grid, so the reference's
    own copy as the estimate stays at zero (each thinned by its own stride, the two kept different poses)."""
    gt, _ = make_drive(6000, seed=2, dt=0.05)
    write_trajectory(gt, tmp_path / "gt.tum")
    dup = _with_line_repeated(tmp_path / "gt.tum", tmp_path / "gt_dup.tum", 2999)
    res, _ = _eval(tmp_path, tmp_path / "gt.tum", dup, "--align", "none")
    assert res["rejected"]["reference"] == {"duplicate_stamp": 1}
    n = res["ordered_nn_poses"]
    assert n["estimate"] == n["reference"] == 3000 and n["thinning_bin_s"] > 0
    assert res["ordered_nn_m"]["max"] == 0.0 and res["ate_m"]["max"] == 0.0


# -- optimise: a bad -o or a ground truth with no time overlap, before anything is written -------


@contextlib.contextmanager
def _read_only(folder: Path) -> Iterator[None]:
    """``folder`` unwritable for this process: mode 0555, and for root (whom modes do not stop) immutable."""
    folder.mkdir()
    folder.chmod(0o555)
    immutable = False
    try:
        probe = folder / "probe"
        try:
            probe.write_text("")
        except OSError:
            pass
        else:
            probe.unlink()
            immutable = subprocess.run(["chattr", "+i", str(folder)], capture_output=True).returncode == 0
            if not immutable:
                pytest.skip("this user writes into a 0555 folder and cannot make one immutable")
        yield
    finally:
        if immutable:
            subprocess.run(["chattr", "-i", str(folder)], check=True)
        folder.chmod(0o755)


def test_optimise_refuses_a_bad_output_or_ground_truth_in_one_line(tmp_path):
    odom = odom_log(tmp_path / "wheels.clf")
    a_file = tmp_path / "notes.txt"
    a_file.write_text("not a folder\n")

    def optimise(*args: str):
        return runner.invoke(app, ["optimise", str(odom), "--sensors", "odom", *args])

    r = optimise("-o", str(a_file))
    assert r.exit_code == 2 and _error_lines(r.output) == [f"error: {a_file}: exists and is a file, not a folder "
                                                           "(-o takes an output folder)"]
    assert a_file.read_text() == "not a folder\n"

    ro = tmp_path / "ro"
    with _read_only(ro):
        for target in (ro / "run", ro / "a" / "b"):
            r = optimise("-o", str(target))
            assert r.exit_code == 2, r.output
            (line,) = _error_lines(r.output)
            assert line.startswith(f"error: {target}: cannot write the output folder in {ro} (")
            assert _listing(ro) == []

    # ground truth before the log: known from the log's first messages, refused before the run
    (tmp_path / "gt_before.tum").write_text("0 0 0 0 0 0 0 1\n10 1 0 0 0 0 0 1\n")
    r = optimise("--gt", str(tmp_path / "gt_before.tum"), "-o", str(tmp_path / "run1"))
    assert r.exit_code == 2, r.output
    (line,) = _error_lines(r.output)
    assert "no time overlap with" in line and "the ground truth spans 0.000 .. 10.000 s" in line
    assert "the log starts at 1000.000 s" in line and "nothing was run" in line
    assert "keyframes" not in r.output  # it did not run
    # ground truth after the log: known when the run's last pose is, refused before anything is written
    (tmp_path / "gt_after.tum").write_text("5000 0 0 0 0 0 0 1\n5010 1 0 0 0 0 0 1\n")
    r = optimise("--gt", str(tmp_path / "gt_after.tum"), "-o", str(tmp_path / "new" / "run2"))
    assert r.exit_code == 2, r.output
    (line,) = _error_lines(r.output)
    assert "no time overlap with the run: its poses span 1000.000 .. 1019.900 s" in line and "nothing written" in line
    # nothing left: no run folder, no staging folder, not even the parent made for one
    assert _listing(tmp_path) == ["gt_after.tum", "gt_before.tum", "notes.txt", "ro", "wheels.clf"]


# -- info lists every rejected record ------------------------------------------------------------


def test_info_lists_every_rejected_record_with_its_reason(tmp_path):
    lines = [s for i in range(20) for s in _gga_rmc(i)]
    bad = {3, 7, 11, 15, 19, 23, 27}  # seven sentences with a wrong checksum: more than a report keeps
    for k in bad:
        lines[k] = lines[k][:-3] + ("00" if not lines[k].endswith("00\n") else "01") + "\n"
    lines.insert(30, "garbage line\n")
    log = tmp_path / "bad.nmea"
    log.write_text("".join(lines))
    r = runner.invoke(app, ["info", str(log)])
    assert r.exit_code == 0, r.output
    listed = [ln.strip() for ln in r.output.splitlines() if ln.startswith("  ") and ": bad.nmea:" in ln]
    assert sorted(listed) == sorted([f"bad_checksum: bad.nmea:{k + 1}" for k in bad] + ["not_a_sentence: bad.nmea:31"])
    assert "rejected records (8), each with its reason:" in r.output


# -- the daemon: a refused export leaves nothing; a relocalization survives a kill -9 -------


@pytest.fixture(scope="module")
def husky():
    return open_source(BAG).read_all()


def test_refused_map_export_leaves_nothing(tmp_path, husky):
    state = tmp_path / "state"
    d = Daemon(state, "--config", str(CFG), "--sensors", "odom,imu").start()
    url = f"http://127.0.0.1:{d.port}/map/export"
    try:
        before = _listing(state)
        r = httpx.post(url, timeout=10)
        assert r.status_code == 409 and "nothing to export yet" in r.json()["detail"]
        assert _listing(state) == before and "map_export" not in before  # no folder, no staging folder
        asyncio.run(replay_messages(husky[:400], d.url, rate=0.0))
        _wait_recovered(d, 400)
        rows = len(_tum(d))
        r = httpx.post(url, timeout=10)
        assert r.status_code == 200, r.text
    finally:
        d.stop()
    assert Path(r.json()["folder"]) == state / "map_export"
    assert _listing(state / "map_export") == ["summary.json", "trajectory.tum"]
    assert json.loads((state / "map_export" / "summary.json").read_text())["n_keyframes"] == rows >= 2
    assert not [n for n in _listing(state) if n.startswith(".")]


def _in_process(msgs: list, reloc_after: int, east_m: float, sigmas: list[float]) -> tuple[np.ndarray, np.ndarray]:
    """The daemon's estimator (worker.build_estimator, frames decoded as the worker decodes them) fed in this
    process, relocalized after message ``reloc_after`` to its last keyframe pose moved ``east_m`` east: the
    keyframe (t, x, y, z) rows, and the pose given."""
    est = build_estimator(DaemonSettings(config=str(CFG), sensors=["odom", "imu"]).spec(), record_trajectory=False)
    rows, last, P = [], None, None
    for seq, m in enumerate(msgs, 1):
        for p in est.push(decode(encode(m, seq)).msg, early=lambda p: None):
            if p.source == "keyframe":
                rows.append([p.t, *p.pose[:3, 3]])
                last = p.pose
        if seq == reloc_after:
            P = last.copy()
            P[:3, 3] += [east_m, 0.0, 0.0]
            est.relocalize(P, sigmas)
    return np.asarray(rows), P


def test_relocalization_accepted_then_kill9_is_applied_after_the_restart(tmp_path, husky):
    """kill -9 right after POST /relocalize answered, before any message let the estimator apply it (it is
    applied at the next keyframe): after the restart the trajectory is the one the relocalization gives."""
    msgs, sig = husky[:1600], [0.01, 0.01, 0.01, 0.05, 0.05, 0.05]
    want, P = _in_process(msgs, 1000, 50.0, sig)  # 50 m east of where the robot thinks it is
    state = tmp_path / "state"
    d = Daemon(state, "--config", str(CFG), "--sensors", "odom,imu").start()
    try:
        asyncio.run(replay_messages(msgs[:1000], d.url, rate=0.0))
        _wait_recovered(d, 1000)
        n_before = len(_tum(d))
        r = httpx.post(f"http://127.0.0.1:{d.port}/relocalize", timeout=10, json={"pose": P.ravel().tolist(), "sigmas": sig})
        assert r.status_code == 200 and r.json() == {"status": "queued", "journaled": True, "after_seq": 1000}
        d.kill9()
        j = Journal(state)  # on disk at the kill: the relocalization after message 1000
        ctrl = list(j.control_records())
        j.close()
        assert [(s, st) for s, st, _ in ctrl] == [(1000, RELOCALIZED)]
        np.testing.assert_allclose(json.loads(ctrl[0][2])["pose"], P.ravel(), rtol=0, atol=1e-12)
        d.start()
        h = _wait_recovered(d, 1000)
        assert h["relocalizations"] == 1 and h["last_seq"] == 1000 and h["errors"] == []
        asyncio.run(replay_messages(msgs[1000:], d.url, rate=0.0))
        h = _wait_recovered(d, 1600)
        assert h["relocalizations"] == 1 and h["last_seq"] == 1600 and h["errors"] == []
        got = _tum(d)
    finally:
        d.stop()
    assert got.shape[0] == len(want) > n_before
    np.testing.assert_array_equal(got[:, 0], want[:, 0])
    np.testing.assert_allclose(got[:, 1:4], want[:, 1:4], rtol=0, atol=1e-3)  # /map's rows are float32
    step = np.linalg.norm(got[n_before, 1:4] - got[n_before - 1, 1:4])
    assert step > 20.0  # the first keyframe after it was moved toward the given pose
