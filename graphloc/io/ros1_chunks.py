"""A ROS 1 bag reader that skips a damaged chunk and reads on, saying what was lost.

rosbags' ``rosbag1.Reader`` stops at the first damaged chunk: its message generator raises and
is dead, so one overwritten block ends the whole log with the rest of the bag unread. A ROS 1
bag is a sequence of self-contained chunks, each followed by its own index records, and the end
of the file repeats every chunk's position, time range and per-connection message counts (the
chunk-info records). That redundancy is what this module uses:

- **Chunk data** is checked when a chunk is first loaded: it must decompress, and its records
  (MSGDATA and CONNECTION, nothing else lives in a chunk) must tile it exactly, each header
  parsing and each length landing inside the chunk. A chunk that fails is skipped whole: ROS 1
  has no checksums, so a record whose own header survived next to overwritten bytes may carry
  overwritten payload, and reading it would be silently wrong.
- **Index records** (the per-chunk IDXDATA after each chunk) are checked at open against the
  chunk-info copy at the end of the file: count per connection, every time inside the chunk's
  time range (each offset is checked when the chunk is read: it must start a message record of
  its connection, at the indexed time). A chunk whose index fails is re-indexed from its
  own records (as ``rosbag reindex`` would); only when that fails too is it lost.
- Every lost chunk becomes a :class:`DamagedChunk`: its byte position, its receive-time range
  (from the intact chunk-info records) and how many messages of the connections being read it
  held. An index entry that points at no record of an intact chunk is lost on its own
  (``index_mismatch``).

What it cannot see: an overwrite that falls entirely inside one large message's payload
(a PointCloud2 of hundreds of kB) leaves every length and header intact; without checksums no
reader can tell such a message from a good one.

Healthy bags read exactly as with rosbags: the same index-ordered merge over the wanted
connections, the same records, in the same order.
"""

from __future__ import annotations

import heapq
import struct
from dataclasses import dataclass, field
from typing import Any, Collection, Iterator, Optional

import numpy as np
from rosbags.rosbag1.reader import Chunk, IndexData, Reader, ReaderError, RecordType

__all__ = ["DamagedChunk", "TolerantRos1Reader"]

_U32 = struct.Struct("<L")


@dataclass(frozen=True)
class DamagedChunk:
    """A chunk whose messages could not be read: where it is, what time it covered, what it held."""

    pos: int  # byte offset of the chunk record in the bag
    start_ns: int  # receive time (bag clock) of its first message, from the chunk-info record
    end_ns: int  # receive time of its last message
    lost: dict[str, int] = field(default_factory=dict)  # topic -> messages lost (connections being read)
    error: str = ""

    @property
    def n_lost(self) -> int:
        return int(sum(self.lost.values()))

    @property
    def time_range_s(self) -> tuple[float, float]:
        return self.start_ns / 1e9, self.end_ns / 1e9

    def describe(self, bag: str) -> str:
        t0, t1 = self.time_range_s
        topics = ", ".join(f"{t} {n}" for t, n in sorted(self.lost.items()))
        if self.pos < 0:  # one index entry, not a chunk
            return f"{bag}: {self.error}, receive time {t0:.3f} s, {topics}"
        return (f"{bag}: chunk at byte {self.pos}, receive time {t0:.3f}..{t1:.3f} s, "
                f"{self.n_lost} messages lost ({topics}): {self.error}")


@dataclass(frozen=True)
class _Record:
    conn: int
    time_ns: int
    data_start: int
    data_len: int


def walk_chunk(raw: bytes) -> dict[int, _Record]:
    """Every MSGDATA record of a decompressed chunk by its offset; ReaderError unless the records tile it."""
    out: dict[int, _Record] = {}
    end = len(raw)
    pos = 0
    while pos < end:
        if pos + 4 > end:
            raise ReaderError(f"record at offset {pos}: header length past the chunk's end")
        hlen = _U32.unpack_from(raw, pos)[0]
        hstart, hend = pos + 4, pos + 4 + hlen
        if hend + 4 > end:
            raise ReaderError(f"record at offset {pos}: header of {hlen} bytes past the chunk's end")
        dlen = _U32.unpack_from(raw, hend)[0]
        dstart, dend = hend + 4, hend + 4 + dlen
        if dend > end:
            raise ReaderError(f"record at offset {pos}: data of {dlen} bytes past the chunk's end")
        fields: dict[bytes, bytes] = {}
        i = hstart
        while i < hend:
            if i + 4 > hend:
                raise ReaderError(f"record at offset {pos}: header field length cut off")
            flen = _U32.unpack_from(raw, i)[0]
            if i + 4 + flen > hend:
                raise ReaderError(f"record at offset {pos}: header field of {flen} bytes past the header")
            name, sep, value = raw[i + 4 : i + 4 + flen].partition(b"=")
            if not sep:
                raise ReaderError(f"record at offset {pos}: header field without '='")
            fields[name] = value
            i += 4 + flen
        op = fields.get(b"op")
        if op == bytes([RecordType.MSGDATA]):
            conn, tm = fields.get(b"conn"), fields.get(b"time")
            if conn is None or len(conn) != 4 or tm is None or len(tm) != 8:
                raise ReaderError(f"record at offset {pos}: message without a 4-byte conn or 8-byte time")
            sec, nsec = struct.unpack("<LL", tm)
            out[pos] = _Record(_U32.unpack(conn)[0], sec * 1_000_000_000 + nsec, dstart, dlen)
        elif op != bytes([RecordType.CONNECTION]):
            raise ReaderError(f"record at offset {pos}: op {op!r} is neither a message nor a connection")
        pos = dend
    return out


def _tag(entries: list[IndexData], cid: int) -> Iterator[tuple[IndexData, int]]:
    """Index entries with the connection they belong to (the merge alone forgets it)."""
    for e in entries:
        yield e, cid


class TolerantRos1Reader(Reader):
    """rosbags' ROS 1 reader with damaged chunks skipped and reported in ``damaged`` (see the module doc).

    ``damaged`` grows while ``messages`` runs: one :class:`DamagedChunk` per lost chunk (counts for
    the connections that pass asked for), plus one with position -1 per ``index_mismatch`` entry.
    ``reindexed`` lists chunk positions whose index was rebuilt from their records.
    """

    def __init__(self, path: Any) -> None:
        super().__init__(path)
        self.damaged: list[DamagedChunk] = []
        self.reindexed: list[int] = []
        self._open_errors: dict[int, str] = {}  # chunk pos -> why it was lost at open
        self._staged: dict[int, list[tuple[int, list[IndexData]]]] = {}
        self._index_failed: dict[int, str] = {}
        self._calls: dict[int, int] = {}
        self._infos: dict[int, Any] = {}

    def close(self) -> None:
        super().close()
        self._open_errors.clear()
        self._staged.clear()
        self._index_failed.clear()
        self._calls.clear()
        self._infos.clear()

    # -- open: chunk headers and index records, checked against the chunk-info copy -------------
    def read_chunk(self) -> Chunk:
        assert self.bio
        pos = self.bio.tell()
        try:
            return super().read_chunk()
        except Exception as exc:  # any parse failure of one chunk header loses that chunk, not the bag
            self._open_errors[pos] = f"chunk header unreadable: {type(exc).__name__}: {exc}"
            return Chunk(0, 0, lambda b: b)

    def read_index_data(self, pos: int, indexes: dict[int, list[IndexData]]) -> None:
        if not self._infos:
            self._infos = {ci.pos: ci for ci in self.chunk_infos}
        info = self._infos[pos]
        self._calls[pos] = self._calls.get(pos, 0) + 1
        last = self._calls[pos] == len(info.connection_counts)
        if pos not in self._open_errors and pos not in self._index_failed:
            try:
                self._staged.setdefault(pos, []).append(self._parse_index(pos, info))
            except Exception as exc:  # the file position after a bad record is unknown: stop reading this chunk's index
                self._index_failed[pos] = f"{type(exc).__name__}: {exc}"
        if not last:
            return
        staged = self._staged.pop(pos, [])
        if pos in self._open_errors:
            return
        if pos in self._index_failed:
            staged = self._reindex(pos, info)
            if staged is None:
                return
        for conn, entries in staged:
            indexes[conn].extend(entries)

    def _parse_index(self, pos: int, info: Any) -> tuple[int, list[IndexData]]:
        """One IDXDATA record, vectorised, checked against the chunk-info record for the same chunk."""
        from rosbags.rosbag1.reader import Header, read_bytes, read_uint32

        assert self.bio
        header = Header.read(self.bio, RecordType.IDXDATA)
        if header.get_uint32("ver") != 1:
            raise ReaderError("IDXDATA version is not 1")
        conn, count = header.get_uint32("conn"), header.get_uint32("count")
        size = read_uint32(self.bio)
        if size != 12 * count:
            raise ReaderError(f"index of {count} entries has {size} bytes")
        if any(c == conn for c, _e in self._staged.get(pos, [])):
            raise ReaderError(f"a second index record for connection {conn}")
        if info.connection_counts.get(conn) != count:
            raise ReaderError(f"index says {count} messages on connection {conn}, chunk info "
                              f"{info.connection_counts.get(conn)}")
        v = np.frombuffer(read_bytes(self.bio, size), dtype="<u4").reshape(-1, 3).astype(np.int64)
        times = v[:, 0] * 1_000_000_000 + v[:, 1]
        if count and (times.min() < info.start_time or times.max() >= info.end_time):
            raise ReaderError("index entries outside the chunk's time range")
        return conn, [IndexData(int(t), pos, int(o)) for t, o in zip(times.tolist(), v[:, 2].tolist())]

    def _reindex(self, pos: int, info: Any) -> Optional[list[tuple[int, list[IndexData]]]]:
        """The chunk's index rebuilt from its own records, or None (the chunk is lost) when they disagree."""
        try:
            records = walk_chunk(self._chunk_bytes(pos))
        except Exception as exc:  # both copies gone: the chunk is lost
            self._open_errors[pos] = f"index unreadable ({self._index_failed[pos]}) and records too ({exc})"
            return None
        by_conn: dict[int, list[IndexData]] = {}
        for off, rec in records.items():
            by_conn.setdefault(rec.conn, []).append(IndexData(rec.time_ns, pos, off))
        if {c: len(e) for c, e in by_conn.items()} != dict(info.connection_counts):
            self._open_errors[pos] = f"index unreadable ({self._index_failed[pos]}); records disagree with the chunk info"
            return None
        self.reindexed.append(pos)
        return list(by_conn.items())

    def _chunk_bytes(self, pos: int) -> bytes:
        from rosbags.rosbag1.reader import read_bytes

        assert self.bio
        ch = self.chunks[pos]
        self.bio.seek(ch.datapos)
        return ch.decompressor(read_bytes(self.bio, ch.datasize))

    # -- messages: rosbags' merge, chunk by chunk checked ---------------------------------------
    def _lost(self, pos: int, wanted: dict[int, Any], error: str) -> Optional[DamagedChunk]:
        info = self._infos.get(pos) or next(ci for ci in self.chunk_infos if ci.pos == pos)
        lost: dict[str, int] = {}
        for cid, n in info.connection_counts.items():
            if cid in wanted and n:
                lost[wanted[cid].topic] = lost.get(wanted[cid].topic, 0) + int(n)
        if not lost:
            return None
        return DamagedChunk(pos, int(info.start_time), int(info.end_time) - 1, lost, error)  # rosbags adds 1 ns

    def messages(
        self, connections: Collection[Any] = (), start: Optional[int] = None, stop: Optional[int] = None
    ) -> Iterator[tuple[Any, int, bytes]]:
        self._check_open()
        assert self.bio
        if not connections:
            connections = self.connections
        connmap = {x.id: x for x in self.connections}
        wanted = {c.id: c for c in connections}
        for pos, why in sorted(self._open_errors.items()):
            d = self._lost(pos, wanted, why)
            if d is not None:
                self.damaged.append(d)
        bad: set[int] = set(self._open_errors)
        cur_pos, raw, records = -1, b"", {}
        tagged = [_tag(self.indexes[c.id], c.id) for c in connections]
        for entry, cid in heapq.merge(*tagged, key=lambda x: x[0]):  # rosbags' order: by time, ties by connection
            if start is not None and entry.time < start:
                continue
            if stop is not None and entry.time >= stop:
                return
            if entry.chunk_pos in bad:
                continue
            if entry.chunk_pos != cur_pos:
                try:
                    raw = self._chunk_bytes(entry.chunk_pos)
                    records = walk_chunk(raw)
                except Exception as exc:  # a damaged chunk: counted with its time range, the next one is read
                    bad.add(entry.chunk_pos)
                    cur_pos, raw, records = -1, b"", {}
                    d = self._lost(entry.chunk_pos, wanted, f"{type(exc).__name__}: {exc}")
                    if d is not None:
                        self.damaged.append(d)
                    continue
                cur_pos = entry.chunk_pos
            rec = records.get(entry.offset)
            if rec is None or rec.time_ns != entry.time or rec.conn != cid:
                self._mismatch(entry, wanted[cid].topic)
                continue
            yield connmap[rec.conn], entry.time, raw[rec.data_start : rec.data_start + rec.data_len]

    def _mismatch(self, entry: IndexData, topic: str) -> None:
        """An index entry of an intact chunk that points at no message of its connection: that message is lost."""
        self.damaged.append(DamagedChunk(-1, int(entry.time), int(entry.time), {topic: 1},
                                         f"index_mismatch: entry at chunk {entry.chunk_pos} offset {entry.offset}"))
