"""The daemon in Foxglove: a Foxglove WebSocket server (foxglove-sdk) publishing what the live page shows.

Why a poller and not a hook on every pose: the pose path (receive, journal, ack, IMU-rate answer) must not
wait on a viewer. The view reads the state the HTTP routes read (``Daemon.last_pose``, its ``TrajectoryLog``,
``all_rejections()``, the prior's rings, and the estimator's scene snapshot) at a bounded rate and only for
channels a client subscribed to; the SDK serialises and sends in its own threads. It shares the server's
event loop, so a frame arriving during a round waits for that round, as for an HTTP request: each round is
kept small (the newest pose only; the trajectory capped; the heavy layers built by the estimator). At
``rate_hz`` (10) it publishes the newest keyframe pose, the newest IMU-rate pose, the world -> body
transform and the pose in WGS84; every ``scene_every_s`` (1 s) the keyframe trajectory, the rejection
counts, the GNSS fixes that arrived since, the local point-cloud map, matched building lines and cones. The
prior's outlines go out when a client subscribes (the protocol keeps no last message for late subscribers).
Topics and schemas are ``graphloc.io.mcap_results``': a live run and its saved ``results.mcap`` open in the
same layout.

The token rule is the HTTP side's: loopback needs none; a token, when the daemon has one, is required here
too, and a non-loopback address needs one. The Foxglove protocol has no authentication of its own, so with a
token the SDK's server listens on a free loopback port and a relay on the asked address checks the token
(``?token=`` in the URL, or ``Authorization: Bearer``) before it passes the connection through. The SDK's
server speaks the protocol as ``foxglove.sdk.v1``; the relay also takes a viewer that offers the older name
``foxglove.websocket.v1`` (the same protocol).

``estimator_scene`` runs in the estimator process (worker.py), in its idle time: the newest fixes, the
newest keyframes' points in the world (bounded in keyframes and points; its cost is in /health as
``foxglove.scene_build_ms``), matched lines and cones, found by what the frontends can give, not by their names.
"""

from __future__ import annotations

import asyncio
import hmac
import threading
import time
from typing import Any, Optional, Protocol
from urllib.parse import parse_qs, urlsplit

import numpy as np

from ..geo import Datum
from ..io import mcap_results as mr
from ..rotations import matrix_from_xyzw

__all__ = ["FoxgloveView", "ViewState", "estimator_scene", "SUBPROTOCOL", "LEGACY_SUBPROTOCOL", "token_ok"]

# foxglove-sdk's server (0.30) speaks the protocol under its new name only; Foxglove says the two are the same
# protocol (foxglove/ros-foxglove-bridge#382), so the token relay also accepts the old name from older viewers
SUBPROTOCOL = "foxglove.sdk.v1"
LEGACY_SUBPROTOCOL = "foxglove.websocket.v1"


class ViewState(Protocol):
    """What the view reads (the Daemon has all of it)."""

    last_pose: Any  # PoseOut: the newest answer of any source
    last_imu_pose: Any  # PoseOut: the newest IMU-rate answer (None while there is none)
    trajectory: Any  # TrajectoryLog
    datum: Optional[dict]
    prior_rings: list
    scene: Optional[dict]

    def all_rejections(self) -> dict[str, dict[str, int]]: ...


# -- the estimator's side -------------------------------------------------------------------------------

def estimator_scene(est, max_points: int = 40_000, keyframes: int = 20, line_keyframes: int = 5) -> dict[str, Any]:
    """What the estimator alone knows, as plain arrays (it crosses a process boundary): fixes kept and gated
    (rows t, e, n, u), the newest ``keyframes`` keyframe clouds in the world (at most ``max_points``), the newest
    ``line_keyframes`` keyframes' matched scan segments and prior edges (L, 2, 3: what the vehicle sees now; all of
    a run's are in its results), cones and their colours, the datum (``Datum.to_dict``; the first fix
    sets it when no prior or map did), and what the snapshot cost (``build_ms``).
    A part that fails is left out and named in ``errors``: a viewer never takes the estimator down."""
    t0 = time.perf_counter()
    out: dict[str, Any] = {"errors": []}
    values = est.pg.values
    try:
        anchor = est.builder.world_anchor()
        if anchor is not None:
            used = list(anchor.attached())
            every = list(getattr(anchor, "fixes", used))
            out["fixes_used"], out["fixes_used_cov"] = mr.fix_rows(used)
            out["fixes_rejected"], out["fixes_rejected_cov"] = mr.fix_rows([f for f in every if f.factor is None])
    except Exception as exc:  # noqa: BLE001 - a snapshot part never raises into the estimator loop
        out["errors"].append(f"fixes: {type(exc).__name__}: {exc}")
    datum = est.builder.ctx.datum  # a prior's, a saved map's, or the first fix's
    out["datum"] = datum.to_dict() if datum is not None else None
    for name, fe in est.frontends.items():
        try:
            if hasattr(fe, "keyframe_points") and hasattr(fe, "world_T_sensor") and fe.keyframe_points:
                out["points"] = _newest_points(fe, values, max_points, keyframes)
            if hasattr(fe, "cone_map"):
                cm = fe.cone_map(values)
                out["cones"], out["cone_colours"] = np.asarray(cm.xyz, float).reshape(-1, 3), list(cm.colours)
            if getattr(fe, "prior", None) is not None and hasattr(fe, "keyframes") and datum is not None:
                from ..lines.export import matched_segments

                m = matched_segments(_NewestKeyframes(fe, line_keyframes), values)
                lift = lambda xy: np.concatenate([xy, np.zeros((len(xy), 2, 1))], axis=2)  # noqa: E731  (plan view, z = 0)
                out["segments"] = lift(np.array([g for _, g, _ in m]).reshape(-1, 2, 2))
                out["edges"] = lift(np.array([e for _, _, e in m]).reshape(-1, 2, 2))
        except Exception as exc:  # noqa: BLE001
            out["errors"].append(f"{name}: {type(exc).__name__}: {exc}"[:200])
    out["build_ms"] = 1e3 * (time.perf_counter() - t0)
    return out


class _NewestKeyframes:
    """A frontend seen through its newest ``n`` keyframes only (everything else is the frontend's own), so the
    lines' export walks five keyframes, not the whole window."""

    def __init__(self, fe, n: int) -> None:
        self._fe = fe
        self.keyframes = dict(sorted(fe.keyframes.items())[-n:])

    def __getattr__(self, name: str) -> Any:
        return getattr(self._fe, name)


def _newest_points(fe, values, max_points: int, keyframes: int) -> np.ndarray:
    """The newest keyframes' sensor clouds placed with their current poses, evenly thinned to ``max_points``.
    (The daemon's retention keeps a cloud only while its keyframe's pose is in the values.)"""
    poses = fe.world_T_sensor(values)
    keys = sorted(poses)[-keyframes:]
    if not keys:
        return np.zeros((0, 3))
    per = max(1, max_points // len(keys))
    chunks = []
    for k in keys:
        p = np.asarray(fe.keyframe_points[k], float).reshape(-1, 3)
        if len(p) > per:
            p = p[:: int(np.ceil(len(p) / per))]
        T = poses[k]
        chunks.append(p @ T[:3, :3].T + T[:3, 3])
    return np.vstack(chunks).astype(np.float32)  # what PointCloud carries; half the bytes through the queue


# -- the server's side ----------------------------------------------------------------------------------

_STATIC = (mr.TOPICS["buildings"],)  # sent again whenever a client subscribes


class _Resend:
    """The layers sent once that a client subscribed to since the last round (the SDK calls the listener from
    its own threads, hence the lock)."""

    def __init__(self) -> None:
        self.topics: set[str] = set()
        self.lock = threading.Lock()

    def take(self) -> set[str]:
        with self.lock:
            got, self.topics = self.topics, set()
        return got


def _listener(resend: _Resend):
    """A ``foxglove.websocket.ServerListener`` (its other callbacks keep the SDK's do-nothing defaults)."""
    from foxglove.websocket import ServerListener

    class Listener(ServerListener):
        def on_subscribe(self, client, channel) -> None:
            if channel.topic in _STATIC:
                with resend.lock:
                    resend.topics.add(channel.topic)

    return Listener()


def token_ok(path: str, headers, token: Optional[str]) -> bool:
    """The HTTP side's rule: no token set, anything passes; else ``?token=`` or ``Authorization: Bearer``."""
    if not token:
        return True
    got = (parse_qs(urlsplit(path).query).get("token") or [""])[0]
    auth = headers.get("authorization", "") or ""
    if auth.lower().startswith("bearer "):
        got = auth[7:]
    return hmac.compare_digest(got.encode(), token.encode())


class _TokenRelay:
    """A WebSocket server on the asked address that checks the token at the handshake, then relays frames both
    ways to the SDK's server on loopback. Its own thread and event loop: the daemon's loop never carries a
    viewer's bytes."""

    def __init__(self, host: str, port: int, inner_port: int, token: Optional[str]) -> None:
        self.host, self.port, self.inner, self.token = host, port, inner_port, token
        self.refused = 0
        self._loop: Optional[asyncio.AbstractEventLoop] = None
        self._stop: Optional[asyncio.Event] = None
        self._ready = threading.Event()
        self._error: Optional[BaseException] = None
        self._thread = threading.Thread(target=self._run, name="graphloc-foxglove-relay", daemon=True)

    def start(self) -> "_TokenRelay":
        self._thread.start()
        self._ready.wait(10)
        if self._error is not None:
            raise OSError(f"foxglove port {self.host}:{self.port}: {self._error}") from self._error
        return self

    def _run(self) -> None:
        try:
            asyncio.run(self._main())
        except BaseException as exc:  # noqa: BLE001 - reported to start(), the daemon goes on without it
            self._error = exc
            self._ready.set()

    async def _main(self) -> None:
        from websockets.asyncio.server import serve
        from websockets.typing import Subprotocol

        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()

        def check(conn, request):
            if token_ok(request.path, request.headers, self.token):
                return None
            self.refused += 1
            return conn.respond(401, "missing or wrong token\n")

        async with serve(self._pipe, self.host, self.port,
                         subprotocols=[Subprotocol(SUBPROTOCOL), Subprotocol(LEGACY_SUBPROTOCOL)],
                         process_request=check, max_size=None, compression=None, close_timeout=1) as server:
            self.port = server.sockets[0].getsockname()[1]
            self._ready.set()
            await self._stop.wait()

    async def _pipe(self, down) -> None:
        from websockets.asyncio.client import connect
        from websockets.exceptions import ConnectionClosed
        from websockets.typing import Subprotocol

        try:
            async with connect(f"ws://127.0.0.1:{self.inner}/", subprotocols=[Subprotocol(SUBPROTOCOL)],
                               max_size=None, compression=None, close_timeout=1) as up:
                async def pump(a, b):
                    async for m in a:
                        await b.send(m)

                tasks = [asyncio.create_task(pump(down, up)), asyncio.create_task(pump(up, down))]
                _, pending = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
                for t in pending:
                    t.cancel()
        except (ConnectionClosed, OSError):
            return

    def stop(self) -> None:
        if self._loop is not None and self._stop is not None and not self._loop.is_closed():
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(5)


class FoxgloveView:
    """The Foxglove WebSocket server of one daemon, publishing ``state`` at a bounded rate (module docstring).

    ``port`` 0 takes a free one (``self.port`` says which). A non-loopback ``host`` without a token is refused
    (ValueError), as the HTTP side refuses it."""

    def __init__(self, state: ViewState, host: str = "127.0.0.1", port: int = 8766, token: Optional[str] = None,
                 rate_hz: float = 10.0, scene_every_s: float = 1.0, trajectory_poses: int = 500) -> None:
        from .server import is_loopback

        if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
            raise ValueError(f"foxglove port {port!r} is not a TCP port (1..65535, or 0 for a free one)")
        if not is_loopback(host) and not token:
            raise ValueError(f"a Foxglove view on {host} (not loopback) needs a token: --token or GRAPHLOC_TOKEN")
        if not rate_hz > 0 or not scene_every_s > 0:
            raise ValueError("the Foxglove view's rate and scene period must be positive")
        self.state, self.host, self.token = state, host, token
        self._asked_port = port
        self.rate_hz, self.scene_every_s = float(rate_hz), float(scene_every_s)
        self.trajectory_poses = int(trajectory_poses)
        self.published: dict[str, int] = {}
        self.publish_s = 0.0  # time the event loop spent in publish_once, all calls together
        self.ticks = 0
        self._server = self._relay = None
        self._ctx = None
        self._ch: dict[str, Any] = {}
        self._resend = _Resend()
        self._last: dict[str, Any] = {}
        self._next_scene = 0.0
        self._task: Optional[asyncio.Task] = None

    @property
    def port(self) -> int:
        if self._relay is not None:
            return self._relay.port
        return self._server.port if self._server is not None else self._asked_port

    def start(self) -> "FoxgloveView":
        import foxglove
        from foxglove import channels as ch
        from foxglove.websocket import Capability

        self._ctx = foxglove.Context()  # the view's own: an MCAP export in this process records none of it
        relay = bool(self.token)
        self._server = foxglove.start_server(name="graphloc", host="127.0.0.1" if relay else self.host,
                                             port=0 if relay else self._asked_port, context=self._ctx,
                                             capabilities=[Capability.Time], server_listener=_listener(self._resend))
        if relay:
            try:
                self._relay = _TokenRelay(self.host, self._asked_port, self._server.port, self.token).start()
            except OSError:
                self._server.stop()
                raise
        T = mr.TOPICS
        c = self._ctx
        self._ch = {"pose": ch.PoseInFrameChannel(T["pose"], context=c),
                    "pose_imu": ch.PoseInFrameChannel(T["pose_imu"], context=c),
                    "tf": ch.FrameTransformChannel(T["tf"], context=c),
                    "keyframes": ch.PosesInFrameChannel(T["keyframes"], context=c),
                    "route_fix": ch.LocationFixChannel(T["route_fix"], context=c),
                    "gnss": ch.LocationFixChannel(T["gnss"], context=c),
                    "gnss_rejected": ch.LocationFixChannel(T["gnss_rejected"], context=c),
                    "map": ch.PointCloudChannel(T["map"], context=c),
                    "buildings": ch.SceneUpdateChannel(T["buildings"], context=c),
                    "matched_lines": ch.SceneUpdateChannel(T["matched_lines"], context=c),
                    "cones": ch.SceneUpdateChannel(T["cones"], context=c),
                    "rejections": foxglove.Channel(T["rejections"], schema=mr.REJECTIONS_SCHEMA, context=c)}
        return self

    async def run(self) -> None:
        """Publish until cancelled, ``rate_hz`` times a second."""
        period = 1.0 / self.rate_hz
        while True:
            await asyncio.sleep(period)
            t0 = time.perf_counter()
            try:
                self.publish_once()
            except Exception as exc:  # noqa: BLE001 - a viewer's trouble never ends the daemon
                self.published["errors"] = self.published.get("errors", 0) + 1
                self._last["error"] = f"{type(exc).__name__}: {exc}"[:200]
            self.publish_s += time.perf_counter() - t0
            self.ticks += 1

    def run_in(self, loop_tasks: list) -> None:
        """Start the publishing task on the running loop and keep it in ``loop_tasks`` (cancelled at stop)."""
        self._task = asyncio.get_running_loop().create_task(self.run())
        loop_tasks.append(self._task)

    def _log(self, name: str, msg: Any, t: float) -> None:
        self._ch[name].log(msg, log_time=mr.stamp_ns(t))
        self.published[name] = self.published.get(name, 0) + 1

    def _wanted(self, name: str) -> bool:
        return self._ch[name].has_sinks()

    def publish_once(self, now: Optional[float] = None) -> None:
        """One round: the poses if new, the scene layers when their period is up (or a client just subscribed)."""
        now = time.monotonic() if now is None else now
        st = self.state
        d = st.datum or (st.scene or {}).get("datum")  # the server knows a prior's datum, the estimator a fix's
        if d != self._last.get("datum_dict"):  # a Datum holds its PROJ transformer: made once, not every round
            self._last["datum_dict"], self._last["datum"] = d, (Datum.from_dict(d) if d else None)
        datum = self._last.get("datum")
        t_latest = None
        row = st.trajectory.tail(1)
        if len(row) and row[0, 0] != self._last.get("pose"):
            t = float(row[0, 0])
            self._last["pose"] = t
            t_latest = t
            if self._wanted("pose"):
                self._log("pose", mr.pose_in_frame(t, _matrix(row[0])), t)
        ip = getattr(st, "last_imu_pose", None)
        if ip is not None and ip.t != self._last.get("pose_imu"):
            self._last["pose_imu"] = ip.t
            t_latest = max(t_latest or ip.t, ip.t)
            if self._wanted("pose_imu"):
                self._log("pose_imu", mr.pose_in_frame(ip.t, ip.pose, "world" if ip.frame == "world" else "odom"), ip.t)
        lp = st.last_pose
        if lp is not None and lp.t != self._last.get("tf"):
            self._last["tf"] = lp.t
            t_latest = max(t_latest or lp.t, lp.t)
            frame = "world" if lp.frame == "world" else "odom"
            if self._wanted("tf"):
                self._log("tf", mr.frame_transform(lp.t, lp.pose, parent=frame), lp.t)
            if datum is not None and frame == "world" and self._wanted("route_fix"):
                g = mr.geodetic(datum, lp.pose[:3, 3])[0]
                self._log("route_fix", mr.location_fix(lp.t, g[0], g[1], g[2], rgba=(0.0, 0.8, 0.3, 1.0)), lp.t)
        if t_latest is not None:
            self._last["t"] = t_latest
            self._server.broadcast_time(mr.stamp_ns(t_latest))
        t_now = self._last.get("t")
        if t_now is None:
            return  # nothing to stamp a layer with yet
        resend = self._resend.take()
        if mr.TOPICS["buildings"] in resend and st.prior_rings:
            self._log("buildings", mr.outlines_update(t_now, st.prior_rings), t_now)
        if now < self._next_scene:
            return
        self._next_scene = now + self.scene_every_s
        if self._wanted("keyframes"):
            tail = st.trajectory.tail(self.trajectory_poses)
            self._log("keyframes", mr.poses_in_frame_rows(t_now, tail[:, 1:8]), t_now)
        if self._wanted("rejections"):
            self._log("rejections", mr.rejections_json(t_now, st.all_rejections()), t_now)
        self._publish_scene(st.scene, datum, t_now)

    def _publish_scene(self, sc: Optional[dict], datum: Optional[Datum], t_now: float) -> None:
        if not sc or sc.get("id") == self._last.get("scene"):
            return
        self._last["scene"] = sc.get("id")
        for name in ("gnss", "gnss_rejected"):
            rows = sc.get("fixes_used" if name == "gnss" else "fixes_rejected")
            if rows is None or datum is None or not len(rows):
                continue
            new = rows[rows[:, 0] > self._last.get(name, -np.inf)]  # each fix once, at its own time
            if not len(new):
                continue
            self._last[name] = float(new[:, 0].max())
            if self._wanted(name):
                rgba = mr.FIX_RGBA if name == "gnss" else mr.REJECTED_RGBA
                for r, g in zip(new, mr.geodetic(datum, new[:, 1:4])):
                    self._log(name, mr.location_fix(float(r[0]), g[0], g[1], g[2], rgba=rgba), float(r[0]))
        if sc.get("points") is not None and len(sc["points"]) and self._wanted("map"):
            self._log("map", mr.point_cloud(t_now, sc["points"]), t_now)
        if sc.get("segments") is not None and self._wanted("matched_lines"):
            self._log("matched_lines", mr.lines_update(t_now, [("scan_segments", sc["segments"], mr.SCAN_RGBA),
                                                               ("prior_edges", sc["edges"], mr.EDGE_RGBA)]), t_now)
        if sc.get("cones") is not None and self._wanted("cones"):
            self._log("cones", mr.cones_update(t_now, sc["cones"], sc["cone_colours"]), t_now)

    def stats(self) -> dict[str, Any]:
        """Messages published by channel, and the event loop's time in the publisher (for /health)."""
        return {"port": self.port, "published": dict(self.published), "ticks": self.ticks,
                "publish_ms_mean": 1e3 * self.publish_s / self.ticks if self.ticks else None,
                "relay_refused": self._relay.refused if self._relay is not None else 0,
                "scene_build_ms": (self.state.scene or {}).get("build_ms"),  # the estimator's last snapshot
                "last_error": self._last.get("error")}

    def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
        if self._relay is not None:
            self._relay.stop()
        if self._server is not None:
            self._server.stop()
        for c in self._ch.values():
            c.close()


def _matrix(row: np.ndarray) -> np.ndarray:
    """4x4 of a TrajectoryLog row (t, xyz, quaternion xyzw)."""
    T = np.eye(4)
    T[:3, :3] = matrix_from_xyzw(row[4:8])
    T[:3, 3] = row[1:4]
    return T
