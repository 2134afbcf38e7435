"""The fleet's resume ledger: what each log's run was made from, so a rerun can skip what is already done.

Rule for a skip: the log's folder ``OUT/<name>/`` holds a committed run (its summary.json), the ledger
(``OUT/fleet.json``) says that run succeeded, and it was made from the same inputs: the same bytes of the
log (every file under it, hashed in chunks: size and mtime are not enough, a copied or re-recorded log keeps
them), the same validated config (every field after defaults are filled in, so two YAML files that mean the
same thing match), the same prior and ground-truth bytes and the same sensor list. The run's own
config.yaml (the resolved config it wrote) must still be the bytes the ledger recorded, so a folder changed
or replaced by hand is rerun, never trusted. A failed log is always retried.

The ledger is rewritten whole (atomically) after every finished log, so an interrupted fleet resumes from
the logs that did finish.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any, Optional

from ..io.file_hash import feed_file, file_sha256

__all__ = ["LEDGER_NAME", "Ledger", "file_sha256", "log_sha256", "config_sha256", "fingerprint", "may_skip"]

LEDGER_NAME = "fleet.json"
FORMAT = "graphloc-fleet-ledger"
VERSION = 1


def log_sha256(log: Path) -> str:
    """SHA-256 over a log's bytes: a file, or every file under a folder (a rosbag2 or KITTI drive) in sorted
    relative-path order, each path and size hashed before its contents so a renamed or split file differs."""
    log = Path(log)
    if log.is_file():
        return file_sha256(log)
    if not log.is_dir():
        raise FileNotFoundError(f"{log}: no such log file or folder")
    h = hashlib.sha256()
    for p in sorted(q for q in log.rglob("*") if q.is_file()):
        rel = p.relative_to(log).as_posix()
        h.update(f"{rel}\0{p.stat().st_size}\0".encode())
        feed_file(h, p)
    return h.hexdigest()


def config_sha256(config: Optional[Path]) -> str:
    """SHA-256 of the validated config (defaults filled in), as canonical JSON: what the run starts from."""
    from ..config import load_config

    data = load_config(config).model_dump(mode="json")
    return hashlib.sha256(json.dumps(data, sort_keys=True, default=str).encode()).hexdigest()


def fingerprint(log: Path, config: Optional[Path], prior: Optional[Path], gt: Optional[Path],
                sensors: Optional[str]) -> dict[str, Optional[str]]:
    """Everything a run is made from, hashed (see the module's rule)."""
    return {"log_sha256": log_sha256(log), "config_sha256": config_sha256(config),
            "prior_sha256": log_sha256(prior) if prior is not None else None,  # a file or a tiled folder
            "gt_sha256": file_sha256(gt) if gt is not None else None, "sensors": sensors}


def may_skip(entry: Optional[dict[str, Any]], fp: dict[str, Optional[str]], folder: Path) -> bool:
    """Whether the earlier run in ``folder`` (its ledger ``entry``) is the run these inputs would make."""
    if not entry or entry.get("status") not in ("ok", "skipped") or entry.get("fingerprint") != fp:
        return False
    summary, cfg = folder / "summary.json", folder / "config.yaml"
    if not summary.is_file() or not cfg.is_file():
        return False
    return file_sha256(cfg) == entry.get("config_yaml_sha256")


class Ledger:
    """``OUT/fleet.json``: one entry per log name (its inputs' fingerprint, outcome and figures)."""

    def __init__(self, path: Path, entries: Optional[dict[str, dict[str, Any]]] = None) -> None:
        self.path = Path(path)
        self.entries: dict[str, dict[str, Any]] = entries or {}

    @classmethod
    def load(cls, out: Path) -> "Ledger":
        """The ledger in ``out``; a missing or unreadable one is empty (every log then runs again)."""
        path = Path(out) / LEDGER_NAME
        try:
            data = json.loads(path.read_text())
        except (OSError, ValueError):
            return cls(path)
        if not isinstance(data, dict) or data.get("format") != FORMAT or data.get("version") != VERSION:
            return cls(path)
        logs = data.get("logs")
        return cls(path, logs if isinstance(logs, dict) else {})

    def save(self) -> None:
        from ..io.atomic import atomic_output

        with atomic_output(self.path, "w") as fh:
            json.dump({"format": FORMAT, "version": VERSION, "logs": self.entries}, fh, indent=1, default=str)
