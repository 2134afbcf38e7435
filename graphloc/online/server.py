"""The daemon's state: journal, order guard, propagator, latency, worker process (routes in app.py).

Flow of one frame: the 24-byte prefix is checked (magic, size, seq), the frame decoded and
validated, its time checked against the last of its kind (io.source.TimeOrderGuard, the
batch pipeline's own rule), then it is journaled and acknowledged; only then does it go to the
estimator process. An IMU sample is also answered at once by the server's own propagator from
the newest keyframe state, so the IMU-rate pose never waits for a keyframe update. Every
refusal is a reply ``{"type": "ack", "status": "rejected", "reason": ...}`` and a counter.

Queues (docs/online.md): the estimator queue holds at most ``queue_max`` messages; when full
the server stops reading the socket (TCP backpressure: the client's send window fills, nothing
is dropped). LiDAR scans alone may be shed when ``lidar_queue_max`` scans already wait, and each
shed scan is rejected in its ack with reason ``lidar_backlog_shed`` and counted. GNSS, IMU and
odometry are never shed.
"""

from __future__ import annotations

import asyncio
import ipaddress
import json
import multiprocessing as mp
import os
import re
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

import numpy as np

from ..config.online import load_daemon_config
from ..core.rejections import Rejections
from ..frontend.registry import reads_kind
from ..io.source import TimeOrderGuard
from .events import EventLog
from .gcstats import GcPauses
from .journal import ACCEPTED, QUARANTINED, REJECTED, RELOCALIZED, Journal, StateLock
from .liveness import LivenessRules, SensorClock, degraded_reasons
from .metrics import LatencyStats, render_prometheus
from .propagator import ImuPropagator
from .protocol import FrameError, check_relocalization, decode, peek
from .state import PoseOut, TrajectoryLog

__all__ = ["DaemonSettings", "Daemon", "is_loopback"]


def is_loopback(host: str) -> bool:
    if host in ("localhost",):
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@dataclass
class DaemonSettings:
    host: str = "127.0.0.1"
    port: int = 8765
    token: Optional[str] = None
    config: Optional[str] = None
    prior: Optional[str] = None
    map: Optional[str] = None
    state_dir: str = "out/daemon"
    sensors: Optional[list[str]] = None  # None: the config's online.sensors
    foxglove_port: Optional[int] = None  # a Foxglove WebSocket view (foxglove_view.py); 0: a free port
    foxglove_host: str = "127.0.0.1"
    log_format: str = "text"  # the daemon's event log on stderr: text, or one JSON object a line (events.py)

    def check(self) -> None:
        if isinstance(self.port, bool) or not isinstance(self.port, int) or not 1 <= self.port <= 65535:
            raise ValueError(f"port {self.port!r} is not a TCP port (1..65535)")
        if not is_loopback(self.host) and not self.token:
            raise ValueError(f"binding {self.host} (not loopback) needs a token: --token or GRAPHLOC_TOKEN")
        if self.foxglove_port is not None:
            fp = self.foxglove_port
            if isinstance(fp, bool) or not isinstance(fp, int) or not 0 <= fp <= 65535:
                raise ValueError(f"foxglove port {fp!r} is not a TCP port (1..65535)")
            if fp and fp == self.port:
                raise ValueError(f"the Foxglove view needs a port of its own, not the daemon's ({fp})")
            if not is_loopback(self.foxglove_host) and not self.token:
                raise ValueError(f"a Foxglove view on {self.foxglove_host} (not loopback) needs a token: "
                                 "--token or GRAPHLOC_TOKEN")
        if self.token is not None and len(self.token) < 16:
            raise ValueError("token must be at least 16 characters")
        if self.log_format not in ("text", "json"):
            raise ValueError(f"log format must be text or json, got {self.log_format!r}")

    def spec(self) -> dict[str, Any]:
        return {"config": self.config, "prior": self.prior, "map": self.map, "sensors": list(self.sensors) if self.sensors else None}


# how the estimator process reports an exception a message raised (worker.py): "seq N: Traceback ..."
_RAISED = re.compile(r"seq (\d+): ")


class _Client:
    """One WebSocket peer: an outbox drained by its own sender task (acks never dropped; poses may be for slow viewers)."""

    def __init__(self, ws, producer: bool) -> None:
        self.ws = ws
        self.producer = producer
        self.outbox: asyncio.Queue = asyncio.Queue()
        self.poses_dropped = 0


class Daemon:
    """State shared by the routes: journal, order guard, propagator, latency, counters, worker process."""

    def __init__(self, settings: DaemonSettings) -> None:
        settings.check()
        self.settings = settings
        self.cfg, self.online = load_daemon_config(settings.config)
        self.state_dir = Path(settings.state_dir)
        # one daemon per state folder, for its whole life: a second one would append to the same journal.bin
        self.lock = StateLock(self.state_dir)  # StateLocked (a ValueError) names the holder's pid
        try:
            self._init_state(settings)
        except BaseException:
            if getattr(self, "journal", None) is not None:
                self.journal.close()
            self.lock.release()
            raise

    def _init_state(self, settings: DaemonSettings) -> None:
        self.events = EventLog(settings.log_format)
        self.clock = SensorClock()  # receipt times per kind: which sensor went silent (liveness.py)
        o = self.online
        self.liveness = LivenessRules(silent_min_s=o.silent_after_s, behind_s=o.behind_after_s)
        self.degraded: list[str] = []
        self.journal = Journal(self.state_dir, self.online.fsync)
        self.quarantined: dict[int, str] = {}  # seq -> why: journaled messages every replay skips
        self.relocalizations = 0  # accepted (and journaled) by POST /relocalize, or replayed from the journal
        self.rejections = Rejections()  # server-side: frame errors, ordering, shedding
        self.guard_rej = Rejections()
        self.guard = TimeOrderGuard(self.guard_rej, 0.0)
        self.sensors = list(settings.sensors or self.online.sensors)
        # the IMU-rate answer: whoever fuses IMU messages gets poses between keyframes
        self.propagator = ImuPropagator(self.cfg.sensors.imu) if reads_kind(self.sensors, "imu") else None
        self.latency = LatencyStats(self.online.latency_window)
        # where a message's latency goes: waiting for the estimator, in it, and its result's way back
        self.stages = LatencyStats(self.online.latency_window, histogram=False)
        self.gc = GcPauses()
        self.worker_gc: dict[str, list] = {}
        self.answered: set[int] = set()  # seqs whose early (pre-smoother) pose went out
        self.trajectory = TrajectoryLog(self.online.trajectory_keep)
        self.accepted: dict[str, int] = {}
        self.last_pose: Optional[PoseOut] = None
        self.last_imu_pose: Optional[PoseOut] = None  # the newest IMU-rate answer (the Foxglove view's pose_imu)
        self.worker_status: dict[str, Any] = {}
        self.worker_rejected: dict[str, dict[str, int]] = {}
        self.worker_errors: list[str] = []
        self.clients: set[_Client] = set()
        self.pending: dict[int, tuple[float, str]] = {}  # seq -> (receipt time, kind), awaiting the estimator
        self.in_flight = 0
        self.lidar_in_flight = 0
        self.replay_left = 0
        self.state = "starting"
        self.started = time.time()
        self.ready = asyncio.Event()
        self.space = asyncio.Event()
        self.space.set()
        self.prior_rings: list[list[list[float]]] = []
        self.datum: Optional[dict] = None
        self.scene: Optional[dict] = None  # the estimator's latest snapshot for the Foxglove view
        self._scenes = 0
        # every fix the snapshots carried (the estimator forgets them with its window), for the MCAP export
        self.fix_log: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {"fixes_used": [], "fixes_rejected": []}
        self.foxglove = None
        self._proc = None
        self._in_q = self._out_q = None
        self._loop: Optional[asyncio.AbstractEventLoop] = None
        self._reader: Optional[threading.Thread] = None
        self._tasks: list[asyncio.Task] = []
        self._load_map_layers()
        if settings.foxglove_port is not None:  # started here: a port in use fails `serve` before it says it serves
            from .foxglove_view import FoxgloveView

            o = self.online
            try:
                self.foxglove = FoxgloveView(self, settings.foxglove_host, settings.foxglove_port, settings.token,
                                             o.foxglove_rate_hz, o.foxglove_scene_every_s,
                                             o.foxglove_trajectory_poses).start()
            except RuntimeError as exc:  # the SDK's error for a port it cannot bind
                raise OSError(f"foxglove port {settings.foxglove_host}:{settings.foxglove_port}: {exc}") from None

    # -- lifecycle ---------------------------------------------------------------------------

    def _load_map_layers(self) -> None:
        if self.settings.prior:
            from priors import load_prior

            pr = load_prior(self.settings.prior)
            self.datum = pr.datum.to_dict()
            self.prior_rings = [np.round(r, 2).tolist() for r in pr.outline_rings()]
        elif self.settings.map:
            from ..io.saved_map import load_saved_map

            sm = load_saved_map(self.settings.map, points=False)  # the datum only
            self.datum = sm.datum.to_dict() if sm.datum is not None else None

    async def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._spawn_worker()
        self.events.emit("started", state_dir=str(self.state_dir), last_seq=self.journal.last_seq,
                         replaying=self.replay_left, sensors=",".join(self.sensors),
                         mode="localization" if self.settings.map else "mapping", pid=os.getpid())
        self._tasks.append(asyncio.create_task(self._fsync_loop()))
        self._tasks.append(asyncio.create_task(self._watch_worker()))
        if self.foxglove is not None:
            self.foxglove.run_in(self._tasks)

    def _spawn_worker(self) -> None:
        from .worker import worker_main

        ctx = mp.get_context("spawn")
        # results go back through a SimpleQueue: its put pickles and writes in the calling thread. A Queue
        # hands the write to a feeder thread, which needs the GIL, and the estimator holds it through the
        # iSAM2 update that follows a keyframe's early pose: that pose then left only after the update
        self._in_q, self._out_q = ctx.Queue(), ctx.SimpleQueue()
        spec = self.settings.spec()
        if self.foxglove is not None:
            spec["scene_every_s"] = self.online.foxglove_scene_every_s
        self._proc = ctx.Process(target=worker_main, args=(self._in_q, self._out_q, spec),
                                 name="graphloc-estimator", daemon=True)
        self._proc.start()
        self._reader = threading.Thread(target=self._read_results, args=(self._out_q,), daemon=True)
        self._reader.start()
        self.in_flight = self.lidar_in_flight = 0
        self.pending.clear()
        self._replay_journal()

    def _replay_journal(self) -> None:
        """Feed every journaled message to the (new) estimator: the state after kill -9 is rebuilt from it.

        Relocalizations go to the estimator where they were journaled (after the message they followed);
        a quarantined message is skipped and counted (``quarantined``), and so is one that no longer
        decodes or passes validation (a frame an older daemon acknowledged): it is quarantined now, once,
        instead of failing in the estimator after every restart."""
        n = 0
        self.accepted.clear()
        self.guard = TimeOrderGuard(self.guard_rej, 0.0)
        self.guard_rej.counts.clear()
        self.rejections = Rejections()
        self.relocalizations = 0
        self.quarantined = {seq: payload.decode(errors="replace")
                            for seq, status, payload in self.journal.control_records() if status == QUARANTINED}
        for seq, status, payload in self.journal.replay_all():
            if status == QUARANTINED:
                continue
            if status == RELOCALIZED:
                try:
                    rec = json.loads(payload)
                    P, sig = check_relocalization(rec["pose"], rec.get("sigmas"))
                except (ValueError, KeyError, TypeError) as exc:
                    self.rejections.add("journal_record_unreadable", f"relocalization after seq {seq}: {exc}"[:160])
                    continue
                self._in_q.put(("relocalize", P.reshape(-1).tolist(), None if sig is None else sig.tolist()))
                self.relocalizations += 1
                continue
            if status == REJECTED:
                self.rejections.add(payload.decode(errors="replace").split(":")[0], f"seq {seq} (journal)")
                continue
            if seq in self.quarantined:
                self.rejections.add("quarantined", f"seq {seq}: {self.quarantined[seq]}"[:200])
                continue
            try:
                fr = decode(payload, max_points=self.online.max_points)
            except FrameError as exc:
                self._quarantine(seq, f"{exc.reason}: {exc.detail}")
                continue
            list(self.guard.feed(fr.msg))
            self.accepted[fr.kind] = self.accepted.get(fr.kind, 0) + 1
            if fr.kind == "imu" and self.propagator is not None:
                self.propagator.add(fr.msg)
            self._in_q.put(("msg", seq, payload, True))
            n += 1
        self.replay_left = n
        self.in_flight = n
        self.state = "recovering" if n else "starting"

    def _quarantine(self, seq: int, why: str) -> None:
        """Journal that message ``seq`` is skipped from now on (once), and count it."""
        if seq not in self.quarantined and 0 < seq <= self.journal.last_seq and not self.journal.closed:
            self.quarantined[seq] = why
            self.journal.append_control(QUARANTINED, seq, why.encode())
        self.rejections.add("quarantined", f"seq {seq}: {why}"[:200])
        self.events.emit("quarantined", level="error", seq=seq, why=why[:200])

    async def stop(self) -> None:
        """Graceful shutdown (SIGTERM or SIGINT through uvicorn, or the app's lifespan ending): let the estimator
        finish what it was sent (up to ``online.shutdown_drain_s``), write the causal trajectory so far to
        ``STATE/trajectory.tum``, flush and close the journal. A restart resumes from the journal as after a
        kill -9; this only adds the drained results and the trajectory file."""
        waiting = await self._drain(self.online.shutdown_drain_s)
        for t in self._tasks:
            t.cancel()
        if self._proc is not None and self._proc.is_alive():
            self._in_q.put(("stop",))
            self._proc.join(timeout=5)
            if self._proc.is_alive():
                self._proc.terminate()
        self._close_queues()
        if self.foxglove is not None:
            self.foxglove.stop()
        written = None
        try:
            written = self._write_trajectory()
        except OSError as exc:  # a full disk must not keep the journal from closing
            self.events.emit("trajectory_not_written", level="error", why=str(exc))
        self.journal.close()
        self.gc.close()
        self.events.emit("stopped", last_seq=self.journal.last_seq, unprocessed=waiting,
                         trajectory=str(written) if written else None, poses=len(self.trajectory))
        self.lock.release()

    def _close_queues(self) -> None:
        """Close the worker's queues and drop them, so their semaphores are released before the process exits
        (else multiprocessing's resource tracker prints a leak warning onto stderr, the event log's stream)."""
        import gc

        for q in (self._in_q, self._out_q):
            if q is None:
                continue
            try:
                if hasattr(q, "cancel_join_thread"):
                    q.cancel_join_thread()  # the worker is gone: nothing in the feeder is worth waiting for
                if hasattr(q, "close"):
                    q.close()
            except (OSError, ValueError):
                pass
        self._in_q = self._out_q = None
        if self._reader is not None:
            self._reader.join(timeout=2)
        self._proc = None
        gc.collect()

    async def _drain(self, timeout_s: float) -> int:
        """Wait until the estimator has answered every message sent to it, or ``timeout_s``; how many were left."""
        deadline = time.monotonic() + max(0.0, timeout_s)
        while self.in_flight > 0 and self._proc is not None and self._proc.is_alive() and time.monotonic() < deadline:
            await asyncio.sleep(0.02)
        return int(self.in_flight)

    def _datum_dict(self) -> Optional[dict]:
        """The world's datum: the prior's or saved map's; else the estimator's (its first fix's)."""
        return self.datum or (self.scene or {}).get("datum") or self.worker_status.get("datum")

    def _write_trajectory(self) -> Optional[Path]:
        """The published keyframe poses as ``STATE/trajectory.tum`` (with its datum sidecar), written whole."""
        from ..geo import Datum
        from ..io.trajectory_files import write_trajectory

        d = self._datum_dict()
        traj = self.trajectory.trajectory(Datum.from_dict(d) if d else None)
        if not len(traj):
            return None
        return write_trajectory(traj, self.state_dir / "trajectory.tum")

    async def _fsync_loop(self) -> None:
        """Batch durability every 0.2 s, the fsync itself in a thread (it releases the GIL) so a slow disk
        holds up no socket; its duration is the stage ``journal:fsync`` in ``/metrics``."""
        loop = asyncio.get_running_loop()
        while True:
            await asyncio.sleep(0.2)
            fd = self.journal.take_sync()
            if fd is None:
                continue
            t0 = time.perf_counter()
            try:
                await loop.run_in_executor(None, os.fsync, fd)
            except OSError:  # closed under it at shutdown: close() flushes and syncs itself
                continue
            self.stages.add("journal:fsync", time.perf_counter() - t0)

    async def _watch_worker(self) -> None:
        """A dead estimator process (a crash in compiled code) is restarted from the journal."""
        while True:
            await asyncio.sleep(0.5)
            if self._proc is not None and not self._proc.is_alive() and self.state != "failed":
                if any("could not start" in e for e in self.worker_errors):
                    self.state = "failed"
                    continue
                self.rejections.add("estimator_process_restarted", f"exit code {self._proc.exitcode}")
                self.events.emit("estimator_restarted", level="error", exit_code=self._proc.exitcode,
                                 last_seq=self.journal.last_seq)
                self._spawn_worker()
            self._check_liveness()

    def _oldest_pending(self) -> Optional[float]:
        return next(iter(self.pending.values()))[0] if self.pending else None

    def _check_liveness(self) -> list[str]:
        """The degraded reasons now; a change is logged (``degraded`` with the reasons, ``recovered``)."""
        reasons = degraded_reasons(self.clock, time.perf_counter(), self._oldest_pending(), self.liveness) \
            if self.state == "ok" else []
        was = {r.split(" for ")[0].split(":")[0] for r in self.degraded}
        now = {r.split(" for ")[0].split(":")[0] for r in reasons}
        if now != was:
            if reasons:
                self.events.emit("degraded", level="warning", reasons=reasons, last_seq=self.journal.last_seq)
            else:
                self.events.emit("recovered", last_seq=self.journal.last_seq)
        self.degraded = reasons
        return reasons

    # -- results from the estimator process (reader thread -> loop thread) -------------------

    def _read_results(self, q) -> None:
        while True:
            try:
                item = q.get()
            except (EOFError, OSError):
                return
            if self._loop is None or self._loop.is_closed():
                return
            self._loop.call_soon_threadsafe(self._on_result, item)

    def _on_result(self, item: tuple) -> None:
        op = item[0]
        if op == "early":
            # the first answer to a message: its latency is this one's; the smoothed pose follows
            _, seq, d, replay = item
            rec = self.pending.get(seq)
            p = PoseOut.from_json(d)
            if self.propagator is not None:
                self.propagator.reset(p)
            self.last_pose = p
            if rec is not None and not replay:
                self._publish(d, rec)
                self.answered.add(seq)
        elif op == "done":
            _, seq, poses, replay, (t_start, t_end) = item
            self.in_flight = max(0, self.in_flight - 1)
            rec = self.pending.pop(seq, None)
            if rec is not None and not replay:
                self.stages.add(f"{rec[1]}:queue_wait", t_start - rec[0])
                self.stages.add(f"{rec[1]}:estimator", t_end - t_start)
                self.stages.add(f"{rec[1]}:result_return", time.perf_counter() - t_end)
            pub_rec = rec
            if seq in self.answered:
                self.answered.discard(seq)
                if rec is not None and poses:
                    self.stages.add(f"{rec[1]}:smoothed", time.perf_counter() - rec[0])
                pub_rec = None  # the latency was taken at the early answer
            if rec is not None and rec[1] == "lidar":
                self.lidar_in_flight = max(0, self.lidar_in_flight - 1)
            for d in poses:
                p = PoseOut.from_json(d)
                if p.source == "imu":
                    continue
                if self.propagator is not None:
                    self.propagator.reset(p)
                if p.source == "keyframe":
                    self.trajectory.add(p)
                self.last_pose = p
                if not replay:
                    self._publish(d, pub_rec)
            if replay:
                self.replay_left -= 1
                if self.replay_left <= 0 and self.state == "recovering":
                    self.state = "ok"
            if self.in_flight < self.online.queue_max:
                self.space.set()
        elif op == "ready":
            self.worker_status = item[1]
            if self.state == "starting":
                self.state = "ok"
            self.ready.set()
        elif op == "scene":
            self._scenes += 1
            self.scene = dict(item[1], id=self._scenes)
            self._keep_fixes(self.scene)
        elif op == "stats":
            self.worker_status, self.worker_rejected, self.worker_gc = item[1], item[2], item[3]
        elif op == "error":
            self.worker_errors = (self.worker_errors + [item[1]])[-20:]
            # "seq N: <traceback>": the estimator raised on message N; skip it on every later replay
            m = _RAISED.match(item[1])
            if m is not None:
                last = item[1].strip().splitlines()[-1] if item[1].strip() else "?"
                self._quarantine(int(m.group(1)), f"estimator raised: {last}"[:200])

    def _keep_fixes(self, sc: dict) -> None:
        """Append the snapshot's fixes newer than those kept (each once), at most ``trajectory_keep`` of each."""
        for key, log in self.fix_log.items():
            rows = sc.get(key)
            if rows is None or not len(rows):
                continue
            cov = sc.get(key + "_cov")
            # the fixes arrive in time order, so the newest kept is the last row of the last chunk
            new = rows[:, 0] > (float(log[-1][0][-1, 0]) if log else -np.inf)
            if not new.any():
                continue
            c = cov[new] if cov is not None and len(cov) == len(rows) else np.full((int(new.sum()), 3, 3), np.nan)
            log.append((rows[new], c))
            kept = sum(len(r) for r, _ in log)
            while kept > self.online.trajectory_keep and len(log) > 1:
                kept -= len(log.pop(0)[0])

    def _publish(self, pose: dict, rec: Optional[tuple[float, str]]) -> None:
        text = json.dumps(pose, separators=(",", ":"))
        for c in list(self.clients):
            if not c.producer and c.outbox.qsize() > 200:
                c.poses_dropped += 1  # a slow viewer loses poses (outputs), never a measurement
                continue
            c.outbox.put_nowait((text, rec))

    # -- frames ------------------------------------------------------------------------------

    def _reply(self, client: _Client, obj: dict) -> None:
        client.outbox.put_nowait((json.dumps(obj, separators=(",", ":")), None))

    def _reject(self, client: _Client, seq: Optional[int], reason: str, detail: str = "", journal: bool = True,
                field: Optional[str] = None) -> None:
        self.rejections.add(reason, f"seq {seq}: {detail}" if detail else f"seq {seq}")
        self.events.emit("rejected", level="warning", key=f"rejected:{reason}", seq=seq, reason=reason,
                         **({"detail": detail[:160]} if detail else {}), **({"field": field} if field else {}))
        if journal and seq is not None and seq == self.journal.last_seq + 1:
            self.journal.append(seq, REJECTED, f"{reason}: {detail}".encode())
        ack = {"type": "ack", "seq": seq, "status": "rejected", "reason": reason, "detail": detail}
        if field is not None:
            ack["field"] = field  # the message field at fault (bad_field, bad_shape, ...)
        self._reply(client, ack)

    async def on_frame(self, client: _Client, buf: bytes) -> None:
        t_recv = time.perf_counter()
        try:
            code, seq, t = peek(buf)
        except FrameError as exc:
            self._reject(client, exc.seq, exc.reason, exc.detail, journal=False)
            return
        if seq <= self.journal.last_seq:
            self._reply(client, {"type": "ack", "seq": seq, "status": "duplicate"})
            return
        if seq != self.journal.last_seq + 1:
            self._reject(client, seq, "seq_gap", f"expected {self.journal.last_seq + 1}", journal=False)
            return
        if len(buf) > self.online.max_message_bytes:
            self._reject(client, seq, "too_large", f"{len(buf)} bytes > {self.online.max_message_bytes}")
            return
        try:
            fr = decode(buf, max_points=self.online.max_points)
        except FrameError as exc:
            self._reject(client, seq, exc.reason, exc.detail, field=exc.field)
            return
        except Exception as exc:  # noqa: BLE001 - decode names every failure it knows; a frame never ends the connection
            self._reject(client, seq, "undecodable_frame", f"{type(exc).__name__}: {exc}"[:160])
            return
        before = dict(self.guard_rej.counts)
        if not list(self.guard.feed(fr.msg)):
            reason = next((k for k, v in self.guard_rej.counts.items() if v != before.get(k, 0)), "out_of_order")
            self._reject(client, seq, reason, f"{fr.kind} t={t:.6f}")
            return
        if fr.kind == "lidar" and self.lidar_in_flight >= self.online.lidar_queue_max:
            self.clock.shed(t_recv)
            self._reject(client, seq, "lidar_backlog_shed", f"{self.lidar_in_flight} scans waiting")
            return
        self.journal.append(seq, ACCEPTED, buf)
        self.accepted[fr.kind] = self.accepted.get(fr.kind, 0) + 1
        self.clock.seen(fr.kind, t_recv)
        self._reply(client, {"type": "ack", "seq": seq, "status": "ok"})
        self.pending[seq] = (t_recv, fr.kind)
        if fr.kind == "lidar":
            self.lidar_in_flight += 1
        self.in_flight += 1
        self._in_q.put(("msg", seq, buf, False))
        if fr.kind == "imu" and self.propagator is not None:
            p = self.propagator.add(fr.msg)
            if p is not None:
                p.seq = seq
                self.last_pose = self.last_imu_pose = p
                self._publish(p.to_json(), (t_recv, "imu"))
        if self.in_flight >= self.online.queue_max + max(0, self.replay_left):
            self.space.clear()

    def relocalize(self, pose: Any, sigmas: Any = None) -> int:
        """Validate (protocol.check_relocalization: RelocalizationError names the field), journal, then queue a
        relocalization behind every message journaled so far; returns that last seq. Journaled, a restart
        replays it at the same place, so the relocalized pose survives a kill -9."""
        P, sig = check_relocalization(pose, sigmas)
        rec = {"pose": P.reshape(-1).tolist(), "sigmas": None if sig is None else sig.tolist()}
        after = self.journal.last_seq
        self.journal.append_control(RELOCALIZED, after, json.dumps(rec).encode())
        self.relocalizations += 1
        self._in_q.put(("relocalize", rec["pose"], rec["sigmas"]))
        return after

    # -- views -------------------------------------------------------------------------------

    def health(self) -> dict[str, Any]:
        """``status``: the lifecycle (starting, recovering, ok, failed, estimator_down), or ``degraded`` when ok
        but a sensor went silent or the estimator fell behind, with the ``degraded_reasons`` (liveness.py)."""
        alive = self._proc is not None and self._proc.is_alive()
        status = self.state if alive or self.state == "failed" else "estimator_down"
        reasons = self._check_liveness() if status == "ok" else []
        return {"status": "degraded" if reasons else status, "degraded_reasons": reasons,
                "estimator_alive": alive, "last_seq": self.journal.last_seq, "journal_records": self.journal.records,
                "recovering_left": max(0, self.replay_left), "uptime_s": round(time.time() - self.started, 3),
                "quarantined": len(self.quarantined), "relocalizations": self.relocalizations,
                "estimator": self.worker_status, "errors": self.worker_errors[-3:],
                **({"foxglove": self.foxglove.stats()} if self.foxglove is not None else {})}

    def all_rejections(self) -> dict[str, dict[str, int]]:
        out = {"server": dict(self.rejections.counts)}
        for src, d in self.worker_rejected.items():
            if d:
                out[src] = dict(d)
        return out

    def rss_bytes(self) -> dict[str, float]:
        import psutil

        out = {"server": float(psutil.Process(os.getpid()).memory_info().rss)}
        if self._proc is not None and self._proc.is_alive():
            try:
                out["estimator"] = float(psutil.Process(self._proc.pid).memory_info().rss)
            except psutil.Error:
                pass
        return out

    def metrics_text(self) -> str:
        rej_rows = [({"source": s, "reason": r}, float(n)) for s, d in self.all_rejections().items() for r, n in d.items()]
        gauges = {
            "graphloc_queue_depth": ("Messages waiting, by queue.", [
                ({"queue": "estimator"}, float(self.in_flight)), ({"queue": "lidar"}, float(self.lidar_in_flight)),
                ({"queue": "recovery"}, float(max(0, self.replay_left))),
                *[({"queue": "client_outbox", "client": str(i)}, float(c.outbox.qsize())) for i, c in enumerate(self.clients)]]),
            "graphloc_resident_memory_bytes": ("Resident set size by process.",
                                                [({"process": k}, v) for k, v in self.rss_bytes().items()]),
            "graphloc_keyframes": ("Keyframes made by the estimator.", [({}, float(self.worker_status.get("keyframes", 0)))]),
            "graphloc_aligned": ("1 once the world frame is fixed.", [({}, float(bool(self.worker_status.get("aligned"))))]),
            "graphloc_stage_mean_milliseconds": ("Mean ms per call of each estimator stage (building lines: virtual_scan, "
                                                 "segments, association, factor; smoother: update).", [
                ({"part": part, "stage": stage}, float(v))
                for part, d in (self.worker_status.get("stage_ms") or {}).items() for stage, v in d.items()]),
        }
        counters = {
            "graphloc_messages_accepted_total": ("Messages journaled and acknowledged, by kind.",
                                                 [({"kind": k}, float(n)) for k, n in sorted(self.accepted.items())]),
            "graphloc_rejections_total": ("Rejected messages and measurements, by source and reason.", rej_rows),
            "graphloc_journal_records_total": ("Records in the write-ahead journal.", [({}, float(self.journal.records))]),
            "graphloc_deferred_work_total": ("Deferred keyframe work (building lines) done in the estimator's idle "
                                             "time, or forced before the next keyframe's update.", [
                ({"when": k}, float(n)) for k, n in (self.worker_status.get("deferred_runs") or {}).items()]),
            **self._gc_counters(),
        }
        return render_prometheus(self.latency, gauges, counters, self.stages)

    def _gc_counters(self) -> dict[str, tuple[str, list[tuple[dict, float]]]]:
        procs = {"server": self.gc.snapshot(), "estimator": self.worker_gc}
        rows = {"count": [], "total_s": []}
        for proc, snap in procs.items():
            for key in rows:
                rows[key] += [({"process": proc, "generation": str(g)}, float(v)) for g, v in enumerate(snap.get(key, ()))]
        return {"graphloc_gc_collections_total": ("Python garbage collections, by process and generation.", rows["count"]),
                "graphloc_gc_pause_seconds_total": ("Time the interpreter stood still in them.", rows["total_s"])}

    def map_json(self, step: int = 1) -> dict[str, Any]:
        a = self.trajectory.array()[:: max(1, step)]
        lp = self.last_pose.to_json() if self.last_pose is not None else None
        return {"datum": self.datum, "buildings": self.prior_rings, "trajectory": a[:, :4].round(3).tolist(),
                "trajectory_columns": ["t", "x", "y", "z"], "pose": lp, "rejected": self.all_rejections(),
                "health": self.health()}

    def live_json(self, since: int = 0) -> dict[str, Any]:
        a = self.trajectory.array()
        since = max(0, min(int(since), len(a)))
        return {"n": len(a), "since": since, "points": a[since:, 1:3].round(3).tolist(),
                "pose": self.last_pose.to_json() if self.last_pose is not None else None,
                "rejected": self.all_rejections(), "status": self.state,
                "frame": self.worker_status.get("frame"), "keyframes": self.worker_status.get("keyframes", 0),
                "latency_ms": {k: {str(q): round(v * 1e3, 3) for q, v in self.latency.quantiles(k).items()}
                               for k in sorted(self.latency.samples)}}

    def export_map(self, mcap: bool = False) -> Path:
        """Write the causal trajectory + datum as a folder ``--map`` (localization mode) can load; with ``mcap``,
        ``results.mcap`` beside it (``io.mcap_results``: the published keyframe poses, the prior's outlines, the
        rejection counts, and with a Foxglove view on, every fix the estimator's snapshots carried and the local map,
        lines and cones of its last one).

        Checked first, then written whole (``run_outputs.RunFolder``: a hidden sibling swapped in for
        ``map_export/``): a refused export (too few keyframes) leaves nothing behind, not an empty folder that
        ``--map`` would later fail on, and a failed one leaves the last good export as it was."""
        from ..geo import Datum
        from ..io.trajectory_files import write_trajectory
        from ..run_outputs import RunFolder

        d = self._datum_dict()
        datum = Datum.from_dict(d) if d else None  # Datum.to_dict() form
        traj = self.trajectory.trajectory(datum)
        if len(traj) < 2:
            raise ValueError(f"only {len(traj)} keyframe poses published: nothing to export yet")
        with RunFolder(self.state_dir / "map_export", overwrite=True) as folder:  # the daemon's own folder
            write_trajectory(traj, folder.path / "trajectory.tum")
            summary: dict[str, Any] = {"datum": d, "n_keyframes": len(traj), "source": "graphloc serve /map/export"}
            if mcap:
                summary["mcap_messages"] = self._export_mcap(traj, datum, folder.path / "results.mcap")
            (folder.path / "summary.json").write_text(json.dumps(summary, indent=2))
        return folder.final

    def _export_mcap(self, traj, datum, path: Path) -> dict[str, int]:
        from ..io.mcap_results import RunScene, write_results_mcap

        sc = self.scene or {}
        scene = RunScene(traj.timestamps, traj.poses, datum=datum, keyframe_times=traj.timestamps,
                         keyframe_poses=traj.poses, outlines=[np.asarray(r, float) for r in self.prior_rings],
                         rejections=self.all_rejections())
        for key, log in self.fix_log.items():
            if log:
                setattr(scene, key, np.vstack([r for r, _ in log]))
                setattr(scene, key + "_cov", np.vstack([c for _, c in log]))
        for key in ("points", "segments", "edges", "cones"):
            if sc.get(key) is not None:
                setattr(scene, key, np.asarray(sc[key], float))
        scene.cone_colours = list(sc.get("cone_colours") or [])
        if self.foxglove is None:
            scene.notes.append("no Foxglove view on: the estimator sent no fixes, map, lines or cones to export")
        return write_results_mcap(scene, path)
