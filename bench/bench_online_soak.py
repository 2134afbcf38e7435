"""Soak: the Husky bag replayed back to back (time-shifted) faster than real time; per interval, the daemon's own
CPU time per message, the wall-clock latency, the VM's steal share and resident memory.

    .venv/bin/python bench/bench_online_soak.py [--minutes 60] [--interval 300] [--rate 2 --loop-s 300] [--foxglove]

Why CPU time per message: a wall-clock p99 over thousands of samples follows the VM's steal time (below),
which is the machine's, not the daemon's; the CPU time the OS charges to the daemon's own processes
(psutil's per-process ``cpu_times``, user + system, of the server and of its estimator process) is not
inflated by steal, so it says whether the daemon's work per message stays flat over the hour.

Goals, checked at the end over the intervals after the first (warm-up; with two intervals or fewer all of
them, and the output says which): CPU time per message and resident memory flat within 10 %
(spread = (max - min) / mean); wall p99 <= 40 ms in every interval whose steal is under 1 %. The goals'
verdicts and a table of the intervals close the output.

Bounded by --minutes (or --duration, wall seconds) and --max-loops; loopback only. One row per interval:
wall time, ``messages`` (journal records added in the interval: the messages acknowledged, rejections
included), ``cpu_us_per_msg_{server,estimator,total}`` (CPU microseconds per such message), server and
estimator resident memory, and the receipt-to-pose p50 and p99 of that interval alone by kind
(``iv50_*``, ``iv99_*``: the difference of two scrapes of the latency histogram, as Prometheus'
``histogram_quantile(0.99, rate(...[5m]))``), next to the sliding-window summary's p99 (``p99_*``: the
newest 20 000 samples of each kind); beside them the machine's own state over the interval:
``probe_p50_ms`` (identical work, one IMU frame decoded, timed 10 times a second beside the daemon) and the
VM's ``steal_pct`` and ``busy_pct`` from /proc/stat. Steal is what to read the p99 against: a vCPU taken
away 1 % of an interval in slices of milliseconds lands on the messages of that 1 %, which is the p99's own
tail (a 30-min run here: r = 0.97 between an interval's steal and its p99, which rose from 4.5 to 10.8 ms as
steal went from 0.1 to 10 % and fell back with it). ``busy_pct`` near 100 means the machine had no idle
time: other work ran beside the daemon, and its wall figures say as much about that work as about it.
``cpu_probe_units_per_msg`` is the daemon's CPU per message divided by the probe's time: CPU time is not
inflated by steal, but it is by what the guest is not told of (a busy host's shared caches and cores, clock
changes), which slows the probe's identical work by as much; on this VM the probe moved 0.29-0.45 ms between
runs an hour apart with nothing else running.
``--foxglove`` serves the Foxglove view with a client subscribed to every topic and adds the view's time per
round and the estimator's snapshot cost: run with and without it to see what the view costs per message.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import json
import math
import shutil
import sys
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))

from test_online_server import Daemon, _free_port  # noqa: E402

from graphloc.geo import Datum  # noqa: E402
from graphloc.io.source import open_source  # noqa: E402
from graphloc.online.gcstats import GcPauses  # noqa: E402
from graphloc.online.metrics import LATENCY_BUCKETS, histogram_quantile, parse_histogram  # noqa: E402
from graphloc.online.protocol import decode, encode  # noqa: E402
from graphloc.online.replay import replay_messages  # noqa: E402
from graphloc.types import GnssFix, ImuSample  # noqa: E402


def _rot2(a: float) -> np.ndarray:
    return np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])


def loop_transform(msgs) -> tuple[float, np.ndarray, Datum]:
    """(yaw, xy shift, datum) that carries the drive's start pose onto its end pose, from the batch solution.

    The Husky drive ends 13 m and some heading away from where it started. Replayed back to back
    as it is, every loop would teleport the robot there: its fixes jump and the estimator's
    gating and relinearisation spike at each seam, which is the bench, not the daemon. So each
    loop is moved rigidly (about the vertical) to start where the previous one ended.
    """
    from graphloc.config import load_config
    from graphloc.pipeline import OfflinePipeline

    res = OfflinePipeline(load_config(REPO / "data" / "configs" / "husky.yaml"), ["odom", "imu", "gnss"]).run(msgs)
    tr = res.trajectory
    T0, T1 = tr.poses[0], tr.poses[-1]
    dpsi = math.atan2(T1[1, 0], T1[0, 0]) - math.atan2(T0[1, 0], T0[0, 0])
    shift = T1[:2, 3] - _rot2(dpsi) @ T0[:2, 3]  # p -> R p + shift maps the start onto the end
    return dpsi, shift, tr.datum


def looped(msgs, loops: int, stop: threading.Event, seam: tuple[float, np.ndarray, Datum], loop_s: float | None = None):
    """The drive ``loops`` times, each loop time-shifted and moved to continue from the last one's end.

    What carries an absolute position or heading moves: the fixes (and their covariance and course)
    and the AHRS orientation. Body-frame rates, accelerations and wheel twists need nothing; the
    wheel odometry's own pose is left in its odometry frame (the Husky config fuses the twist).
    """
    from scipy.spatial.transform import Rotation

    dpsi, shift, datum = seam
    span = loop_s or msgs[-1].t - msgs[0].t + float(np.median(np.diff([m.t for m in msgs if m.kind == "imu"])))
    enu = {id(m): datum.to_enu(m.lat, m.lon, m.alt) for m in msgs if isinstance(m, GnssFix)}
    R3 = np.eye(3)
    sk = np.zeros(2)  # loop k is p -> R^k p + sk, sk = R s(k-1) + shift
    for k in range(loops):
        R3[:2, :2] = _rot2(k * dpsi)
        qz = Rotation.from_euler("z", k * dpsi)
        for m in msgs:
            if stop.is_set():
                return
            extra = {}
            if isinstance(m, GnssFix) and k:
                e = enu[id(m)]
                xy = R3[:2, :2] @ e[:2] + sk
                lat, lon, _ = datum.to_geodetic(xy[0], xy[1], e[2])
                cov = None if m.covariance_enu is None else R3 @ m.covariance_enu @ R3.T
                extra = {"lat": float(lat), "lon": float(lon), "covariance_enu": cov,
                         "course_rad": None if m.course_rad is None else float((m.course_rad - k * dpsi) % (2 * math.pi))}
            elif isinstance(m, ImuSample) and k and m.orientation_xyzw is not None:
                extra = {"orientation_xyzw": (qz * Rotation.from_quat(m.orientation_xyzw)).as_quat()}
            yield dataclasses.replace(m, t=m.t + k * span, origin=f"loop{k}:{m.origin}", **extra)
        sk = _rot2(dpsi) @ sk + shift


def pin_processes(server_pid: int) -> dict[str, list[int]]:
    """Estimator (the server's child) on the last CPU; server and this process (the client) on the rest."""
    import os

    import psutil

    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) < 2:
        return {}
    server = psutil.Process(server_pid)
    kids = [c for c in server.children(recursive=True) if "spawn_main" in " ".join(c.cmdline())]
    rest = cpus[:-1]

    def pin(pid: int, to: list[int]) -> None:  # every thread: affinity is per thread, and threads keep theirs
        for tid in os.listdir(f"/proc/{pid}/task"):
            os.sched_setaffinity(int(tid), to)

    for proc in kids:
        pin(proc.pid, [cpus[-1]])
    pin(server_pid, rest)
    pin(os.getpid(), rest)
    out = {"estimator": [cpus[-1]], "server_and_client": rest}
    print(json.dumps({"pinned": out, "estimator_pids": [k.pid for k in kids]}), flush=True)
    return out


def cpu_ticks() -> dict[str, int]:
    """The machine's CPU time since boot from /proc/stat, in ticks: busy, idle and steal (Linux; {} elsewhere).

    Steal is the time the hypervisor ran another guest while this VM's vCPU wanted to run: what the
    daemon cannot see or change, and the first suspect when a whole interval's latency moves at once."""
    try:
        f = Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]
    except OSError:
        return {}
    user, nice, system, idle, iowait, irq, softirq, steal = (int(x) for x in f[:8])
    return {"busy": user + nice + system + irq + softirq, "idle": idle + iowait, "steal": steal}


class SpeedProbe:
    """The server's first piece of work on every message, decoding one IMU frame, timed 10 times a second
    in a thread of this process: the machine's speed over the run, measured beside the daemon.

    Why: the work is identical every time, so a change in its median between intervals is the machine's
    (a neighbour on the host, the vCPU's wake-up from idle), not the daemon's. It sleeps between
    calls as the server does between frames; 0.5 ms a 100 ms is 0.5 % of a core. On this project's
    2-core VM, idle, its median over 10 s windows moved 0.445-0.551 ms (21 %)."""

    def __init__(self, every_s: float = 0.1) -> None:
        self.every_s = float(every_s)
        self.samples: list[float] = []
        self._stop = threading.Event()
        self._frame = encode(ImuSample(t=1.0, accel=np.ones(3), gyro=np.ones(3), orientation_xyzw=np.array([0, 0, 0, 1.0]),
                                       orientation_covariance=np.eye(3), accel_covariance=np.eye(3),
                                       gyro_covariance=np.eye(3), origin="probe"), 1)
        self._th = threading.Thread(target=self._run, daemon=True)

    def work(self) -> float:
        t0 = time.perf_counter()
        decode(self._frame)
        return time.perf_counter() - t0

    def _run(self) -> None:
        while not self._stop.wait(self.every_s):
            self.samples.append(self.work())

    def start(self) -> "SpeedProbe":
        self._th.start()
        return self

    def take(self) -> dict[str, float]:
        s, self.samples = self.samples, []
        if not s:
            return {}
        return {"probe_p50_ms": float(np.median(s)) * 1e3}

    def stop(self) -> None:
        self._stop.set()


class DaemonCpu:
    """CPU seconds (user + system) the OS charged to the server process and to its estimator process(es) since
    the last call. An estimator restarted mid-run is a new pid: its time counts from zero, the dead one's last
    reading stays counted."""

    def __init__(self, server_pid: int) -> None:
        import psutil

        self.server = psutil.Process(server_pid)
        self._last: dict[int, float] = {}
        self.take()

    def _estimators(self) -> list:
        import psutil

        out = []
        for c in self.server.children(recursive=True):
            try:
                if "spawn_main" in " ".join(c.cmdline()):
                    out.append(c)
            except psutil.Error:
                continue
        return out

    def take(self) -> dict[str, float]:
        import psutil

        got = {"server": 0.0, "estimator": 0.0}
        for role, procs in (("server", [self.server]), ("estimator", self._estimators())):
            for p in procs:
                try:
                    t = p.cpu_times()
                except psutil.Error:
                    continue
                now = float(t.user + t.system)
                got[role] += now - self._last.get(p.pid, 0.0)
                self._last[p.pid] = now
        return got


def scrape(d: Daemon, prev_hist: dict) -> dict:
    """One row: memory, sliding p99, and the p99 since the previous scrape (``prev_hist`` is updated)."""
    txt = d.get("/metrics").text
    row = {}
    hist = parse_histogram(txt)
    for kind, counts in hist.items():
        before = prev_hist.get(kind)
        delta = counts - before if before is not None else counts
        if delta.sum() > 0:
            row["iv50_" + kind + "_ms"] = histogram_quantile(0.50, LATENCY_BUCKETS, delta) * 1e3
            row["iv99_" + kind + "_ms"] = histogram_quantile(0.99, LATENCY_BUCKETS, delta) * 1e3
            row["n_" + kind] = int(delta.sum())
    new_gc: dict = {}
    for line in txt.splitlines():
        if line.startswith("graphloc_resident_memory_bytes{"):
            row["rss_" + line.split('process="')[1].split('"')[0] + "_mb"] = float(line.split()[-1]) / 2**20
        elif line.startswith("graphloc_pose_latency_seconds{") and 'quantile="0.99"' in line:
            row["p99_" + line.split('kind="')[1].split('"')[0] + "_ms"] = float(line.split()[-1]) * 1e3
        elif line.startswith(("graphloc_gc_pause_seconds_total{", "graphloc_gc_collections_total{")):
            lab = line.split("{")[1].split("}")[0]
            proc, gen = lab.split('process="')[1].split('"')[0], lab.split('generation="')[1].split('"')[0]
            unit, scale = ("ms", 1e3) if "pause" in line else ("n", 1.0)
            key = f"gc{gen}_{proc}_{unit}"
            v = float(line.split()[-1]) * scale
            row[key] = v - prev_hist.get(key, 0.0)
            new_gc[key] = v
        elif line.startswith("graphloc_journal_records_total"):
            row["acked"] = int(float(line.split()[-1]))
    prev_hist.clear()
    prev_hist.update(hist)
    prev_hist.update(new_gc)
    return row


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=60.0, help="how long to soak (wall minutes)")
    ap.add_argument("--duration", type=float, default=None, help="the same in seconds (overrides --minutes)")
    ap.add_argument("--interval", type=float, default=300.0, help="seconds per row (the goals are per 5 minutes)")
    ap.add_argument("--rate", type=float, default=0.0, help="x real time; 0 = as fast as acknowledged")
    ap.add_argument("--max-loops", type=int, default=200)
    ap.add_argument("--pin", action="store_true",
                    help="the estimator process alone on the last CPU, the server and this replay client on the others "
                         "(on 2 cores the three otherwise take turns on both, and each turn is a latency sample)")
    ap.add_argument("--loop-s", type=float, default=None,
                    help="loop only the first this many seconds of the bag (it is 395 s); interval x rate makes every "
                         "interval hold the same drive once, so intervals differ only by what the daemon does")
    ap.add_argument("--foxglove", action="store_true",
                    help="serve the Foxglove view too (--foxglove-port) with a client subscribed to every topic: run "
                         "with and without it to see what the view costs the daemon per message")
    ap.add_argument("--out", type=Path, default=REPO / "out" / "bench_online" / "soak")
    a = ap.parse_args()
    a.duration = a.duration if a.duration is not None else 60.0 * a.minutes
    if not a.duration > 0 or not a.interval > 0:
        ap.error("--minutes/--duration and --interval must be positive")
    if a.out.exists():
        shutil.rmtree(a.out)
    msgs = open_source(REPO / "data" / "bags" / "husky_test1.bag").read_all()
    if a.loop_s:
        msgs = [m for m in msgs if m.t < msgs[0].t + a.loop_s]
    seam = loop_transform(msgs)
    print(json.dumps({"seam": {"yaw_deg": round(math.degrees(seam[0]), 2), "shift_m": np.round(seam[1], 2).tolist()}}), flush=True)
    fox_args = ["--foxglove-port", str(_free_port())] if a.foxglove else []
    d = Daemon(a.out / "state", "--config", str(REPO / "data" / "configs" / "husky.yaml"), "--sensors", "odom,imu,gnss",
               *fox_args).start()
    if a.pin:
        pin_processes(d.proc.pid)
    stop = threading.Event()
    viewer = {}
    if a.foxglove:
        viewer["thread"] = threading.Thread(target=_watch, args=(int(fox_args[1]), stop, viewer, a.duration + 300),
                                            daemon=True)
        viewer["thread"].start()
    res = {}

    def run():
        res["r"] = asyncio.run(replay_messages(looped(msgs, a.max_loops, stop, seam, a.loop_s), d.url, rate=a.rate, window=512,
                                               drain_timeout_s=120))

    th = threading.Thread(target=run, daemon=True)
    rows = []
    prev_hist: dict = {}
    client_gc = GcPauses()  # the replay client runs in this process: its pauses delay sends, then burst them
    prev_client = client_gc.snapshot()
    probe = SpeedProbe().start()
    cpu = DaemonCpu(d.proc.pid)
    acked_before = 0
    ticks = cpu_ticks()
    t0 = time.monotonic()
    th.start()
    try:
        while time.monotonic() - t0 < a.duration and th.is_alive():
            time.sleep(min(a.interval, max(0.1, a.duration - (time.monotonic() - t0))))
            row = {"wall_s": round(time.monotonic() - t0, 1), **scrape(d, prev_hist)}
            snap = client_gc.snapshot()
            for g in range(3):
                row[f"gc{g}_client_n"] = snap["count"][g] - prev_client["count"][g]
                row[f"gc{g}_client_ms"] = (snap["total_s"][g] - prev_client["total_s"][g]) * 1e3
            row["gc2_client_longest_ms"] = snap["longest_s"][2] * 1e3
            prev_client = snap
            row.update(probe.take())
            used = cpu.take()
            n_iv = row.get("acked", acked_before) - acked_before
            acked_before = row.get("acked", acked_before)
            row["messages"] = n_iv
            if n_iv > 0:
                for role, sec in used.items():
                    row[f"cpu_us_per_msg_{role}"] = 1e6 * sec / n_iv
                row["cpu_us_per_msg_total"] = 1e6 * sum(used.values()) / n_iv
                if row.get("probe_p50_ms"):
                    # the same CPU time in units of the probe's identical work: the machine's own speed (host
                    # contention the guest is not told of as steal, clock changes) taken out
                    row["cpu_probe_units_per_msg"] = row["cpu_us_per_msg_total"] / (1e3 * row["probe_p50_ms"])
            now = cpu_ticks()
            if ticks and now:
                total = sum(now[k] - ticks[k] for k in now) or 1
                row["steal_pct"] = 100.0 * (now["steal"] - ticks["steal"]) / total
                row["busy_pct"] = 100.0 * (now["busy"] - ticks["busy"]) / total
            ticks = now
            if a.foxglove:
                fox = d.get("/health").json().get("foxglove", {})
                row["foxglove_publish_ms_mean"] = fox.get("publish_ms_mean")
                row["foxglove_scene_build_ms"] = fox.get("scene_build_ms")
                row["foxglove_messages"] = sum(v for k, v in fox.get("published", {}).items() if k != "errors")
            rows.append(row)
            print(json.dumps({k: (round(v, 2) if isinstance(v, float) else v) for k, v in row.items()}), flush=True)
        stop.set()
        probe.stop()
        th.join(timeout=180)
    finally:
        d.stop()
    steady = rows[1:] if len(rows) > 2 else rows
    summary = {}
    kept = ("rss_", "p99_", "iv50_", "iv99_", "probe_", "cpu_")
    for key in sorted({k for r in steady for k in r if k.startswith(kept)}):
        vals = [r[key] for r in steady if key in r]
        mean = sum(vals) / len(vals)
        summary[key] = {"first": round(vals[0], 2), "last": round(vals[-1], 2), "mean": round(mean, 2),
                        "spread_pct": round(100 * (max(vals) - min(vals)) / mean, 1) if mean else 0.0}
    pairs = [(r["steal_pct"], r["iv99_all_ms"]) for r in steady if "steal_pct" in r and "iv99_all_ms" in r]
    if len(pairs) >= 3 and np.ptp([a for a, _ in pairs]) > 0 and np.ptp([b for _, b in pairs]) > 0:
        st, p99 = np.array(pairs).T
        slope, icpt = np.polyfit(st, p99, 1)
        summary["p99_vs_steal"] = {"pearson_r": round(float(np.corrcoef(st, p99)[0, 1]), 3),
                                   "ms_at_no_steal": round(float(icpt), 2), "ms_per_steal_pct": round(float(slope), 3),
                                   "steal_pct_range": [round(float(st.min()), 2), round(float(st.max()), 2)]}
    goals = check_goals(steady, summary, warm_up_left_out=len(steady) < len(rows))
    if a.foxglove:
        viewer["thread"].join(timeout=10)
        summary["foxglove_viewer"] = {k: v for k, v in viewer.items() if k != "thread"}
    out = {"rows": rows, "summary": summary, "goals": goals, "messages_acked": rows[-1].get("acked") if rows else 0,
           "wall_s": round(time.monotonic() - t0, 1)}
    (a.out / "soak.json").write_text(json.dumps(out, indent=2))
    print(json.dumps({"summary": summary}, indent=1))
    print(table(rows))
    print(json.dumps({"goals": goals}, indent=1))
    print("note: wall-clock figures (p50, p99) are the machine's as much as the daemon's; read them beside steal_pct "
          "and busy_pct (other work on the machine shows in busy_pct)")


FLAT_PCT = 10.0  # CPU time per message and resident memory: (max - min) / mean across the steady intervals
P99_GOAL_MS = 40.0  # in every interval whose steal is under LOW_STEAL_PCT
LOW_STEAL_PCT = 1.0


def _watch(port: int, stop: threading.Event, out: dict, timeout: float) -> None:
    """A Foxglove client subscribed to every topic, decoding what comes until ``stop`` (tests' own client)."""
    from test_foxglove_view import collect

    from graphloc.io.mcap_results import TOPICS

    try:
        got = asyncio.run(collect(f"ws://127.0.0.1:{port}/", list(TOPICS.values()), lambda g: stop.is_set(),
                                  timeout=timeout))
        out["received"] = {k: len(v) for k, v in got.items()}
    except Exception as exc:  # noqa: BLE001 - the viewer's failure is reported, the soak goes on
        out["error"] = f"{type(exc).__name__}: {exc}"


def check_goals(steady: list[dict], summary: dict, warm_up_left_out: bool) -> dict:
    """Each goal with its figure and verdict; a goal with nothing to judge says so instead of passing."""
    out: dict = {"intervals_judged": len(steady), "first_interval_left_out_as_warm_up": warm_up_left_out}
    for key in ("cpu_us_per_msg_total", "cpu_us_per_msg_server", "cpu_us_per_msg_estimator", "cpu_probe_units_per_msg",
                "rss_server_mb", "rss_estimator_mb"):
        if key in summary and len(steady) >= 2:
            sp = summary[key]["spread_pct"]
            out[f"{key}_flat"] = {"spread_pct": sp, "goal_pct": FLAT_PCT, "met": bool(sp <= FLAT_PCT)}
        else:
            out[f"{key}_flat"] = {"met": None, "why": "fewer than two steady intervals"}
    low = [r for r in steady if r.get("steal_pct", 100.0) < LOW_STEAL_PCT and "iv99_all_ms" in r]
    if low:
        worst = max(r["iv99_all_ms"] for r in low)
        out["wall_p99_low_steal"] = {"intervals": len(low), "worst_ms": round(worst, 2), "goal_ms": P99_GOAL_MS,
                                     "met": bool(worst <= P99_GOAL_MS)}
    else:
        out["wall_p99_low_steal"] = {"intervals": 0, "met": None,
                                     "why": f"no interval had steal under {LOW_STEAL_PCT} %"}
    return out


def table(rows: list[dict]) -> str:
    """The intervals as a Markdown table: what the goals read, and the machine's state beside it."""
    cols = [("wall_s", "wall s"), ("messages", "messages"), ("cpu_us_per_msg_server", "server CPU us/msg"),
            ("cpu_us_per_msg_estimator", "estimator CPU us/msg"), ("cpu_us_per_msg_total", "daemon CPU us/msg"),
            ("probe_p50_ms", "probe ms"), ("cpu_probe_units_per_msg", "daemon CPU per msg in probes"),
            ("iv50_all_ms", "wall p50 ms"), ("iv99_all_ms", "wall p99 ms"), ("steal_pct", "steal %"),
            ("busy_pct", "busy %"), ("rss_server_mb", "server RSS MB"), ("rss_estimator_mb", "estimator RSS MB")]
    if any("foxglove_publish_ms_mean" in r for r in rows):
        cols += [("foxglove_publish_ms_mean", "view ms/round"), ("foxglove_scene_build_ms", "snapshot ms"),
                 ("foxglove_messages", "view messages")]
    lines = ["| " + " | ".join(h for _, h in cols) + " |", "|" + " --- |" * len(cols)]
    for r in rows:
        cells = []
        for k, _ in cols:
            v = r.get(k)
            cells.append("" if v is None else (f"{v:.2f}" if isinstance(v, float) else str(v)))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
