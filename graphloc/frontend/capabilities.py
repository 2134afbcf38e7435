"""Wiring frontends by what they offer, never by name: the one place hints go from offer to consumer.

Each consumer of a hint gets the offers of the *other* frontends, lowest ``hint_rank`` first: the
LiDAR's registration (rank 0) before the wheels (10) before the IMU (20). Where several offer one,
the consumer gets a chain that asks the next when one cannot tell (returns None), as a LiDAR
pose history that does not yet reach a fix's time falls back to the wheel odometry.
"""

from __future__ import annotations

from dataclasses import fields
from typing import Callable, Iterable, Optional

from .base import HINT_NAMES, Frontend, Hints

__all__ = ["wire", "offered_hints"]


def _chain(fns: list[Callable]) -> Optional[Callable]:
    """One callable that returns the first offer's answer that is not None."""
    if not fns:
        return None
    if len(fns) == 1:
        return fns[0]

    def first(*args):
        for fn in fns:
            out = fn(*args)
            if out is not None:
                return out
        return None

    return first


def offered_hints(frontends: Iterable[Frontend], exclude: Optional[Frontend] = None) -> Hints:
    """Every hint the frontends offer (but ``exclude``), each a chain over the offers by rank."""
    offers: dict[str, list[tuple[int, int, Callable]]] = {name: [] for name in HINT_NAMES}
    for order, fe in enumerate(frontends):
        if fe is exclude:
            continue
        got = fe.offers()
        for f in fields(Hints):
            fn = getattr(got, f.name)
            if fn is not None:
                offers[f.name].append((fe.hint_rank, order, fn))
    return Hints(**{name: _chain([fn for _, _, fn in sorted(v, key=lambda x: x[:2])]) for name, v in offers.items()})


def wire(frontends: list[Frontend]) -> Hints:
    """Give every frontend the hints it consumes from the others; the driver's own view of all offers."""
    for fe in frontends:
        unknown = set(fe.consumes) - set(HINT_NAMES)
        if unknown:
            raise ValueError(f"{type(fe).__name__} consumes unknown hints {sorted(unknown)}; known: {HINT_NAMES}")
        if fe.consumes:
            others = offered_hints(frontends, exclude=fe)
            fe.hints = Hints(**{name: getattr(others, name) for name in fe.consumes})
    return offered_hints(frontends)
