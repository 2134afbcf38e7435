"""Many logs, one Ray task each: ``graphloc optimise-many``.

Why Ray and not a process pool: the same code runs on a laptop (a local Ray started here, quietly, and shut
down after) and on a cluster (``address``: an existing Ray, which is left running); Ray places each task on a
worker with ``cpus_per_log`` free CPUs and reports a crashed worker as that task's error.

Rules the runner states:

- a log's folder is ``OUT/<name>``: the log's file or folder name up to its first dot (``husky_test1.bag`` ->
  ``husky_test1``, ``aces.clf.bz2`` -> ``aces``, a rosbag2 folder ``drive3/bag`` -> ``bag``); logs whose names
  collide get their parent folders' names prefixed, joined by ``-``, until every name differs
  (``drive3-bag``, ``drive4-bag``);
- a log's config is the first ``config_for`` pattern (``fnmatch`` on the path as given) that matches it,
  else ``config``; its ground truth is the file ``gt_beside`` names in the log's own folder, when there;
- a log fails alone: its reason goes to the ledger and the fleet table, the other logs run on.
"""

from __future__ import annotations

import fnmatch
import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional, Sequence

from rich.console import Console

from .ledger import Ledger
from .tasks import LogJob, run_log

__all__ = ["FleetError", "FleetResult", "plan_jobs", "run_fleet", "start_ray"]


class FleetError(ValueError):
    """The fleet cannot start (no logs, a log given twice, a bad option); one line, nothing run."""


@dataclass
class FleetResult:
    """Every log's ledger entry in the order given, where the reports are, and the timings."""

    out: Path
    entries: list[dict[str, Any]]
    wall_s: float
    ray_init_s: float
    files: dict[str, Path] = field(default_factory=dict)

    def count(self, status: str) -> int:
        return sum(e["status"] == status for e in self.entries)


def _base_name(log: Path) -> str:
    name = log.name.split(".")[0]
    return name or log.name


def log_names(logs: Sequence[Path]) -> list[str]:
    """Output folder names by the module's rule (unique; a log given twice is a FleetError)."""
    resolved = [Path(os.path.abspath(p)) for p in logs]
    seen: dict[Path, Path] = {}
    for given, r in zip(logs, resolved):
        if r in seen:
            raise FleetError(f"{given}: given twice (as {seen[r]} too)")
        seen[r] = given
    names = [_base_name(r) for r in resolved]
    depth = [0] * len(names)
    while True:
        clash = {n for n in names if names.count(n) > 1}
        if not clash:
            return names
        grew = False
        for i, n in enumerate(names):
            if n in clash and depth[i] + 1 < len(resolved[i].parts):
                depth[i] += 1
                parents = [p.name for p in reversed(resolved[i].parents)][-depth[i]:]
                names[i] = "-".join([*parents, _base_name(resolved[i])])
                grew = True
        if not grew:  # cannot happen for distinct paths; kept so a loop can never spin
            raise FleetError(f"cannot give distinct folder names to {', '.join(sorted(clash))}")


def _config_for(log: str, config: Optional[Path], config_for: Sequence[str]) -> Optional[Path]:
    for rule in config_for:
        pattern, sep, path = rule.partition("=")
        if not sep or not pattern or not path:
            raise FleetError(f"--config-for {rule!r}: give PATTERN=CONFIG.yaml (e.g. '*.clf*=carmen_2d.yaml')")
        if fnmatch.fnmatch(log, pattern) or fnmatch.fnmatch(Path(log).name, pattern):
            return Path(path)
    return config


def plan_jobs(logs: Sequence[Path], out: Path, config: Optional[Path] = None, config_for: Sequence[str] = (),
              prior: Optional[Path] = None, sensors: Optional[str] = None, gt_beside: Optional[str] = None,
              gt_datum: Optional[str] = None) -> list[LogJob]:
    """One job per log by the module's rules (names, config, ground truth)."""
    if not logs:
        raise FleetError("no logs given")
    names = log_names([Path(p) for p in logs])
    jobs = []
    for log, name in zip(logs, names):
        cfg = _config_for(str(log), config, config_for)
        gt = Path(log).parent / gt_beside if gt_beside else None
        jobs.append(LogJob(name=name, log=str(log), out=str(Path(out) / name), cwd=os.getcwd(),
                           config=None if cfg is None else str(cfg), prior=None if prior is None else str(prior),
                           sensors=sensors, gt=str(gt) if gt is not None and gt.is_file() else None,
                           gt_datum=gt_datum))
    return jobs


def start_ray(address: Optional[str], num_cpus: Optional[int]) -> tuple[bool, float]:
    """Connect to the Ray at ``address``, or start a quiet local one (no dashboard, workers' output kept out of
    this console); returns whether this call started it (then it is shut down after) and the seconds it took."""
    import ray

    t0 = time.perf_counter()
    if ray.is_initialized():
        return False, 0.0
    quiet = dict(include_dashboard=False, log_to_driver=False, configure_logging=True, logging_level=logging.ERROR)
    if address:
        ray.init(address=address, **quiet)
    else:
        ray.init(num_cpus=num_cpus or os.cpu_count() or 1, **quiet)
    return True, time.perf_counter() - t0


def _correction_table(out: Path, entries: Sequence[dict[str, Any]], prior: Optional[Path]) -> dict[str, str]:
    """With a prior, the runs' building shifts pooled into ``OUT/building_corrections.*``
    (:mod:`graphloc.fleet.building_table`); nothing when no run matched a building."""
    from .building_table import prior_for_table, run_dirs_with_shifts, write_correction_table

    if prior is None:
        return {}
    dirs = run_dirs_with_shifts(Path(e["out"]) for e in entries if e["status"] in ("ok", "skipped"))
    if not dirs:
        return {}
    res = write_correction_table(out, dirs, prior_for_table(prior))
    return {"building_corrections_geojson": res["geojson"], "building_corrections_csv": res["csv"]}


def run_fleet(logs: Sequence[Path], out: Path, *, config: Optional[Path] = None, config_for: Sequence[str] = (),
              prior: Optional[Path] = None, sensors: Optional[str] = None, gt_beside: Optional[str] = None,
              gt_datum: Optional[str] = None, address: Optional[str] = None, cpus_per_log: float = 1.0,
              num_cpus: Optional[int] = None, console: Optional[Console] = None) -> FleetResult:
    """Run (or skip, see :mod:`graphloc.fleet.ledger`) every log on Ray; write ``OUT/fleet.json`` after each
    finished log and ``OUT/fleet.csv`` / ``OUT/fleet.html`` at the end."""
    import ray
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from .report import status_counts, write_reports

    if not cpus_per_log > 0:
        raise FleetError(f"--cpus-per-log must be > 0, got {cpus_per_log}")
    if num_cpus is not None and num_cpus < 1:
        raise FleetError(f"--local-cpus must be >= 1, got {num_cpus}")
    t0 = time.perf_counter()
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise FleetError(f"{out}: is a file, not a folder")
    jobs = plan_jobs(logs, out, config, config_for, prior, sensors, gt_beside, gt_datum)
    out.mkdir(parents=True, exist_ok=True)
    ledger = Ledger.load(out)
    console = console or Console(stderr=True)
    started, init_s = start_ray(address, num_cpus)
    try:
        task = ray.remote(run_log).options(num_cpus=cpus_per_log, max_retries=0)
        pending = {task.remote(job, ledger.entries.get(job.name)): job for job in jobs}
        done: dict[str, dict[str, Any]] = {}
        with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                      console=console, transient=False) as prog:
            bar = prog.add_task(f"{len(jobs)} logs", total=len(jobs))
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=1)
                job = pending.pop(ready[0])
                try:
                    entry = ray.get(ready[0])
                except Exception as exc:  # the worker died (memory, a crash in compiled code): this log only
                    entry = {"name": job.name, "log": job.log, "out": job.out, "status": "failed",
                             "reason": f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"}
                done[job.name] = entry
                ledger.entries[job.name] = entry
                ledger.save()
                n = status_counts(done.values())
                prog.update(bar, advance=1, description=f"{len(jobs)} logs: {n['ok']} run, {n['skipped']} skipped, "
                                                        f"{n['failed']} failed")
    finally:
        if started:
            ray.shutdown()
    entries = [done[j.name] for j in jobs]
    wall = time.perf_counter() - t0
    files = write_reports(out, entries, {"wall_s": wall, "ray_init_s": init_s, "address": address or "local",
                                         "cpus_per_log": cpus_per_log})
    files.update(_correction_table(out, entries, prior))
    return FleetResult(out=out, entries=entries, wall_s=wall, ray_init_s=init_s, files=files)
