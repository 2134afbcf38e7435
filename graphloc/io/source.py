"""The one interface every log reader offers: a time-ordered stream of Stamped messages.

Readers are small classes registered by format name (as KISS-ICP's datasets/ are), so the
pipeline and the CLI look a reader up by name or by file, never by importing it directly.
"""

from __future__ import annotations

import abc
import sys
from collections import Counter
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Iterator, Optional, Type

from ..core.ordering import StampOrder
from ..core.rejections import LogReadError, Rejections
from ..types import Stamped

if TYPE_CHECKING:  # pragma: no cover
    from .tf_tree import TfTree

__all__ = ["LogSource", "register_source", "open_source", "available_sources", "TimeOrderGuard"]

_REGISTRY: dict[str, Type["LogSource"]] = {}


class LogSource(abc.ABC):
    """A log on disk read as time-ordered messages.

    ``rejections`` counts every record that was skipped and why; ``counts`` counts what was
    yielded by message kind. Both are filled while iterating.
    """

    name: str = "abstract"
    clock: str = "log"  # which clock the timestamps are on, said by every source
    #: rejected records named per reason (a report needs a few; ``graphloc info`` sets None: every one)
    examples_per_reason: Optional[int] = 5

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if not self.path.exists():
            raise LogReadError(self.path, "no such file or directory")
        self.rejections = self._new_rejections()
        self.counts: Counter = Counter()

    def _new_rejections(self) -> Rejections:
        """A fresh counter for a (re)read, naming ``examples_per_reason`` records a reason."""
        n = self.examples_per_reason
        return Rejections(max_examples=sys.maxsize if n is None else n)

    def name_every_rejection(self) -> None:
        """Name every rejected record from now on (readers that reset per read keep doing so)."""
        self.examples_per_reason = None
        self.rejections = self._new_rejections()

    @classmethod
    def can_open(cls, path: Path) -> bool:
        """Whether this reader recognises ``path`` (by suffix or layout)."""
        return False

    @abc.abstractmethod
    def _messages(self) -> Iterator[Stamped]:
        """Messages in file order; ``__iter__`` adds counting."""

    def static_transforms(self) -> Optional["TfTree"]:
        """The log's own sensor mounts (``/tf_static``), or None when the format carries none."""
        return None

    def __iter__(self) -> Iterator[Stamped]:
        for msg in self._messages():
            self.counts[msg.kind] += 1
            yield msg

    def read_all(self) -> list[Stamped]:
        return list(self)


def register_source(name: str) -> Callable[[Type[LogSource]], Type[LogSource]]:
    def deco(cls: Type[LogSource]) -> Type[LogSource]:
        cls.name = name
        _REGISTRY[name] = cls
        return cls

    return deco


def _load_builtin_readers() -> None:
    # Imported lazily so `import graphloc` stays light; each module registers itself.
    import importlib

    for mod in ("carmen", "nmea", "rosbag", "kitti_raw", "gtsam_kitti", "victoria_park", "raw_gnss_android",
                "raw_gnss_ubx", "raw_gnss_rinex"):
        try:
            importlib.import_module(f"graphloc.io.{mod}")
        except ModuleNotFoundError as exc:  # a reader module not present yet is not fatal
            if exc.name != f"graphloc.io.{mod}":
                raise


def available_sources() -> list[str]:
    _load_builtin_readers()
    return sorted(_REGISTRY)


def open_source(path: str | Path, fmt: Optional[str] = None, **options) -> LogSource:
    """Open a log by explicit format name, or the first reader that recognises it."""
    _load_builtin_readers()
    p = Path(path)
    if not p.exists():
        raise LogReadError(p, "no such file or directory")
    if fmt is not None:
        if fmt not in _REGISTRY:
            raise LogReadError(p, f"unknown log format {fmt!r}; known: {', '.join(sorted(_REGISTRY))}")
        return _REGISTRY[fmt](p, **options)
    for cls in _REGISTRY.values():
        if cls.can_open(p):
            return cls(p, **options)
    raise LogReadError(p, f"unrecognised log format; known: {', '.join(sorted(_REGISTRY))}")


class TimeOrderGuard:
    """Keeps a stream time-ordered: buffers a short window to reorder, rejects what is later still late.

    Real logs interleave topics with small jitter (reorder within ``window_s``); some go
    backwards for real (Intel's 631 backwards scan stamps, gpsd's "crazy times"): those are
    rejected and counted as ``time_backwards`` unless the reader has decided otherwise.
    Exact duplicate stamps of the same kind are rejected as ``duplicate_stamp``.
    """

    def __init__(self, rejections: Rejections, window_s: float = 0.0) -> None:
        self.rejections = rejections
        self.window_s = float(window_s)
        self._order = StampOrder()  # per message kind
        self._buffer: list[Stamped] = []

    def _emit_ready(self, horizon: float) -> Iterator[Stamped]:
        self._buffer.sort(key=lambda m: m.t)
        while self._buffer and self._buffer[0].t <= horizon:
            yield from self._check(self._buffer.pop(0))

    def _check(self, msg: Stamped) -> Iterator[Stamped]:
        why = self._order.check(msg.t, msg.kind)
        if why is not None:
            self.rejections.add(why, msg.origin)
            return
        yield msg

    def feed(self, msg: Stamped) -> Iterator[Stamped]:
        if self.window_s <= 0:
            yield from self._check(msg)
            return
        self._buffer.append(msg)
        newest = max(m.t for m in self._buffer)
        yield from self._emit_ready(newest - self.window_s)

    def flush(self) -> Iterator[Stamped]:
        yield from self._emit_ready(float("inf"))
