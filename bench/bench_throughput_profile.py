"""Where a fused batch run's wall time and memory go, phase by phase: the profile every throughput change is measured against.

    .venv/bin/python bench/bench_throughput_profile.py [--sim DIR] [--length 300] [--sensors lidar,odom,imu,gnss] [--kiss]
        [--memory]

1. A simulated drive (``graphloc simulate urban``, the bundled Bavarian extract, VLP-16 at 10 Hz,
   IMU, wheels, canyon GNSS), reused from ``--sim`` when the folder already holds one.
2. Reading and decoding the bag alone (``open_source(bag).read_all()``): wall time, messages per
   kind, and the resident memory the decoded messages hold.
3. The pipeline as ``graphloc optimise`` runs it (default config, the sensors the log has), once
   plainly for its wall time and peak memory, once under cProfile for the breakdown: KISS-ICP's own
   registration, the registration covariance, the IMU / wheel / GNSS frontends' per-message
   ``push`` (Python calls per message: the 100 Hz IMU and 50 Hz wheels), keyframe bookkeeping,
   the building / landmark work if any, LM, loop closing, and the outputs
   (``write_run_outputs``). cProfile inflates Python-heavy phases more than compiled ones, so the
   shares are of the profiled run; the plain run's wall time is the figure to compare.
4. ``--kiss``: ``graphloc optimise BAG`` as a command (the log streamed, as a user runs it) and KISS-ICP's own
   CLI (``kiss_icp_pipeline --topic /points BAG``) on the same bag, each one's wall time and peak memory
   (psutil, sampled every 50 ms), for the ratios the throughput goal names. The in-process run of step 3
   holds the whole decoded log first, so its peak is not the command's.
5. ``--memory``: a streamed run under tracemalloc, and the lines of code holding the most memory at its end.
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import resource
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path

import psutil

REPO = Path(__file__).resolve().parents[1]

# (label, module path fragment, function name): cumulative time of these calls in the profile
PHASES = [
    ("KISS-ICP registration (compiled)", "kiss_icp", "register_frame"),
    ("registration covariance", "registration_covariance", "point_to_plane_information"),
    ("LiDAR frontend push (deskew, bookkeeping, registration)", "frontend/lidar_odometry", "push"),
    ("IMU frontend push (per message)", "frontend/imu", "push"),
    ("wheel frontend push (per message)", "frontend/wheel_odometry", "push"),
    ("GNSS frontend push (per message)", "frontend/gnss", "push"),
    ("keyframe bookkeeping (GraphBuilder._add_keyframe)", "graphloc/estimator", "_add_keyframe"),
    ("building lines (after_optimise)", "frontend/buildings", "after_optimise"),
    ("Levenberg-Marquardt (BatchSmoother.optimise)", "graph/smoother", "optimise"),
    ("loop closing (close_loops)", "loops/closer", "close_loops"),
]


def _rss_mb() -> float:
    return psutil.Process().memory_info().rss / 2 ** 20


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def simulate(d: Path, length: float) -> Path:
    if not (d / "manifest.json").exists():
        from graphloc.config.sim import RouteConfig, UrbanSimConfig, lidar_preset
        from graphloc.sim.urban import simulate_urban

        t = time.perf_counter()
        simulate_urban(d, osm=REPO / "data" / "sim" / "bavaria_small.osm",
                       config=UrbanSimConfig(route=RouteConfig(length=length), lidar=lidar_preset("vlp16")))
        print(f"simulated {length:.0f} m in {time.perf_counter() - t:.1f} s", flush=True)
    return d / "bag"


def _cumulative(stats: pstats.Stats, fragment: str, name: str) -> tuple[float, int]:
    tot, calls = 0.0, 0
    for (file, _, func), (cc, nc, tt, ct, callers) in stats.stats.items():
        if func == name and fragment in file.replace("\\", "/"):
            tot += ct
            calls += nc
    return tot, calls


def kiss_cli(bag: Path) -> tuple[float, float]:
    exe = Path(sys.executable).with_name("kiss_icp_pipeline")
    return _timed_command([str(exe), "--topic", "/points", str(bag)])


def graphloc_cli(bag: Path) -> tuple[float, float]:
    """``graphloc optimise BAG -o OUT`` as a user runs it (the log streamed, not read whole first)."""
    exe = Path(sys.executable).with_name("graphloc")
    return _timed_command([str(exe), "optimise", str(bag), "-o", "run"])


def _timed_command(cmd: list[str]) -> tuple[float, float]:
    """Wall time and peak resident memory (the process and its children, sampled every 50 ms) of a command."""
    out = Path(tempfile.mkdtemp())
    peak = [0.0]
    t = time.perf_counter()
    p = subprocess.Popen(cmd, cwd=out, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    proc = psutil.Process(p.pid)

    def watch() -> None:
        while p.poll() is None:
            try:
                peak[0] = max(peak[0], sum(c.memory_info().rss for c in [proc, *proc.children(recursive=True)]) / 2 ** 20)
            except psutil.Error:
                pass
            time.sleep(0.05)

    th = threading.Thread(target=watch, daemon=True)
    th.start()
    p.wait()
    wall = time.perf_counter() - t
    th.join()
    shutil.rmtree(out, ignore_errors=True)
    return wall, peak[0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sim", type=Path, default=Path("/tmp/graphloc_throughput_300m"))
    ap.add_argument("--length", type=float, default=300.0)
    ap.add_argument("--sensors", default="lidar,odom,imu,gnss")
    ap.add_argument("--kiss", action="store_true", help="also run `graphloc optimise` and KISS-ICP's own CLI on "
                    "the bag as commands (wall time, peak memory)")
    ap.add_argument("--memory", action="store_true", help="also a streamed run under tracemalloc: what holds memory")
    a = ap.parse_args()

    from graphloc.config import GraphlocConfig
    from graphloc.io.source import open_source
    from graphloc.pipeline import OfflinePipeline
    from graphloc.run_outputs import write_run_outputs

    bag = simulate(a.sim, a.length)
    sensors = a.sensors.split(",")
    rss0 = _rss_mb()
    t = time.perf_counter()
    msgs = open_source(bag).read_all()
    read_s = time.perf_counter() - t
    held = _rss_mb() - rss0
    kinds = Counter(m.kind for m in msgs)
    n_scans = kinds.get("lidar", 0)
    span = msgs[-1].t - msgs[0].t
    print(f"bag: {len(msgs)} messages {dict(kinds)} over {span:.1f} s; read + decode {read_s:.2f} s; "
          f"the decoded messages hold {held:.0f} MB", flush=True)

    t = time.perf_counter()
    res = OfflinePipeline(GraphlocConfig(), sensors).run(msgs)
    run_s = time.perf_counter() - t
    out = Path(tempfile.mkdtemp())
    t = time.perf_counter()
    write_run_outputs(res, out / "run")
    write_s = time.perf_counter() - t
    peak = _peak_mb()
    total = read_s + run_s + write_s
    print(f"plain run: pipeline {run_s:.2f} s, outputs {write_s:.2f} s, with reading {total:.2f} s = "
          f"{n_scans / total:.1f} scans/s, {span / total:.2f}x real time; peak resident memory {peak:.0f} MB", flush=True)
    print(f"  the pipeline's own timings: {res.timings}")

    prof = cProfile.Profile()
    t = time.perf_counter()
    prof.enable()
    res2 = OfflinePipeline(GraphlocConfig(), sensors).run(msgs)
    write_run_outputs(res2, out / "run2")
    prof.disable()
    prof_s = time.perf_counter() - t
    st = pstats.Stats(prof)
    print(f"profiled run: {prof_s:.2f} s (the profiler's own overhead included); cumulative time per phase "
          "(phases nest: the LiDAR push holds the registration and the covariance):")
    print(f"  {'phase':58s} {'s':>8s} {'share':>6s} {'calls':>8s}")
    for label, frag, name in PHASES:
        ct, nc = _cumulative(st, frag, name)
        if nc:
            print(f"  {label:58s} {ct:8.2f} {100 * ct / prof_s:5.1f}% {nc:8d}")
    ct, nc = _cumulative(st, "run_outputs", "write_run_outputs")
    print(f"  {'outputs (write_run_outputs)':58s} {ct:8.2f} {100 * ct / prof_s:5.1f}% {nc:8d}")
    print(f"  {'reading + decoding (separate pass above)':58s} {read_s:8.2f}")
    shutil.rmtree(out, ignore_errors=True)

    if a.memory:
        held_by(bag, sensors)
    if a.kiss:
        gwall, gpeak = graphloc_cli(bag)
        print(f"`graphloc optimise BAG` (streamed, as a user runs it): {gwall:.2f} s, peak {gpeak:.0f} MB", flush=True)
        wall, kpeak = kiss_cli(bag)
        print(f"KISS-ICP's own CLI on the same bag: {wall:.2f} s, peak {kpeak:.0f} MB; "
              f"graphloc / KISS-ICP wall {gwall / wall:.2f}, memory {gpeak / max(kpeak, 1):.2f} (the command's); "
              f"this bench's in-process run (the log decoded whole first) {total / wall:.2f} / {peak / max(kpeak, 1):.2f}")


def held_by(bag: Path, sensors: list[str], top: int = 12) -> None:
    """Who holds the memory at the end of a streamed pipeline run (tracemalloc, by file and line; compiled
    libraries' own allocations, KISS-ICP's voxel map among them, are not seen by it)."""
    import tracemalloc

    from graphloc.config import GraphlocConfig
    from graphloc.io.source import open_source
    from graphloc.pipeline import OfflinePipeline

    tracemalloc.start(1)
    res = OfflinePipeline(GraphlocConfig(), sensors).run(iter(open_source(bag)))
    snap = tracemalloc.take_snapshot()
    cur, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    print(f"Python allocations after a streamed run: {cur / 2 ** 20:.0f} MB held, {peak / 2 ** 20:.0f} MB at the peak; "
          f"the largest holders:")
    for st in snap.statistics("lineno")[:top]:
        fr = st.traceback[0]
        print(f"  {st.size / 2 ** 20:8.1f} MB  {st.count:8d} blocks  {fr.filename.split('site-packages/')[-1]}:{fr.lineno}")
    del res


if __name__ == "__main__":
    main()
