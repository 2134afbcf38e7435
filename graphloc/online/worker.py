"""The estimator process: decodes journaled frames, runs OnlineEstimator, sends poses and counters back.

A process, not a thread: KISS-ICP and GTSAM hold the GIL for tens of milliseconds per
keyframe, which would stall the server's IMU-rate answers. Input items (a multiprocessing
queue, FIFO so the estimator sees messages in journal order):

    ("msg", seq, frame_bytes, replay)   a sensor message already accepted and journaled
    ("relocalize", pose_4x4_list, sigmas)
    ("stop",)

Output items: ("ready", status), ("early", seq, pose dict, replay) (a keyframe's odometry pose before its
smoother update), ("done", seq, [pose dicts], replay, (t_start, t_end)), ("stats", status, rejected, gc pauses),
("error", text), ("scene", dict) (with a Foxglove view: foxglove_view.estimator_scene, in idle time).
Nothing a message does can end the loop: an exception is counted and reported.
"""

from __future__ import annotations

import time
import traceback
from typing import Any

__all__ = ["worker_main", "build_estimator"]


def build_estimator(spec: dict[str, Any], predict: bool = False, record_trajectory: bool = True):
    """The estimator a daemon spec describes (config file, sensors, mode, saved map, prior)."""
    from ..config.online import load_daemon_config
    from ..frontend.registry import with_prior_lines
    from ..io.saved_map import load_saved_map
    from .estimator import OnlineEstimator

    cfg, online = load_daemon_config(spec.get("config"))
    prior = None
    datum = None
    if spec.get("prior"):
        from priors import load_prior

        prior = load_prior(spec["prior"])
        datum = prior.datum
    saved = load_saved_map(spec["map"]) if spec.get("map") else None
    sensors = list(spec.get("sensors") or online.sensors)
    if prior is not None:  # a prior given is used, as `graphloc optimise --prior` does: the lines join the LiDAR
        sensors = with_prior_lines(sensors, cfg)
    mode = "localization" if saved is not None else "mapping"
    return OnlineEstimator(cfg, sensors, datum=datum, online=online, mode=mode, saved_map=saved, predict=predict,
                           prior=prior, record_trajectory=record_trajectory)


def _lower_priority(nice: int) -> None:
    """Make this process nicer than the server: an unprivileged process may lower its own priority.

    Why: on a small machine the server (receive, journal, IMU-rate pose) and this process (keyframes:
    KISS-ICP, iSAM2) share cores, and the scheduler would give each its turn; the server's work is a
    fraction of a millisecond a message and waits on nothing, so it should run the moment a frame
    arrives rather than after the estimator's time slice.
    """
    import os

    if nice > 0:
        try:
            os.nice(nice)
        except OSError:  # a platform without it: the same priority, nothing lost
            pass


def worker_main(in_q, out_q, spec: dict[str, Any]) -> None:
    import numpy as np

    from .gcstats import GcPauses
    from .protocol import FrameError, decode

    try:
        est = build_estimator(spec, record_trajectory=False)  # the server keeps the published trajectory
    except Exception as exc:  # a bad config reaches the server as a message, then the process ends
        out_q.put(("error", f"estimator could not start: {type(exc).__name__}: {exc}"))
        return
    errors: dict[str, int] = {}
    gc_pauses = GcPauses()
    _lower_priority(est.online.estimator_nice)
    out_q.put(("ready", est.status()))
    last_stats = 0.0
    max_points = est.online.max_points
    import os
    import queue

    scene_every = spec.get("scene_every_s")  # a Foxglove view is on: send it what only the estimator knows
    next_scene = 0.0

    def scene() -> None:
        nonlocal next_scene
        now = time.monotonic()
        if scene_every and now >= next_scene and in_q.empty():
            from .foxglove_view import estimator_scene

            next_scene = now + scene_every
            try:
                sc = estimator_scene(est, est.online.foxglove_map_points, est.online.foxglove_map_keyframes)
            except Exception as exc:  # noqa: BLE001 - a viewer's snapshot never ends the estimator
                key = f"scene_exception:{type(exc).__name__}"
                errors[key] = errors.get(key, 0) + 1
                return
            out_q.put(("scene", sc))

    parent = os.getppid()
    while True:
        try:
            item = in_q.get(timeout=min(1.0, scene_every or 1.0))
        except queue.Empty:
            if os.getppid() != parent:  # the server was killed (kill -9): an orphan must not linger
                return
            scene()
            continue
        op = item[0]
        if op == "stop":
            break
        if op == "msg":
            _, seq, buf, replay = item
            t_start = time.perf_counter()  # CLOCK_MONOTONIC: the server's clock too (stage latencies)
            poses: list[dict] = []
            def early(p, seq=seq, replay=replay):
                # sent before the smoother update: a client has the scan's pose while iSAM2 runs
                p.seq = seq
                out_q.put(("early", seq, p.to_json(), replay))

            try:
                msg = decode(buf, max_points=max_points).msg
                for p in est.push(msg, early=early):
                    p.seq = seq
                    poses.append(p.to_json())
            except FrameError as exc:  # cannot happen for journaled frames; counted if it does
                errors[f"decode:{exc.reason}"] = errors.get(f"decode:{exc.reason}", 0) + 1
            except Exception as exc:  # noqa: BLE001 - the daemon must survive any one message
                key = f"estimator_exception:{type(exc).__name__}"
                errors[key] = errors.get(key, 0) + 1
                if errors[key] <= 3:
                    out_q.put(("error", f"seq {seq}: {traceback.format_exc(limit=3)}"))
            out_q.put(("done", seq, poses, replay, (t_start, time.perf_counter())))
            while in_q.empty():  # the keyframe work that can wait (building lines) runs while nothing else does
                try:
                    if not est.idle():
                        break
                except Exception as exc:  # noqa: BLE001 - the daemon must survive any one keyframe's lines
                    key = f"deferred_exception:{type(exc).__name__}"
                    errors[key] = errors.get(key, 0) + 1
                    if errors[key] <= 3:
                        out_q.put(("error", f"deferred work: {traceback.format_exc(limit=3)}"))
        elif op == "relocalize":
            try:
                est.relocalize(np.asarray(item[1], float).reshape(4, 4), item[2] if len(item) > 2 and item[2] else
                               (0.05, 0.05, 0.2, 2.0, 2.0, 2.0))
            except ValueError as exc:
                out_q.put(("error", f"relocalize: {exc}"))
        now = time.monotonic()
        if now - last_stats > 0.5 or in_q.empty():
            rej = est.rejected()
            if errors:
                rej["worker"] = dict(errors)
            out_q.put(("stats", est.status(), rej, gc_pauses.snapshot()))
            last_stats = now
        scene()  # after the message and the deferred work, and only while nothing waits
    rej = est.rejected()
    if errors:
        rej["worker"] = dict(errors)
    out_q.put(("stats", est.status(), rej, gc_pauses.snapshot()))
