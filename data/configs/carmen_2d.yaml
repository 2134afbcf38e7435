# 2D laser logs in CARMEN format (180 beams over 180 deg: ACES, Intel, fr-clinic).
# Settings by rule, not by search against the relations:
# - KISS-ICP sized for these indoor logs: voxel 0.25 m, range 30 m, fixed threshold 0.3 m, and the
#   wheel odometry as its motion prior (its constant-velocity guess fails with irregular scan timing and turns
#   on the spot);
# - keyframes every 0.5 m or 0.25 rad: registration error is relative to the local map, not cumulative, so
#   between-keyframe factors must span real motion;
# - wheel-odometry noise: gmapping's default motion model (srr 0.1, srt 0.2, str 0.1, stt 0.2).
input:
  options:
    scan_odometry: always   # the odometry pose logged with each scan, at the scan's stamp
    odom_lines: false
keyframes:
  trigger: lidar
  min_distance_m: 0.5
  min_angle_rad: 0.25
  max_interval_s: 5.0
sensors:
  lidar:
    max_range: 30.0
    voxel_size: 0.25
    fixed_threshold: 0.3
    deskew: false           # CARMEN scans carry no per-point time
    motion_prior: odometry
    cov_neighbours: 5
    cov_scale: 1.0
  odom:
    use: pose               # CARMEN logs carry odometry poses only (tv = rv = 0)
    sigma_translation_per_m: 0.1
    sigma_lateral_per_m: 0.1
    sigma_translation_per_rad: 0.2
    sigma_rotation_per_m: 0.1
    sigma_rotation_per_rad: 0.2
