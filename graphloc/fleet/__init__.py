"""Many logs at once on Ray: one ``graphloc optimise`` per log, resumable, with a fleet report.

- :mod:`.runner`: plan the jobs (folder names, configs, ground truths), start or join Ray, one task per log,
  a progress bar over logs;
- :mod:`.tasks`: what one task does (skip by fingerprint, else :func:`graphloc.optimise_run.optimise_log`);
- :mod:`.ledger`: the input hashes and the skip rule (``OUT/fleet.json``);
- :mod:`.report`: ``OUT/fleet.csv`` and ``OUT/fleet.html``.

Ray is imported only when a fleet runs.
"""

from .runner import FleetError, FleetResult, plan_jobs, run_fleet

__all__ = ["FleetError", "FleetResult", "plan_jobs", "run_fleet"]
