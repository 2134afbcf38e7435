"""Simulated drives and cone tracks with ground truth (docs/architecture.md: ``sim/``).

Import-light on purpose: nothing heavy (open3d, osmnx, rosbags) loads until a simulation runs.

    from graphloc.sim import simulate_urban, simulate_track
    simulate_urban("out/", osm="data/sim/bavaria_small.osm")
"""

from __future__ import annotations

__all__ = ["simulate_urban", "simulate_track", "UrbanSimConfig", "TrackSimConfig"]


def __getattr__(name: str):
    if name == "simulate_urban":
        from .urban import simulate_urban

        return simulate_urban
    if name == "simulate_track":
        from .track import simulate_track

        return simulate_track
    if name in ("UrbanSimConfig", "TrackSimConfig"):
        from ..config import sim as config

        return getattr(config, name)
    raise AttributeError(f"module 'graphloc.sim' has no attribute {name!r}")
