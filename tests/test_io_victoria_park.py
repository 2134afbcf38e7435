"""Victoria Park (GTSAM's real tree-landmark log) as a registered log format."""

import gtsam
import pytest

from graphloc.core.rejections import LogReadError
from graphloc.io.source import open_source
from graphloc.io.victoria_park import VictoriaParkLog, read_victoria_park


def test_open_source_finds_the_format_and_yields_every_pose_and_sighting():
    path = gtsam.findExampleDataFile("victoria_park.txt")
    src = open_source(path)
    assert isinstance(src, VictoriaParkLog) and src.name == "victoria_park"
    msgs = src.read_all()
    vp = read_victoria_park(path)
    lines = open(path).read().splitlines()
    n_odo = sum(ln.startswith("ODOMETRY") for ln in lines)
    n_lm = sum(ln.startswith("LANDMARK") for ln in lines)
    assert src.counts["odom"] == vp.n_poses == n_odo + 1  # a chain of n steps has n + 1 poses
    assert src.counts["landmark"] == len(vp.obs_id) == n_lm
    assert all(a.t <= b.t for a, b in zip(msgs, msgs[1:]))


def test_a_broken_chain_names_its_line(tmp_path):
    p = tmp_path / "vp.txt"
    p.write_text("ODOMETRY 0 1 1 0 0 1 0 0 1 0 1\nODOMETRY 3 4 1 0 0 1 0 0 1 0 1\n")
    with pytest.raises(LogReadError, match="line 2"):
        open_source(p).read_all()
