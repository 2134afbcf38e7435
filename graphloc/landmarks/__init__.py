"""Cone and tree landmarks: everything the landmark frontend uses that is not the frontend itself.

- ``detection``: LiDAR scans (2D and 3D) -> cone detections with a centroid and its covariance
- ``colour``: class probabilities (blue, yellow, orange, big_orange) from the LiDAR intensity
  profile or a camera patch CNN (``camera_classifier``; torch is imported only where used)
- ``camera_colour``: LiDAR detections projected into the nearest camera frame, cut, classified by the
  camera CNN in one batch per frame and fused with the intensity colour; misses counted by reason
- ``association``: ICNN, JCBB and the hybrid of the two, with colour as a constraint
- ``observation``: sweeps and upstream observations -> body-frame detections with colour
- ``placement``: where inside a keyframe step each detection was made
- ``sightings``: predicted sightings, their covariances and range gate, the bearing-range factors
- ``lifecycle``: landmarks tentative -> confirmed -> expired
- ``matcher``: one keyframe's detections against the landmarks, through a read-only ``estimate_view``
- ``local_estimate``: the frontend's own iSAM2 (why it exists: its docstring)
- ``cone_map``: the cone map data (its files: ``graphloc.io.cone_map_files``)
- ``victoria_park``: the drift-rate model for Victoria Park's odometry (the reader: ``graphloc.io.victoria_park``)
"""

CLASSES = ("blue", "yellow", "orange", "big_orange")

__all__ = ["CLASSES"]
