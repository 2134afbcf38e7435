"""The work of one log, as a Ray task runs it: check the ledger's fingerprint, else ``graphloc optimise``.

Why the hashing happens here and not in the driver: hashing is a full read of the log, as heavy as opening
it, so it runs where the log is and in parallel with the other logs. A task never raises for a bad log:
every failure (a refusal the command would print, an unexpected exception) comes back as the log's outcome
with its reason, so one log can never stop the others.
"""

from __future__ import annotations

import io
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Optional

from rich.console import Console

__all__ = ["LogJob", "run_log", "outcome_figures"]

CONSOLE_KEEP = 6000  # characters of a run's console text kept in the ledger (its tail)


@dataclass(frozen=True)
class LogJob:
    """One log of the fleet: paths as the user gave them (they appear in summary.json as they would for
    ``graphloc optimise``), resolved against ``cwd``."""

    name: str
    log: str
    out: str
    cwd: str
    config: Optional[str] = None
    prior: Optional[str] = None
    sensors: Optional[str] = None
    gt: Optional[str] = None
    gt_datum: Optional[str] = None


def outcome_figures(summary: dict[str, Any]) -> dict[str, Any]:
    """The fleet table's figures from a run's summary: keyframes, poses, rejections (every frontend's and the
    reader's), the ATE when a ground truth was given."""
    rejected = sum(int(n) for reasons in summary.get("rejected", {}).values() for n in reasons.values())
    rejected += sum(int(n) for n in summary.get("reader", {}).get("rejected", {}).values())
    return {"keyframes": summary.get("n_keyframes"), "poses": summary.get("n_poses"), "rejections": rejected,
            "ate_se3_rmse_m": summary.get("ate_se3_rmse_m"), "ate_absolute_rmse_m": summary.get("ate_absolute_rmse_m")}


def _p(text: Optional[str]) -> Optional[Path]:
    return None if text is None else Path(text)


def run_log(job: LogJob, previous: Optional[dict[str, Any]] = None) -> dict[str, Any]:
    """Skip the log when ``previous`` (its ledger entry) fingerprints the same inputs, else run it; the outcome
    as a ledger entry (status ``ok``, ``skipped`` or ``failed``, reason, figures, wall time, console tail)."""
    from ..optimise_run import OptimiseError, optimise_log
    from .ledger import file_sha256, fingerprint, may_skip

    t0 = time.perf_counter()
    entry: dict[str, Any] = {"name": job.name, "log": job.log, "out": job.out, "job": asdict(job)}
    if os.path.isdir(job.cwd) and os.getcwd() != job.cwd:
        os.chdir(job.cwd)  # a worker on another machine, or one started elsewhere: the paths as given
    buf = io.StringIO()
    console = Console(file=buf, width=120, color_system=None, soft_wrap=True)
    try:
        fp = fingerprint(Path(job.log), _p(job.config), _p(job.prior), _p(job.gt), job.sensors)
    except Exception as exc:  # a missing log, an unreadable or invalid config: the log's reason
        why = str(exc) if isinstance(exc, (OSError, ValueError)) else f"{type(exc).__name__}: {exc}"
        return entry | {"status": "failed", "reason": why, "wall_s": time.perf_counter() - t0}
    entry["fingerprint"] = fp
    if may_skip(previous, fp, Path(job.out)):
        kept = {k: previous[k] for k in ("keyframes", "poses", "rejections", "ate_se3_rmse_m", "ate_absolute_rmse_m",
                                         "config_yaml_sha256", "run_wall_s") if k in previous}
        return entry | kept | {"status": "skipped", "reason": "same inputs and config as the run in its folder",
                               "wall_s": time.perf_counter() - t0}
    try:
        summary = optimise_log(Path(job.log), Path(job.out), config=_p(job.config), prior=_p(job.prior),
                               sensors=job.sensors, gt=_p(job.gt), gt_datum=job.gt_datum,
                               console=console, err_console=console)
    except OptimiseError as exc:
        entry |= {"status": "failed", "reason": str(exc)}
    except Exception as exc:  # anything the command would end with a traceback: still only this log's failure
        entry |= {"status": "failed", "reason": f"{type(exc).__name__}: {exc}"}
    else:
        entry |= {"status": "ok", "reason": "", **outcome_figures(summary),
                  "config_yaml_sha256": file_sha256(Path(job.out) / "config.yaml")}
    wall = time.perf_counter() - t0
    text = buf.getvalue()
    return entry | {"wall_s": wall, "run_wall_s": wall, "console": text[-CONSOLE_KEEP:]}
