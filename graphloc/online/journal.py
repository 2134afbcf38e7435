"""Write-ahead journal of every sequenced frame: the daemon acknowledges a message only once it is here.

Why a journal and not a snapshot of the estimator: the smoother (iSAM2's Bayes tree), KISS-ICP's
voxel map and the frontends' buffers have no serialisation in their libraries, but the estimator
is deterministic given its input, so the input *is* the state. After ``kill -9`` the daemon
replays the journal through a fresh estimator and tells each client the last sequence number it
holds; the client resends the rest. A record is written and flushed to the OS before the ack
(survives a killed process); ``fsync`` (every record, per batch or never) decides whether it also
survives a power cut. A torn last record (crash mid-write) fails its CRC and is cut off.

Record: uint32 payload length, uint64 seq, uint8 status (0 accepted, 1 rejected), uint32 CRC32
of the payload, payload (the frame for accepted messages; the reason, UTF-8, for rejected).
"""

from __future__ import annotations

import os
import struct
import zlib
from pathlib import Path
from typing import Iterator, Optional

__all__ = ["Journal", "ACCEPTED", "REJECTED"]

_REC = struct.Struct("<IQBI")
ACCEPTED, REJECTED = 0, 1


class Journal:
    def __init__(self, folder: str | Path, fsync: str = "batch") -> None:
        if fsync not in ("none", "batch", "every"):
            raise ValueError(f"fsync must be none, batch or every, not {fsync!r}")
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.path = self.folder / "journal.bin"
        self.fsync = fsync
        self.last_seq = 0
        self.records = 0
        self.truncated_bytes = 0
        self._scan()
        self._f = open(self.path, "ab")
        self._dirty = False

    def _scan(self) -> None:
        """Find the last good record; cut a torn tail so appends continue a valid file."""
        if not self.path.exists():
            return
        good = 0
        size = self.path.stat().st_size
        for _seq, _st, _p, end in self._iter(with_end=True):
            good = end
        if good < size:
            self.truncated_bytes = size - good
            with open(self.path, "r+b") as f:
                f.truncate(good)

    def _iter(self, with_end: bool = False) -> Iterator:
        if not self.path.exists():
            return
        with open(self.path, "rb") as f:
            pos = 0
            while True:
                head = f.read(_REC.size)
                if len(head) < _REC.size:
                    return
                n, seq, status, crc = _REC.unpack(head)
                payload = f.read(n)
                if len(payload) < n or zlib.crc32(payload) != crc:
                    return
                pos += _REC.size + n
                if with_end:
                    self.last_seq = max(self.last_seq, seq)
                    self.records += 1
                    yield seq, status, payload, pos
                else:
                    yield seq, status, payload

    def replay(self) -> Iterator[tuple[int, int, bytes]]:
        """(seq, status, payload) of every record in order."""
        self.flush()
        yield from self._iter()

    def append(self, seq: int, status: int, payload: bytes) -> None:
        if seq <= self.last_seq:
            raise ValueError(f"seq {seq} not after the journal's last ({self.last_seq})")
        self._f.write(_REC.pack(len(payload), seq, status, zlib.crc32(payload)) + payload)
        self._f.flush()  # in the OS: a killed process loses nothing
        if self.fsync == "every":
            os.fsync(self._f.fileno())
        self._dirty = True
        self.last_seq = seq
        self.records += 1

    def flush(self) -> None:
        """Batch durability point, in the calling thread (replay, close); the server uses ``take_sync``."""
        fd = self.take_sync()
        if fd is not None:
            os.fsync(fd)

    def take_sync(self) -> Optional[int]:
        """Flush to the OS and hand back the descriptor to fsync, or None when nothing new needs it.

        The server fsyncs in a worker thread: fsync takes 0.7 ms here typically and far longer when
        the disk is busy (other writers, the filesystem's own commits), and on the event loop every
        message arriving meanwhile would wait for it. Appends may go on while it runs: what they add
        is marked dirty again and synced next time."""
        if self._f.closed:
            return None
        self._f.flush()
        if not (self._dirty and self.fsync == "batch"):
            return None
        self._dirty = False
        return self._f.fileno()

    def size_bytes(self) -> int:
        return self.path.stat().st_size if self.path.exists() else 0

    def close(self) -> None:
        if not self._f.closed:
            self.flush()
            self._f.close()
