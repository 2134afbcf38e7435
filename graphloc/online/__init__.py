"""The online daemon (docs/architecture.md ``online/``): incremental estimator, wire protocol, server, client, replay.

Import-light: ``import graphloc.online`` loads nothing heavy; pick the module you need
(estimator, protocol, server, client, replay, journal).
"""

__all__ = ["estimator", "protocol", "server", "client", "replay", "journal", "propagator", "state", "config"]
