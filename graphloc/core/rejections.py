"""Errors and rejection counts shared by every reader, frontend and driver.

A bad file must say which file, which record and which field; a bad record must be counted
with its reason and never silently dropped (docs/architecture.md, Conventions).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Union

__all__ = ["LogReadError", "Rejections"]


class LogReadError(ValueError):
    """A file cannot be read at all (missing, truncated header, wrong format, no wanted topic)."""

    def __init__(self, path: Union[str, Path], message: str, record: Optional[str] = None, field: Optional[str] = None):
        self.path = str(path)
        self.record = record
        self.field = field
        where = self.path
        if record is not None:
            where += f", record {record}"
        if field is not None:
            where += f", field {field}"
        super().__init__(f"{where}: {message}")


@dataclass
class Rejections:
    """Counted rejections by reason, with the first few examples of each for the report."""

    counts: Counter = field(default_factory=Counter)
    examples: dict[str, list[str]] = field(default_factory=dict)
    max_examples: int = 5

    def add(self, reason: str, where: str = "", n: int = 1) -> None:
        """Count ``n`` rejections for ``reason`` (n = 0 counts nothing: callers that gate arrays pass sums)."""
        if n <= 0:
            return
        self.counts[reason] += n
        ex = self.examples.setdefault(reason, [])
        if where and len(ex) < self.max_examples:
            ex.append(where)

    def withdraw(self, reason: str, n: int = 1) -> None:
        """Take back ``n`` counted rejections of ``reason``: the measurement was used after all (a fix the
        online gate refused, then re-admitted against the smoothed estimate). Never below zero."""
        left = self.counts.get(reason, 0) - n
        if left > 0:
            self.counts[reason] = left
        else:
            self.counts.pop(reason, None)
            self.examples.pop(reason, None)

    def total(self) -> int:
        return int(sum(self.counts.values()))

    def __getitem__(self, reason: str) -> int:
        return int(self.counts.get(reason, 0))

    def merge(self, other: "Rejections") -> None:
        for reason, n in other.counts.items():
            self.counts[reason] += n
            ex = self.examples.setdefault(reason, [])
            ex.extend(other.examples.get(reason, [])[: max(0, self.max_examples - len(ex))])

    def to_dict(self) -> dict[str, dict]:
        return {r: {"count": int(n), "examples": self.examples.get(r, [])} for r, n in sorted(self.counts.items())}
