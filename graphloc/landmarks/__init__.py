"""Cone and tree landmarks: everything the landmark frontend uses that is not the frontend itself.

- ``detection``: LiDAR scans (2D and 3D) -> cone detections with a centroid and its covariance
- ``colour``: class probabilities (blue, yellow, orange, big_orange) from the LiDAR intensity
  profile or a camera patch CNN (``camera_classifier``; torch is imported only where used)
- ``association``: ICNN, JCBB and the hybrid of the two, with colour as a constraint
- ``cone_map``: the cone map as CSV and GeoJSON with covariances and colours
- ``victoria_park``: GTSAM's Victoria Park text file as odometry and tree observations
"""

CLASSES = ("blue", "yellow", "orange", "big_orange")

__all__ = ["CLASSES"]
