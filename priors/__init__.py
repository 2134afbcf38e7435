"""OSM building-line priors: ingestion (OSM -> prior file), loading and spatial queries.

Library first, CLI thin (``priors.cli``). Typical use by the estimator::

    from priors import load_prior
    prior = load_prior("campus.prior")
    near = prior.nearest_edges(points_xy)          # index, distance, closest, normal
    ranges = prior.expected_scan(x, y, yaw, angles, max_range=30.0)

The file format is documented in :mod:`priors.prior_file` and ``priors/README.md``.
Nothing here imports gtsam or torch.
"""

from .ingest import IngestParams, ingest_extract, ingest_file, ingest_online
from .prior_file import PriorData, PriorWriteError, read_prior, write_prior
from .query import BuildingPrior, NearestEdges, load_prior

__all__ = [
    "BuildingPrior",
    "IngestParams",
    "NearestEdges",
    "PriorData",
    "PriorWriteError",
    "ingest_extract",
    "ingest_file",
    "ingest_online",
    "load_prior",
    "read_prior",
    "write_prior",
]
