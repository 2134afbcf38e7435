"""Write-ahead journal of every sequenced frame: the daemon acknowledges a message only once it is here.

Why a journal and not a snapshot of the estimator: the smoother (iSAM2's Bayes tree), KISS-ICP's
voxel map and the frontends' buffers have no serialisation in their libraries, but the estimator
is deterministic given its input, so the input *is* the state. After ``kill -9`` the daemon
replays the journal through a fresh estimator and tells each client the last sequence number it
holds; the client resends the rest. A record is written and flushed to the OS before the ack
(survives a killed process); ``fsync`` (every record, per batch or never) decides whether it also
survives a power cut. A torn last record (crash mid-write) fails its CRC and is cut off.

Record: uint32 payload length, uint64 seq, uint8 status, uint32 CRC32 of the payload, payload.
Message records (a client's sequenced frame, seqs strictly increasing): status 0 accepted (payload:
the frame), 1 rejected (payload: the reason, UTF-8). Control records carry no seq of their own and
leave ``last_seq`` alone; their seq field names the message they belong to:

* 2 relocalized: payload JSON ``{"pose": 16 numbers, "sigmas": 6 or null}``, accepted by
  ``POST /relocalize`` after message ``seq`` had gone to the estimator; a replay hands it to the
  estimator at the same place, so the relocalized pose survives a restart.
* 3 quarantined: payload the reason, UTF-8; message ``seq`` (journaled and acknowledged) made the
  estimator raise or no longer passes validation, and replays skip it instead of failing on it
  after every restart.

``replay()`` yields message records only (what a client's seqs are checked against);
``replay_all()`` yields every record in file order.
"""

from __future__ import annotations

import fcntl
import os
import struct
import zlib
from pathlib import Path
from typing import Iterator, Optional

__all__ = ["Journal", "ACCEPTED", "REJECTED", "RELOCALIZED", "QUARANTINED", "StateLocked", "StateLock"]

_REC = struct.Struct("<IQBI")
ACCEPTED, REJECTED = 0, 1
RELOCALIZED, QUARANTINED = 2, 3
_MESSAGE = (ACCEPTED, REJECTED)
_CONTROL = (RELOCALIZED, QUARANTINED)


class StateLocked(ValueError):
    """Another daemon holds the state folder; ``pid`` is the one its lock file names (None if unreadable)."""

    def __init__(self, folder: Path, pid: Optional[int]) -> None:
        who = f"pid {pid}" if pid is not None else "a process whose pid the lock file does not name"
        super().__init__(f"state folder {folder} is in use by another graphloc daemon ({who}, lock "
                         f"{folder / StateLock.NAME}); stop it or give this one another --state")
        self.folder = folder
        self.pid = pid


class StateLock:
    """An exclusive ``flock`` on ``<state>/daemon.lock``, held for the daemon's life, the holder's pid inside.

    Two daemons on one folder would both append to one journal.bin (each with its own idea of the
    last seq: after a restart, seqs 1..n twice). The kernel drops the lock with the process, kill -9
    included, so a stale file never blocks a restart; the pid is for the error message only.
    """

    NAME = "daemon.lock"

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.path = self.folder / self.NAME
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)  # not inherited by the estimator process
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            try:
                text = os.read(fd, 64).decode(errors="replace").strip()
            finally:
                os.close(fd)
            raise StateLocked(self.folder, int(text) if text.isdigit() else None) from None
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        os.fsync(fd)
        self._fd: Optional[int] = fd

    def release(self) -> None:
        if self._fd is not None:
            fd, self._fd = self._fd, None
            try:
                os.ftruncate(fd, 0)
            finally:
                os.close(fd)  # closing the descriptor drops the flock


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

    def control_records(self) -> Iterator[tuple[int, int, bytes]]:
        """(seq, status, payload) of the control records only, reading just the headers of the rest (a journal
        of LiDAR sweeps is gigabytes; recovery should not read it twice to learn which seqs are quarantined)."""
        self.flush()
        if not self.path.exists():
            return
        with open(self.path, "rb") as f:
            while True:
                head = f.read(_REC.size)
                if len(head) < _REC.size:
                    return
                n, seq, status, crc = _REC.unpack(head)
                if status not in _CONTROL:
                    f.seek(n, os.SEEK_CUR)
                    continue
                payload = f.read(n)
                if len(payload) < n or zlib.crc32(payload) != crc:
                    return
                yield seq, status, payload

    def replay(self) -> Iterator[tuple[int, int, bytes]]:
        """(seq, status, payload) of every message record (accepted, rejected) in order."""
        for rec in self.replay_all():
            if rec[1] in _MESSAGE:
                yield rec

    def replay_all(self) -> Iterator[tuple[int, int, bytes]]:
        """(seq, status, payload) of every record, control records included, in file order."""
        self.flush()
        yield from self._iter()

    def append(self, seq: int, status: int, payload: bytes) -> None:
        """A message record: ``seq`` is the next of the client's sequence."""
        if status not in _MESSAGE:
            raise ValueError(f"status {status} is not a message record's (append_control)")
        if seq <= self.last_seq:
            raise ValueError(f"seq {seq} not after the journal's last ({self.last_seq})")
        self._write(seq, status, payload)
        self.last_seq = seq

    def append_control(self, status: int, seq: int, payload: bytes) -> None:
        """A control record (relocalized, quarantined) about message ``seq``; ``last_seq`` stays."""
        if status not in _CONTROL:
            raise ValueError(f"status {status} is not a control record's")
        if seq > self.last_seq:
            raise ValueError(f"control record names seq {seq}, past the journal's last ({self.last_seq})")
        self._write(seq, status, payload)

    def _write(self, seq: int, status: int, payload: bytes) -> None:
        self._f.write(_REC.pack(len(payload), seq, status, zlib.crc32(payload)) + payload)
        self._f.flush()  # in the OS: a killed process loses nothing
        if self.fsync == "every":
            os.fsync(self._f.fileno())
        self._dirty = True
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

    @property
    def closed(self) -> bool:
        return self._f.closed

    def size_bytes(self) -> int:
        return self.path.stat().st_size if self.path.exists() else 0

    def close(self) -> None:
        if not self._f.closed:
            self.flush()
            self._f.close()
