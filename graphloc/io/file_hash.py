"""SHA-256 of files read in fixed chunks: flat memory for a file of any size (a log, an OSM extract, a bag)."""

from __future__ import annotations

import hashlib
from pathlib import Path

__all__ = ["CHUNK", "feed_file", "file_sha256"]

CHUNK = 1 << 20  # bytes per update


def feed_file(h: "hashlib._Hash", path: Path | str) -> None:
    """Add one file's bytes to a running hash (several files into one digest)."""
    with open(path, "rb") as fh:
        while block := fh.read(CHUNK):
            h.update(block)


def file_sha256(path: Path | str) -> str:
    """SHA-256 of one file's bytes, hex."""
    h = hashlib.sha256()
    feed_file(h, path)
    return h.hexdigest()
