"""Reader of Kuemmerle et al. (2009) ``.relations`` files: the ground truth of the Freiburg benchmarks.

One relation per line, ``t1 t2 dx dy dz droll dpitch dyaw``: the motion from the pose at ``t1`` to
the pose at ``t2``, in the frame of the pose at ``t1`` (metres, radians). The stamps are those of the
log the relations belong to (CARMEN ``ipc_timestamp`` for ACES, Intel, ...).

The reader lives in ``io`` and the metric that uses it (``graphloc.eval.metrics.relation_error``) in
``eval``, so the metric takes a :class:`Relations` and never opens a file.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core.rejections import LogReadError

__all__ = ["RELATION_FIELDS", "Relations", "read_relations"]

RELATION_FIELDS: tuple[str, ...] = ("t1", "t2", "dx", "dy", "dz", "droll", "dpitch", "dyaw")


@dataclass(frozen=True)
class Relations:
    """Kuemmerle et al. (2009) benchmark relations: ``delta[i]`` is the motion from ``t1[i]`` to ``t2[i]``.

    ``delta`` columns are ``dx dy dz droll dpitch dyaw`` (metres, radians), in the frame of the pose
    at ``t1``; ``t1``/``t2`` are scan ``ipc_timestamp`` values of the log they belong to.
    """

    t1: np.ndarray
    t2: np.ndarray
    delta: np.ndarray

    def __len__(self) -> int:
        return len(self.t1)

    @classmethod
    def from_rows(cls, rows: np.ndarray) -> Relations:
        """From an Nx8 array laid out as the file is (``t1 t2 dx dy dz droll dpitch dyaw``)."""
        arr = np.asarray(rows, dtype=np.float64).reshape(-1, len(RELATION_FIELDS))
        return cls(t1=arr[:, 0].copy(), t2=arr[:, 1].copy(), delta=arr[:, 2:].copy())

    def rows(self) -> np.ndarray:
        """The Nx8 array in file layout (the inverse of :meth:`from_rows`)."""
        return np.column_stack([self.t1, self.t2, self.delta]).reshape(-1, len(RELATION_FIELDS))


def _parse_line(path: Path, lineno: int, tok: list[str]) -> list[float]:
    """One row of floats; a bad field is a ``LogReadError`` naming its line and field."""
    if len(tok) != len(RELATION_FIELDS):
        raise LogReadError(path, f"expected {len(RELATION_FIELDS)} fields, got {len(tok)}", record=f"line {lineno}")
    row = []
    for name, v in zip(RELATION_FIELDS, tok):
        try:
            x = float(v)
        except ValueError:
            raise LogReadError(path, f"not a number: {v!r}", record=f"line {lineno}", field=name) from None
        if not math.isfinite(x):
            raise LogReadError(path, f"not finite: {v!r}", record=f"line {lineno}", field=name)
        row.append(x)
    return row


def read_relations(path: str | Path) -> Relations:
    """Read a ``.relations`` file (``t1 t2 dx dy dz droll dpitch dyaw`` per line; ``#`` comments).

    A bad line is a ``LogReadError`` naming the line and field, and so is a file with no relation
    at all: a ground-truth file with a broken or missing row is not something to evaluate against
    with that row silently dropped.
    """
    p = Path(path)
    if not p.exists():
        raise LogReadError(p, "no such file or directory")
    rows: list[list[float]] = []
    with open(p, "r", encoding="ascii", errors="replace") as fh:
        for lineno, line in enumerate(fh, start=1):
            tok = line.split()
            if tok and not tok[0].startswith("#"):
                rows.append(_parse_line(p, lineno, tok))
    if not rows:
        raise LogReadError(p, "no relations in file")
    return Relations.from_rows(np.asarray(rows, dtype=np.float64))
