"""Atomic file output: write beside the target, then rename, so a failure never leaves half a file.

One helper for every writer (trajectories, priors, GeoJSON): readers of a folder being written
either see the old file or the new one, never a truncated mix.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import IO, Iterator

__all__ = ["atomic_output"]


def _plain_mode(name: str) -> None:
    """mkstemp makes 0600 files; give the result the mode a plain open() would have."""
    mask = os.umask(0)
    os.umask(mask)
    os.chmod(name, 0o666 & ~mask)


@contextlib.contextmanager
def atomic_output(path: Path, mode: str = "w", fsync: bool = False) -> Iterator[IO]:
    """A file object for ``path``'s temporary sibling; renamed over ``path`` when the block ends cleanly."""
    folder = path.parent if str(path.parent) else Path(".")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=folder)
    done = False
    try:
        with os.fdopen(fd, mode, **({} if "b" in mode else {"encoding": "utf-8"})) as fh:
            yield fh
            if fsync:
                fh.flush()
                os.fsync(fh.fileno())
        _plain_mode(tmp)
        os.replace(tmp, path)
        done = True
    finally:
        if not done and os.path.exists(tmp):
            os.unlink(tmp)
