"""A log's static transform tree (``/tf_static``): where each sensor frame sits on the vehicle.

Edges are parent -> child 4x4 transforms (``parent_T_child``, as tf2 publishes them). ``lookup``
chains them between any two frames of one tree, through inverses where needed. A child that two
different parents claim, or the same edge published twice with different values, is a conflict:
counted in ``conflicts`` with what it was, the first definition kept (tf2's own rule is "last
wins", which silently changes a mount mid-log).
"""

from __future__ import annotations

from collections import deque
from typing import Optional

import numpy as np

__all__ = ["TfTree"]


class TfTree:
    def __init__(self) -> None:
        self.parent: dict[str, tuple[str, np.ndarray]] = {}  # child -> (parent, parent_T_child)
        self.conflicts: list[str] = []
        self.source = ""

    def __len__(self) -> int:
        return len(self.parent)

    def add(self, parent: str, child: str, T: np.ndarray) -> None:
        parent, child = parent.strip("/"), child.strip("/")
        T = np.asarray(T, dtype=np.float64).reshape(4, 4)
        if not np.all(np.isfinite(T)):
            self.conflicts.append(f"{parent} -> {child}: non-finite transform ignored")
            return
        if parent == child:
            self.conflicts.append(f"{parent} -> {child}: a frame as its own parent ignored")
            return
        old = self.parent.get(child)
        if old is not None:
            if old[0] != parent:
                self.conflicts.append(f"{child}: parent {parent} conflicts with {old[0]}; kept {old[0]}")
            elif np.abs(old[1] - T).max() > 1e-6:
                self.conflicts.append(f"{parent} -> {child}: published again with another value; kept the first")
            return
        if self._ancestors(parent).count(child):
            self.conflicts.append(f"{parent} -> {child}: would close a loop; ignored")
            return
        self.parent[child] = (parent, T)

    def _ancestors(self, frame: str) -> list[str]:
        out, seen = [], set()
        while frame in self.parent and frame not in seen:
            seen.add(frame)
            frame = self.parent[frame][0]
            out.append(frame)
        return out

    def frames(self) -> set[str]:
        return set(self.parent) | {p for p, _ in self.parent.values()}

    def lookup(self, target: str, source: str) -> Optional[np.ndarray]:
        """``target_T_source`` (e.g. base_link_T_velodyne), or None when the two are not in one tree."""
        target, source = target.strip("/"), source.strip("/")
        if target == source:
            return np.eye(4)
        adj: dict[str, list[tuple[str, np.ndarray]]] = {}
        for child, (parent, T) in self.parent.items():
            adj.setdefault(parent, []).append((child, T))  # parent_T_child
            adj.setdefault(child, []).append((parent, np.linalg.inv(T)))  # child_T_parent
        todo = deque([(target, np.eye(4))])
        seen = {target}
        while todo:
            f, M = todo.popleft()  # M = target_T_f
            for g, T in adj.get(f, []):
                if g in seen:
                    continue
                N = M @ T
                if g == source:
                    return N
                seen.add(g)
                todo.append((g, N))
        return None
