"""`graphloc optimise` on a log with raw GNSS and no --sensors: the raw path by default, end to end."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
from typer.testing import CliRunner

from graphloc.cli import app
from graphloc.geo import Datum
from graphloc.io.trajectory_files import read_trajectory

RAW = Path(__file__).resolve().parents[1] / "data" / "gnss_raw"
runner = CliRunner()


def test_optimise_a_phone_log_fuses_its_pseudoranges_by_default(tmp_path):
    out = tmp_path / "run"
    r = runner.invoke(app, ["optimise", str(RAW / "gsdc2022_device_gnss.csv"), "-o", str(out)])
    assert r.exit_code == 0, r.output
    s = json.loads((out / "summary.json").read_text())
    assert s["sensors"] == ["raw_gnss"] and s["n_keyframes"] == 6
    # the clean file's own screening counts (per signal row), each with its reason
    assert s["rejected"]["raw_gnss"] == {"below_elevation_mask": 12, "bad_pseudorange": 80}
    tr = read_trajectory(out / "trajectory.tum")
    with open(RAW / "gsdc2022_ground_truth.csv") as fh:
        gt = [(int(row["UnixTimeMillis"]) / 1e3, float(row["LatitudeDegrees"]), float(row["LongitudeDegrees"]))
              for row in csv.DictReader(fh)]
    t, lat, lon = (np.array(c) for c in zip(*gt))
    dat = Datum.from_dict(s["datum"])
    enu = np.atleast_2d(dat.to_enu(np.interp(tr.timestamps, t, lat), np.interp(tr.timestamps, t, lon), 0.0))
    err = np.linalg.norm(tr.positions[:, :2] - enu[:, :2], axis=1)
    # the phone's own WLS baseline in this file is 2.52 m off on average (ground truth at 0.1 m); the raw graph
    # (pseudorange + Doppler) measured 0.71 m through optimise: bound halfway between the two
    assert err.mean() < 1.6, err


def test_optimise_mcap_flag_writes_the_run_as_mcap(tmp_path):
    from graphloc.io.mcap_results import TOPICS, read_results_mcap

    out = tmp_path / "run"
    r = runner.invoke(app, ["optimise", str(RAW / "gsdc2022_device_gnss.csv"), "-o", str(out), "--mcap"])
    assert r.exit_code == 0, r.output
    s = json.loads((out / "summary.json").read_text())
    msgs, _ = read_results_mcap(out / "results.mcap")
    assert len(msgs[TOPICS["pose"]]) == s["n_poses"] == 6 and s["mcap_messages"][TOPICS["pose"]] == 6
    tr = read_trajectory(out / "trajectory.tum")
    p = msgs[TOPICS["pose"]][-1][1].pose.position
    assert np.allclose([p.x, p.y, p.z], tr.positions[-1], atol=1e-6)
