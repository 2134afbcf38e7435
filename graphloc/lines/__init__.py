"""OSM building lines from LiDAR: virtual 2D scan, RDP segments, association with a prior, factors.

The frontend (:mod:`graphloc.frontend.buildings`) strings these together; each module has one job:

- :mod:`.virtual_scan` - 3D sweep -> nearest return per azimuth bin in a height band above the ground;
- :mod:`.segments` - polyline split at gaps -> Douglas-Peucker (shapely) -> fitted, thresholded segments;
- :mod:`.association` - segments <-> prior edges: distance/angle/facing/overlap gates, ambiguity, one-to-one;
- :mod:`.factor` - point-to-line CustomFactor (robust per residual, analytic Jacobians) and the
  RIT-style line-alignment pose correction;
- :mod:`.tracking` - sequential matching: each keyframe predicted from the corrected one before (planar EKF);
- :mod:`.export` - matched lines as WGS84 GeoJSON; :mod:`.evaluation` - ATE over a GNSS outage.
"""

from .association import AssociationResult, associate
from .factor import line_factor, pose_correction
from .segments import Segments, extract_segments
from .tracking import LineTracker, planar_alignment
from .virtual_scan import VirtualScan, virtual_scan

__all__ = ["VirtualScan", "virtual_scan", "Segments", "extract_segments", "AssociationResult", "associate",
           "line_factor", "pose_correction", "LineTracker", "planar_alignment"]
