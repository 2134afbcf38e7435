"""results.mcap read back with the mcap library and decoded with protobuf: the counts, times and poses of the
run it came from, the layers of a scene with known numbers, and bad input refused with a reason."""

import json

import foxglove
import numpy as np
import pytest
from conftest import BUNDLED

from graphloc.config import load_config
from graphloc.geo import Datum
from graphloc.io.mcap_results import TOPICS, RunScene, read_results_mcap, write_results_mcap
from graphloc.io.source import open_source
from graphloc.pipeline import OfflinePipeline
from graphloc.rotations import quat_xyzw
from graphloc.run_outputs import write_run_outputs

BAG = BUNDLED / "bags" / "husky_test1.bag"
CFG = BUNDLED / "configs" / "husky.yaml"


def _ns(t: float) -> int:
    s = int(np.floor(t))
    return s * 1_000_000_000 + int(round((t - s) * 1e9))


@pytest.fixture(scope="module")
def husky_run(tmp_path_factory):
    res = OfflinePipeline(load_config(CFG), ["odom", "imu", "gnss"]).run(open_source(BAG).read_all())
    out = tmp_path_factory.mktemp("husky") / "run"
    summary = write_run_outputs(res, out, mcap=True)
    return res, out, summary


def test_husky_results_round_trip(husky_run):
    res, out, summary = husky_run
    assert summary["files"]["mcap"] == str(out / "results.mcap")
    msgs, meta = read_results_mcap(out / "results.mcap")
    traj = res.dense_trajectory()
    gnss = res.frontends["gnss"]
    used = gnss.attached()
    gated = [f for f in gnss.fixes if f.factor is None]
    n = len(traj)
    want = {TOPICS["pose"]: n, TOPICS["tf"]: n, TOPICS["route_fix"]: n, TOPICS["keyframes"]: 1,
            TOPICS["rejections"]: 1, TOPICS["gnss"]: len(used), TOPICS["gnss_rejected"]: len(gated)}
    assert {k: len(v) for k, v in msgs.items()} == want
    assert summary["mcap_messages"] == want
    assert len(gated) == res.rejected()["gnss"]["gated_chi2"] == 5  # the batch gate's count on this log

    # every pose at its log time, to the nanosecond, with the trajectory's position and rotation
    poses = msgs[TOPICS["pose"]]
    assert [t for t, _ in poses] == [_ns(t) for t in traj.timestamps]
    for (t_ns, m), T in zip(poses[:: 97], traj.poses[:: 97]):
        assert m.timestamp.seconds * 1_000_000_000 + m.timestamp.nanos == t_ns
        assert m.frame_id == "world"
        p = m.pose.position
        assert np.allclose([p.x, p.y, p.z], T[:3, 3], atol=1e-9)
        q = m.pose.orientation
        assert abs(abs(np.dot([q.x, q.y, q.z, q.w], quat_xyzw(T[:3, :3]))) - 1.0) < 1e-12
    tf_last = msgs[TOPICS["tf"]][-1][1]
    assert (tf_last.parent_frame_id, tf_last.child_frame_id) == ("world", "body")
    assert np.allclose([tf_last.translation.x, tf_last.translation.y], traj.positions[-1, :2], atol=1e-9)
    kf = msgs[TOPICS["keyframes"]][0][1]
    assert len(kf.poses) == len(res.trajectory)
    assert np.allclose([kf.poses[-1].position.x, kf.poses[-1].position.y], res.trajectory.positions[-1, :2])

    # fixes in WGS84 through the run's datum: back at their ENU within a millimetre, at their own times
    datum = traj.datum
    assert json.loads(meta["graphloc"]["datum"]) == datum.to_dict()
    fixes = msgs[TOPICS["gnss"]]
    assert [t for t, _ in fixes] == [_ns(f.t) for f in used]
    for (_, m), f in list(zip(fixes, used))[:: 50]:
        enu = datum.to_enu(m.latitude, m.longitude, m.altitude)
        assert np.linalg.norm(enu - f.enu) < 1e-3
        assert np.allclose(np.reshape(m.position_covariance, (3, 3)), f.cov)
        assert abs(m.latitude - f.latlon[0]) < 1e-8 and abs(m.longitude - f.latlon[1]) < 1e-8
    route_end = msgs[TOPICS["route_fix"]][-1][1]
    assert np.linalg.norm(datum.to_enu(route_end.latitude, route_end.longitude, route_end.altitude)
                          - traj.positions[-1]) < 1e-3
    rej = msgs[TOPICS["rejections"]][0][1]
    assert rej["by_source"]["gnss"] == {"gated_chi2": 5} and rej["total"] == sum(
        sum(d.values()) for d in res.rejected().values())


def _scene(datum=Datum(48.1, 11.5, 500.0)) -> RunScene:
    rng = np.random.default_rng(3)
    t = 100.0 + 0.1 * np.arange(20)
    poses = np.tile(np.eye(4), (20, 1, 1))
    poses[:, 0, 3] = np.arange(20) * 0.5
    seg = np.array([[[0, 5, 0], [4, 5, 0]], [[4, 5, 0], [4, 9, 0]], [[10, -3, 0], [12, -3, 0]]], float)
    return RunScene(t, poses, datum=datum, keyframe_times=t[::5], keyframe_poses=poses[::5],
                    fixes_used=np.column_stack([t[::4], poses[::4, :3, 3]]), fixes_used_cov=np.tile(np.eye(3), (5, 1, 1)),
                    points=rng.uniform(-50, 50, (300, 3)), segments=seg, edges=seg + [0.1, 0.2, 0.0],
                    outlines=[np.array([[0, 0], [10, 0], [10, 8], [0, 8], [0, 0]], float),
                              np.array([[20, 0], [25, 0], [25, 5]], float)],
                    cones=np.array([[1, 2, 0], [3, 4, 0], [5, 6, 0], [7, 8, 0]], float),
                    cone_colours=["blue", "yellow", "orange", "unknown"], rejections={"gnss": {"nan_position": 2}})


def test_scene_layers_decode_to_their_numbers(tmp_path):
    sc = _scene()
    counts = write_results_mcap(sc, tmp_path / "s.mcap")
    msgs, _ = read_results_mcap(tmp_path / "s.mcap")
    assert counts == {k: len(v) for k, v in msgs.items()}
    for topic in ("map", "buildings", "matched_lines", "cones", "keyframes", "rejections"):
        (t_ns, _), = msgs[TOPICS[topic]]
        assert t_ns == 100_000_000_000  # the whole-run layers at the first pose's time
    pc = msgs[TOPICS["map"]][0][1]
    assert pc.point_stride == 12 and [f.name for f in pc.fields] == ["x", "y", "z"]
    assert np.allclose(np.frombuffer(pc.data, "<f4").reshape(-1, 3), sc.points, atol=1e-4)
    lines = {e.id: e for e in msgs[TOPICS["matched_lines"]][0][1].entities}
    got = np.array([[p.x, p.y, p.z] for p in lines["prior_edges"].lines[0].points]).reshape(-1, 2, 3)
    assert np.allclose(got, sc.edges) and len(lines["scan_segments"].lines[0].points) == 6
    rings = msgs[TOPICS["buildings"]][0][1].entities[0].lines
    assert [len(r.points) for r in rings] == [5, 3]
    cones = msgs[TOPICS["cones"]][0][1].entities[0].cylinders
    assert len(cones) == 4
    assert (cones[0].color.b, cones[1].color.r, cones[1].color.g) == pytest.approx((1.0, 1.0, 0.85))
    assert np.allclose([cones[2].pose.position.x, cones[2].pose.position.y], [5, 6])
    assert len(msgs[TOPICS["gnss"]]) == 5 and TOPICS["gnss_rejected"] not in msgs


def test_no_datum_leaves_location_fixes_out_and_says_why(tmp_path):
    counts = write_results_mcap(_scene(datum=None), tmp_path / "s.mcap")
    _, meta = read_results_mcap(tmp_path / "s.mcap")
    assert TOPICS["route_fix"] not in counts and TOPICS["gnss"] not in counts
    assert counts[TOPICS["pose"]] == 20
    assert json.loads(meta["graphloc"]["notes"]) == ["no datum: the GNSS fixes and the route are not written as LocationFix"]


def test_bad_times_refused_before_writing(tmp_path):
    sc = _scene()
    sc.times = sc.times.copy()
    sc.times[3] = np.nan
    with pytest.raises(ValueError, match="1 pose times are negative or not finite"):
        write_results_mcap(sc, tmp_path / "bad.mcap")
    assert not (tmp_path / "bad.mcap").exists()
    sc.times = np.zeros(0)
    with pytest.raises(ValueError, match="no poses"):
        write_results_mcap(sc, tmp_path / "bad.mcap")


def test_own_context_keeps_other_sinks_out(tmp_path):
    """A recording on the SDK's global context, open meanwhile, gets none of the results' messages."""
    other = foxglove.open_mcap(tmp_path / "global.mcap")
    try:
        write_results_mcap(_scene(), tmp_path / "s.mcap")
        foxglove.log("/elsewhere", {"x": 1})
    finally:
        other.close()
    got, _ = read_results_mcap(tmp_path / "global.mcap")
    assert set(got) == {"/elsewhere"}
    mine, _ = read_results_mcap(tmp_path / "s.mcap")
    assert "/elsewhere" not in mine


def test_layout_opens_the_topics_written():
    """docs/foxglove_layout.json names only topics the results and the live view publish, and shows each layer."""
    from conftest import REPO

    lay = json.loads((REPO / "docs" / "foxglove_layout.json").read_text())
    panels = lay["configById"]
    assert {k.split("!")[0] for k in panels} == {"3D", "map", "Plot", "RawMessages"}
    tree = json.dumps(lay["layout"])
    assert all(k in tree for k in panels)  # every configured panel is placed
    three = panels["3D!graphloc3d"]
    assert set(three["topics"]) == {TOPICS[k] for k in ("map", "pose", "pose_imu", "keyframes", "buildings",
                                                          "matched_lines", "cones")}
    assert three["followTf"] == "body"
    m = panels["map!graphlocmap"]
    assert m["followTopic"] == TOPICS["route_fix"] and set(m["topicColors"]) == {
        TOPICS["route_fix"], TOPICS["gnss"], TOPICS["gnss_rejected"]}
    plotted = {p["value"].split(".")[0] for p in panels["Plot!graphlocplot"]["paths"]}
    assert plotted == {TOPICS["pose"], TOPICS["rejections"]}
    assert panels["RawMessages!graphlocraw"]["topicPath"] == TOPICS["rejections"]
