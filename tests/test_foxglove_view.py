"""The Foxglove live view read back with a WebSocket client (foxglove.sdk.v1, the SDK's name for the
foxglove.websocket.v1 protocol): subscribe, decode the binary message frames with the advertised protobuf
schemas, check the numbers; the token rule; a daemon replay."""

import asyncio
import base64
import json
import os
import struct
import subprocess
import sys
import time
from dataclasses import dataclass, field

import httpx
import numpy as np
import pytest
from conftest import BUNDLED, REPO
from test_online_server import _free_port

from graphloc.geo import Datum
from graphloc.io.mcap_results import TOPICS, protobuf_decoder
from graphloc.online.foxglove_view import SUBPROTOCOL, FoxgloveView, token_ok
from graphloc.online.state import PoseOut, TrajectoryLog

BAG = BUNDLED / "bags" / "husky_test1.bag"
CFG = BUNDLED / "configs" / "husky.yaml"
TOKEN = "test-token-0123456789"
DATUM = Datum(48.1, 11.5, 500.0)


async def collect(url: str, topics: list[str], done, timeout: float = 30.0, headers=None, tick=None) -> dict:
    """Subscribe to ``topics`` and decode what comes until ``done(got)`` or the timeout; ``tick()`` runs between
    frames (the test's stand-in for the daemon's loop turning)."""
    import websockets

    got: dict[str, list] = {t: [] for t in topics}
    async with websockets.connect(url, subprotocols=[SUBPROTOCOL], additional_headers=headers or {},
                                  max_size=None, close_timeout=0.5) as ws:
        assert ws.subprotocol == SUBPROTOCOL
        subs, decoders, deadline = {}, {}, time.monotonic() + timeout
        while time.monotonic() < deadline and not done(got):
            if tick is not None:
                tick()
            try:
                frame = await asyncio.wait_for(ws.recv(), 0.05)
            except asyncio.TimeoutError:
                continue
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg["op"] == "advertise":
                    want = []
                    for c in msg["channels"]:
                        if c["topic"] in got and c["topic"] not in subs.values():
                            sid = len(subs) + 1
                            subs[sid] = c["topic"]
                            if c["encoding"] == "protobuf":
                                decoders[sid] = protobuf_decoder(c["schemaName"], base64.b64decode(c["schema"]))
                            else:
                                decoders[sid] = json.loads
                            want.append({"id": sid, "channelId": c["id"]})
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": want}))
                continue
            if frame[0] != 1:  # 2: the server's time (Capability.Time), not a message
                continue
            sid, t_ns = struct.unpack_from("<IQ", frame, 1)
            if sid in subs:
                got[subs[sid]].append((t_ns, decoders[sid](frame[13:])))
    return got


@dataclass
class State:
    """A daemon's view state with known numbers (the attributes FoxgloveView reads)."""

    trajectory: TrajectoryLog = field(default_factory=TrajectoryLog)
    last_pose: PoseOut = None
    last_imu_pose: PoseOut = None
    datum: dict = field(default_factory=DATUM.to_dict)
    prior_rings: list = field(default_factory=lambda: [[[0, 0], [10, 0], [10, 8], [0, 8], [0, 0]]])
    scene: dict = None
    n: int = 0

    def all_rejections(self):
        return {"server": {"seq_gap": 2}, "gnss": {"gated_chi2_online": self.n}}

    def step(self) -> None:
        """One more keyframe (x = n m), an IMU pose 5 cm ahead of it, a fix and a scene snapshot."""
        self.n += 1
        t = 1000.0 + 0.1 * self.n
        T = np.eye(4)
        T[:3, 3] = [self.n, 2.0, 0.5]
        self.trajectory.add(PoseOut(t, T))
        Ti = T.copy()
        Ti[0, 3] += 0.05
        self.last_pose = self.last_imu_pose = PoseOut(t + 0.01, Ti, source="imu")
        self.scene = {"id": self.n, "fixes_used": np.array([[t, self.n, 2.0, 0.0]]),
                      "fixes_rejected": np.zeros((0, 4)), "points": np.array([[1, 2, 3], [4, 5, 6.5]], float) + self.n,
                      "segments": np.array([[[0, 5, 0], [4, 5, 0]]], float), "edges": np.array([[[0, 5.1, 0], [4, 5.1, 0]]], float),
                      "cones": np.array([[1, 2, 0]], float), "cone_colours": ["yellow"]}


ALL = [TOPICS[k] for k in ("pose", "pose_imu", "tf", "keyframes", "route_fix", "gnss", "map", "buildings",
                           "matched_lines", "cones", "rejections")]


def _enough(got: dict) -> bool:
    return all(len(v) >= 1 for v in got.values()) and len(got[TOPICS["pose"]]) >= 3


def test_every_channel_decodes_to_the_state_it_was_read_from():
    st = State()
    st.step()
    view = FoxgloveView(st, port=0, rate_hz=50, scene_every_s=0.01).start()
    try:
        def tick():
            st.step()
            view.publish_once()

        got = asyncio.run(collect(f"ws://127.0.0.1:{view.port}/", ALL, _enough, tick=tick))
    finally:
        view.stop()
    assert _enough(got), {k: len(v) for k, v in got.items()}
    # keyframe k sits at x = k m: each published pose is one the trajectory held, at its own log time
    for t_ns, m in got[TOPICS["pose"]]:
        k = round(m.pose.position.x)
        assert t_ns == round((1000.0 + 0.1 * k) * 1e9)
        assert (m.pose.position.y, m.pose.position.z, m.frame_id) == (2.0, 0.5, "world")
        assert m.pose.orientation.w == pytest.approx(1.0)
    for t_ns, m in got[TOPICS["pose_imu"]]:
        k = round(m.pose.position.x - 0.05)
        assert m.pose.position.x == pytest.approx(k + 0.05) and t_ns == round((1000.0 + 0.1 * k + 0.01) * 1e9)
    tf = got[TOPICS["tf"]][-1][1]
    assert (tf.parent_frame_id, tf.child_frame_id) == ("world", "body")
    fix = got[TOPICS["gnss"]][0][1]
    k = fix.timestamp.seconds - 1000  # t = 1000 + 0.1 k: whole seconds tell k only roughly; use the position
    enu = DATUM.to_enu(fix.latitude, fix.longitude, fix.altitude)
    assert abs(enu[1] - 2.0) < 1e-6 and abs(enu[0] - round(enu[0])) < 1e-6 and k >= 0
    route = got[TOPICS["route_fix"]][-1][1]
    assert abs(DATUM.to_enu(route.latitude, route.longitude, route.altitude)[1] - 2.0) < 1e-6
    pc = got[TOPICS["map"]][-1][1]
    pts = np.frombuffer(pc.data, "<f4").reshape(-1, 3)
    assert np.allclose(pts[1] - pts[0], [3, 3, 3.5])
    kf = got[TOPICS["keyframes"]][-1][1]
    assert [p.position.x for p in kf.poses] == list(range(1, len(kf.poses) + 1))
    rings = got[TOPICS["buildings"]][0][1].entities[0].lines
    assert len(rings) == 1 and len(rings[0].points) == 5
    lines = {e.id: e for e in got[TOPICS["matched_lines"]][-1][1].entities}
    assert lines["prior_edges"].lines[0].points[0].y == pytest.approx(5.1)
    cone = got[TOPICS["cones"]][-1][1].entities[0].cylinders[0]
    assert (cone.color.r, cone.color.g) == pytest.approx((1.0, 0.85))
    rej = got[TOPICS["rejections"]][-1][1]
    assert rej["by_source"]["server"] == {"seq_gap": 2} and rej["total"] == 2 + rej["by_source"]["gnss"]["gated_chi2_online"]


def test_nothing_is_built_for_channels_nobody_watches():
    st = State()
    view = FoxgloveView(st, port=0, scene_every_s=0.01).start()
    try:
        for _ in range(5):
            st.step()
            view.publish_once()
    finally:
        view.stop()
    assert view.published == {}


def test_token_rule():
    assert token_ok("/?token=" + TOKEN, {}, TOKEN) and token_ok("/", {"authorization": f"Bearer {TOKEN}"}, TOKEN)
    assert not token_ok("/", {}, TOKEN) and not token_ok("/?token=wrong", {}, TOKEN) and token_ok("/", {}, None)
    with pytest.raises(ValueError, match="not loopback"):
        FoxgloveView(State(), host="0.0.0.0", port=0)
    import websockets

    st = State()
    st.step()
    view = FoxgloveView(st, port=0, token=TOKEN, scene_every_s=0.01).start()
    try:
        async def refused():
            with pytest.raises(websockets.exceptions.InvalidStatus) as info:
                async with websockets.connect(f"ws://127.0.0.1:{view.port}/", subprotocols=[SUBPROTOCOL]):
                    pass
            return info.value.response.status_code

        assert asyncio.run(refused()) == 401

        def tick():
            st.step()
            view.publish_once()

        got = asyncio.run(collect(f"ws://127.0.0.1:{view.port}/?token={TOKEN}", [TOPICS["pose"]],
                                  lambda g: len(g[TOPICS["pose"]]) >= 2, tick=tick, timeout=20))
        assert len(got[TOPICS["pose"]]) >= 2
        assert view.stats()["relay_refused"] == 1
    finally:
        view.stop()


def test_daemon_replay_reaches_foxglove(tmp_path):
    """``graphloc serve --foxglove-port``: during a Husky replay a client gets the pose, the IMU-rate pose, the
    fixes and the rejection counts, and the poses are the ones the daemon's /map holds."""
    from graphloc.io.source import open_source
    from graphloc.online.replay import replay_messages

    port, fport = _free_port(), _free_port()
    cmd = [sys.executable, "-m", "graphloc.online.cli", "serve", "--port", str(port), "--state", str(tmp_path / "s"),
           "--config", str(CFG), "--sensors", "odom,imu,gnss", "--foxglove-port", str(fport)]
    env = {k: v for k, v in os.environ.items() if k != "GRAPHLOC_TOKEN"}
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                if httpx.get(f"http://127.0.0.1:{port}/health", timeout=5).json().get("status") == "ok":
                    break
            except (httpx.HTTPError, ValueError):
                pass
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.monotonic() < deadline, "daemon did not come up"
            time.sleep(0.2)
        msgs = open_source(BAG).read_all()[:2500]
        topics = [TOPICS[k] for k in ("pose", "pose_imu", "tf", "gnss", "route_fix", "keyframes", "rejections")]

        end = {"at": None}  # watch until 1.5 s after the replay drained (two scene periods)

        async def both():
            watch = asyncio.create_task(collect(f"ws://127.0.0.1:{fport}/", topics,
                                                lambda g: end["at"] is not None and time.monotonic() > end["at"],
                                                timeout=60))
            await asyncio.sleep(1.0)
            res = await replay_messages(msgs, f"ws://127.0.0.1:{port}/ws", rate=10.0)  # 59 s of log in ~6 s
            end["at"] = time.monotonic() + 1.5
            return res, await watch

        res, got = asyncio.run(both())
        assert res.drained
        health = httpx.get(f"http://127.0.0.1:{port}/health", timeout=5).json()
        tum = httpx.get(f"http://127.0.0.1:{port}/map", params={"format": "tum"}, timeout=5).text
        traj = np.loadtxt(tum.splitlines(), ndmin=2)
        time.sleep(1.2)  # the estimator's next snapshot holds the last fixes
        r = httpx.post(f"http://127.0.0.1:{port}/map/export", params={"mcap": "true"}, timeout=30)
        assert r.status_code == 200, r.text
        exported = r.json()
    finally:
        proc.terminate()
        proc.wait(15)
    assert {k: len(v) > 0 for k, v in got.items()} == {k: True for k in topics}
    pub = health["foxglove"]["published"]
    assert "errors" not in pub, health["foxglove"]["last_error"]
    assert pub["pose"] >= len(got[TOPICS["pose"]]) >= 2  # 10 Hz over a replay of seconds
    for _, m in got[TOPICS["pose"]]:
        t = m.timestamp.seconds + m.timestamp.nanos * 1e-9
        j = int(np.argmin(np.abs(traj[:, 0] - t)))
        assert abs(traj[j, 0] - t) < 1e-6, (t, traj[j - 1: j + 2, 0], len(traj))
        xyz = traj[j, 1:4]  # a keyframe the daemon published, at its time, where /map has it
        assert np.allclose([m.pose.position.x, m.pose.position.y, m.pose.position.z], xyz, atol=1e-5)
    datum = Datum(42.375812, -71.14739466666667, 0.0)  # the Husky log's first fix (the run's datum)
    for _, f in got[TOPICS["gnss"]]:
        assert np.linalg.norm(datum.to_enu(f.latitude, f.longitude, 0.0)[:2]) < 200.0  # the park, not null island
    rej = got[TOPICS["rejections"]][-1][1]
    assert set(rej["by_source"]) >= {"server"}
    imu = got[TOPICS["pose_imu"]][-1][1]
    assert np.isfinite(imu.pose.position.x) and imu.frame_id in ("world", "odom")
    # the journal's export as MCAP: every published keyframe at its time, the fixes the estimator kept
    from graphloc.io.mcap_results import read_results_mcap

    saved, meta = read_results_mcap(f"{exported['folder']}/results.mcap")
    got_ns = np.array([t for t, _ in saved[TOPICS["pose"]]], dtype=np.int64)
    want_ns = np.array([int(t) * 1_000_000_000 + round((t - int(t)) * 1e9) for t in traj[:, 0]], dtype=np.int64)
    assert len(got_ns) == len(want_ns) and np.abs(got_ns - want_ns).max() <= 1000  # TUM's 9 decimals, in float64
    last = saved[TOPICS["pose"]][-1][1].pose.position
    assert np.allclose([last.x, last.y, last.z], traj[-1, 1:4], atol=1e-5)
    assert len(saved[TOPICS["gnss"]]) > 10 and json.loads(meta["graphloc"]["datum"])["lat0"] == pytest.approx(42.375812)
    fix_ns = [t for t, _ in saved[TOPICS["gnss"]]]
    assert fix_ns == sorted(set(fix_ns))  # each fix once, however many snapshots carried it


def _sim_estimator(tmp_path):
    from conftest import bavaria_drive, sim_urban_config

    from graphloc.io.source import open_source
    from graphloc.online.estimator import OnlineEstimator
    from priors import load_prior

    drive = bavaria_drive(tmp_path / "sim", 80.0)
    prior = load_prior(drive.files["map_published_prior"])
    cfg = sim_urban_config()
    est = OnlineEstimator(cfg, ["lidar", "imu", "gnss", "buildings"], datum=prior.datum, prior=prior)
    for m in open_source(drive.bag):
        est.push(m)
        while est.idle():  # the worker's idle time: the deferred building lines
            pass
    return est


def test_estimator_scene_of_a_lidar_drive_with_a_prior(tmp_path):
    """The snapshot the worker sends: fixes, the newest clouds in the world, the newest matched lines."""
    from graphloc.lines.export import matched_lines_geojson
    from graphloc.online.foxglove_view import estimator_scene

    est = _sim_estimator(tmp_path)
    sc = estimator_scene(est, max_points=20_000, keyframes=10, line_keyframes=5)
    assert sc["errors"] == [] and sc["datum"] == est.builder.ctx.datum.to_dict()
    used = est.builder.world_anchor().attached()
    assert np.array_equal(sc["fixes_used"], np.array([[f.t, *f.enu] for f in used])) and len(used) > 50
    lidar = est.frontends["lidar"]
    poses = lidar.world_T_sensor(est.pg.values)
    newest = max(poses)
    cloud = np.asarray(lidar.keyframe_points[newest], float)
    step = int(np.ceil(len(cloud) / (20_000 // 10))) if len(cloud) > 2000 else 1
    mine = cloud[::step] @ poses[newest][:3, :3].T + poses[newest][:3, 3]
    assert 1000 < len(sc["points"]) <= 20_000
    assert np.allclose(sc["points"][-len(mine):], mine, atol=1e-3)  # the last chunk: the newest keyframe
    fe = est.frontends["buildings"]
    last5 = sorted(fe.keyframes)[-5:]
    doc = matched_lines_geojson(fe, est.pg.values, est.builder.ctx.datum)
    n = sum(1 for f in doc["features"] if f["properties"]["keyframe"] in last5 and f["properties"]["kind"] == "map_edge")
    assert len(sc["segments"]) == len(sc["edges"]) == n > 0
    # the segments lie where the matched edges are: a match is within a few metres of its prior edge
    mid_s, mid_e = sc["segments"].mean(axis=1), sc["edges"].mean(axis=1)
    assert np.median(np.linalg.norm(mid_s - mid_e, axis=1)) < 3.0


def test_estimator_scene_of_a_cone_lap(tmp_path):
    from conftest import track_laps

    from graphloc.config import GraphlocConfig
    from graphloc.io.source import open_source
    from graphloc.online.estimator import OnlineEstimator
    from graphloc.online.foxglove_view import estimator_scene

    laps = track_laps(tmp_path / "sim", 1)
    est = OnlineEstimator(GraphlocConfig(), ["odom", "landmarks"])
    for m in open_source(laps.bag):
        est.push(m)
    sc = estimator_scene(est)
    cm = est.frontends["landmarks"].cone_map(est.pg.values)
    assert sc["errors"] == [] and sc["datum"] is None and "points" not in sc
    assert len(sc["cones"]) == len(cm) > 20 and sc["cone_colours"] == cm.colours
    assert {"blue", "yellow"} <= set(sc["cone_colours"])


def test_a_datum_that_comes_later_from_the_estimator():
    """No prior: the datum arrives with the estimator's snapshot (the first fix's); until then no LocationFix."""
    st = State(datum=None)
    view = FoxgloveView(st, port=0, rate_hz=50, scene_every_s=0.01).start()
    try:
        def tick():
            st.step()
            if st.n > 5:
                st.scene["datum"] = DATUM.to_dict()
            view.publish_once()

        got = asyncio.run(collect(f"ws://127.0.0.1:{view.port}/", [TOPICS["route_fix"], TOPICS["pose"]],
                                  lambda g: len(g[TOPICS["route_fix"]]) >= 2, tick=tick, timeout=20))
    finally:
        view.stop()
    assert "errors" not in view.published, view.stats()["last_error"]
    first_fix = got[TOPICS["route_fix"]][0][1]
    assert first_fix.timestamp.seconds * 10 + first_fix.timestamp.nanos // 100_000_000 > 10000 + 5  # after step 5
    assert abs(DATUM.to_enu(first_fix.latitude, first_fix.longitude, first_fix.altitude)[1] - 2.0) < 1e-6
