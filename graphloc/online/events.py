"""The daemon's own log: what happened (started, a frame refused, a sensor went silent, stopped), as text
for a person or as one JSON object a line (``graphloc serve --log-format json``) for a log collector.

Why a log at all when ``/metrics`` counts everything: counts say how many, a log says which message and when.
Every event about a message carries its sequence number (``seq``), the key the journal and the acks use.
Repeated events of one kind are thinned (the first ``burst`` of each, then every power of ten) so a client
that sends garbage cannot flood the log; each line carries the running count (``n``).

The web server's own records (uvicorn's) go through :class:`JsonFormatter` in JSON mode, so the stream
stays one object a line.
"""

from __future__ import annotations

import json
import logging
import sys
import time
from collections import Counter
from typing import IO, Any, Literal, Optional

__all__ = ["EventLog", "JsonFormatter", "uvicorn_log_config", "LogFormat"]

LogFormat = Literal["text", "json"]


def _iso(t: float) -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(t)) + f".{int((t % 1) * 1e3):03d}Z"


class EventLog:
    """Events to ``stream`` (stderr), text or JSON lines."""

    def __init__(self, fmt: LogFormat = "text", stream: Optional[IO[str]] = None, burst: int = 5) -> None:
        if fmt not in ("text", "json"):
            raise ValueError(f"log format must be text or json, got {fmt!r}")
        self.fmt = fmt
        self.stream = stream
        self.burst = burst
        self.counts: Counter = Counter()

    def _shown(self, key: str) -> bool:
        n = self.counts[key]
        return n <= self.burst or _power_of_ten(n)

    def emit(self, event: str, level: str = "info", key: Optional[str] = None, **fields: Any) -> bool:
        """Write one event; ``key`` (default: the event name) is what repeats are thinned by. True if written."""
        k = key or event
        self.counts[k] += 1
        if not self._shown(k):
            return False
        rec = {"ts": _iso(time.time()), "level": level, "event": event, **fields}
        if self.counts[k] > 1:
            rec["n"] = self.counts[k]
        out = self.stream or sys.stderr
        if self.fmt == "json":
            line = json.dumps(rec, separators=(",", ":"), default=str)
        else:
            rest = " ".join(f"{a}={v}" for a, v in rec.items() if a not in ("ts", "level", "event"))
            line = f"{rec['ts']} {level.upper():7s} {event}" + (f" {rest}" if rest else "")
        try:
            out.write(line + "\n")
            out.flush()
        except (OSError, ValueError):  # a closed stderr (daemonised, pipe gone) never stops the daemon
            return False
        return True


def _power_of_ten(n: int) -> bool:
    while n >= 10 and n % 10 == 0:
        n //= 10
    return n == 1


class JsonFormatter(logging.Formatter):
    """A logging record as one JSON object: ts, level, event ("log"), logger, message."""

    def format(self, record: logging.LogRecord) -> str:
        rec = {"ts": _iso(record.created), "level": record.levelname.lower(), "event": "log", "logger": record.name,
               "message": record.getMessage()}
        if record.exc_info:
            rec["exception"] = self.formatException(record.exc_info)
        return json.dumps(rec, separators=(",", ":"), default=str)


def uvicorn_log_config(fmt: LogFormat) -> Optional[dict[str, Any]]:
    """uvicorn's ``log_config`` for JSON lines (None: uvicorn's own text format)."""
    if fmt != "json":
        return None
    handler = {"class": "logging.StreamHandler", "formatter": "json", "stream": "ext://sys.stderr"}
    return {"version": 1, "disable_existing_loggers": False,
            "formatters": {"json": {"()": "graphloc.online.events.JsonFormatter"}},
            "handlers": {"default": handler},
            "loggers": {name: {"handlers": ["default"], "level": "INFO", "propagate": False}
                        for name in ("uvicorn", "uvicorn.error", "uvicorn.access")}}
