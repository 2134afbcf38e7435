"""Python client of the daemon: sequenced sends, acknowledgements, resend after a reconnect, poses back.

The client owns the sequence numbers (1, 2, 3, ... per daemon journal). Every frame stays in
``unacked`` until the daemon acknowledges it; if the connection drops (daemon killed and
restarted), the client reconnects, reads ``last_seq`` from the welcome and resends every frame
after it. Frames at or below ``last_seq`` are in the daemon's journal, acknowledged or not, so
nothing acknowledged is ever lost and nothing is applied twice.
"""

from __future__ import annotations

import asyncio
import json
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Callable, Optional

from ..types import Stamped
from .protocol import encode
from .state import PoseOut, PoseStore

__all__ = ["DaemonClient", "ClientStats"]


@dataclass
class ClientStats:
    sent: int = 0
    acked: int = 0
    rejected: dict[str, int] = field(default_factory=dict)
    duplicates: int = 0
    resent: int = 0
    reconnects: int = 0
    send_time: dict[int, tuple[float, str]] = field(default_factory=dict)
    round_trip: dict[str, list[float]] = field(default_factory=dict)


class DaemonClient:
    """``async with DaemonClient(url) as c: await c.send(msg)``; poses land in ``c.poses``."""

    def __init__(self, url: str = "ws://127.0.0.1:8765/ws", token: Optional[str] = None, window: int = 256,
                 reconnect_timeout_s: float = 60.0, on_pose: Optional[Callable[[PoseOut], None]] = None,
                 max_size: int = 64 * 1024 * 1024, compress: bool = False) -> None:
        self.url = url
        # permessage-deflate costs ~45 ms of client CPU per VLP-16 sweep (725 kB of float64, to 38 %) and the
        # daemon ~2 ms to inflate it, and it would deflate every pose reply: worth it only on a slow link
        self.compress = bool(compress)
        self.token = token
        self.window = int(window)
        self.reconnect_timeout_s = float(reconnect_timeout_s)
        self.on_pose = on_pose
        self.max_size = max_size
        self.unacked: "OrderedDict[int, tuple[bytes, str]]" = OrderedDict()
        self.acked_seqs: set[int] = set()
        self.poses = PoseStore()
        self.stats = ClientStats()
        self.next_seq = 1
        self.last_seq_at_connect = 0
        self._ws = None
        self._reader: Optional[asyncio.Task] = None
        self._space = asyncio.Event()
        self._space.set()
        self._welcome = asyncio.Event()
        self._flushed = asyncio.Event()
        self._lock = asyncio.Lock()
        self._closed = False

    async def __aenter__(self) -> "DaemonClient":
        await self.connect()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    # -- connection --------------------------------------------------------------------------

    async def connect(self) -> int:
        """Connect (retrying until ``reconnect_timeout_s``); returns the daemon's last journaled seq."""
        import websockets

        deadline = time.monotonic() + self.reconnect_timeout_s
        headers = {"Authorization": f"Bearer {self.token}"} if self.token else None
        delay = 0.05
        while True:
            try:
                self._ws = await websockets.connect(self.url, max_size=self.max_size, additional_headers=headers,
                                                    open_timeout=5, compression="deflate" if self.compress else None)
                break
            except (OSError, asyncio.TimeoutError, websockets.exceptions.InvalidHandshake, websockets.exceptions.InvalidURI) as exc:
                if isinstance(exc, websockets.exceptions.InvalidURI) or time.monotonic() > deadline:
                    raise ConnectionError(f"cannot reach the daemon at {self.url}: {exc}") from None
                await asyncio.sleep(delay)
                delay = min(0.5, delay * 2)
        self._welcome.clear()
        self._reader = asyncio.create_task(self._read())
        await asyncio.wait_for(self._welcome.wait(), timeout=max(5.0, self.reconnect_timeout_s))
        last = self.last_seq_at_connect
        if self.next_seq <= last:
            self.next_seq = last + 1
        # everything the journal holds is safe; the rest goes again, in order
        for s in [s for s in self.unacked if s <= last]:
            self._ack(s)
        for s, (frame, _kind) in list(self.unacked.items()):
            await self._ws.send(frame)
            self.stats.resent += 1
        return last

    async def _reconnect(self) -> None:
        async with self._lock:
            if self._ws is not None and self._ws.state.name == "OPEN":
                return
            self.stats.reconnects += 1
            await self.connect()

    async def close(self) -> None:
        self._closed = True
        if self._reader is not None:
            self._reader.cancel()
        if self._ws is not None:
            await self._ws.close()

    # -- replies -----------------------------------------------------------------------------

    def _ack(self, seq: int) -> None:
        if self.unacked.pop(seq, None) is not None:
            self.stats.acked += 1
            self.acked_seqs.add(seq)
        if len(self.unacked) < self.window:
            self._space.set()

    async def _read(self) -> None:
        import websockets

        ws = self._ws
        try:
            async for text in ws:
                if isinstance(text, bytes):
                    continue
                d = json.loads(text)
                typ = d.get("type")
                if typ == "ack":
                    seq = d.get("seq")
                    st = d.get("status")
                    if st == "rejected":
                        r = d.get("reason", "?")
                        self.stats.rejected[r] = self.stats.rejected.get(r, 0) + 1
                        if r == "seq_gap":
                            continue  # resent in order after the next welcome
                    elif st == "duplicate":
                        self.stats.duplicates += 1
                    if seq is not None:
                        self._ack(int(seq))
                elif typ == "pose":
                    p = PoseOut.from_json(d)
                    self.poses.append(p)
                    sent = self.stats.send_time.pop(p.seq, None) if p.seq is not None else None
                    if sent is not None:
                        self.stats.round_trip.setdefault(sent[1], []).append(time.perf_counter() - sent[0])
                    if self.on_pose is not None:
                        self.on_pose(p)
                elif typ == "welcome":
                    self.last_seq_at_connect = int(d.get("last_seq", 0))
                    self._welcome.set()
                elif typ == "flushed":
                    self._flushed.set()
        except (websockets.exceptions.ConnectionClosed, OSError):
            pass

    # -- sending -----------------------------------------------------------------------------

    async def send(self, msg: Stamped) -> int:
        """Send one message (waits while ``window`` frames are unacknowledged); returns its seq."""
        while len(self.unacked) >= self.window:
            self._space.clear()
            try:
                await asyncio.wait_for(self._space.wait(), timeout=1.0)
            except asyncio.TimeoutError:
                if self._ws is None or self._ws.state.name != "OPEN":
                    await self._reconnect()
        seq = self.next_seq
        self.next_seq += 1
        frame = encode(msg, seq)
        self.unacked[seq] = (frame, msg.kind)
        self.stats.sent += 1
        self.stats.send_time[seq] = (time.perf_counter(), msg.kind)
        if len(self.stats.send_time) > 100_000:
            for k in list(self.stats.send_time)[:50_000]:
                del self.stats.send_time[k]
        await self._send_frame(frame)
        return seq

    async def _send_frame(self, frame: bytes) -> None:
        import websockets

        try:
            await self._ws.send(frame)
        except (websockets.exceptions.ConnectionClosed, OSError):
            await self._reconnect()  # connect() resends everything unacknowledged, this frame included

    async def drain(self, timeout_s: float = 120.0) -> bool:
        """Wait until every frame is acknowledged and the estimator has processed them all."""
        import websockets

        deadline = time.monotonic() + timeout_s
        while self.unacked and time.monotonic() < deadline:
            await asyncio.sleep(0.02)
            if self._ws.state.name != "OPEN":
                await self._reconnect()
        self._flushed.clear()
        try:
            await self._ws.send(json.dumps({"type": "flush"}))
            await asyncio.wait_for(self._flushed.wait(), timeout=max(0.1, deadline - time.monotonic()))
        except (asyncio.TimeoutError, websockets.exceptions.ConnectionClosed):
            return False
        return not self.unacked
