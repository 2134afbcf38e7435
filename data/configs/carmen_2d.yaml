# 2D laser logs (CARMEN: 180 beams over 180 deg, ACES/Intel/fr-clinic).
# KISS-ICP with the wheel odometry as its motion prior: its constant-velocity guess fails with
# irregular scan timing and turns on the spot. Voxel 0.25 m, range 30 m, fixed threshold 0.3 m.
keyframes:
  trigger: lidar
sensors:
  lidar:
    max_range: 30.0
    voxel_size: 0.25
    fixed_threshold: 0.3
    deskew: false          # CARMEN scans carry no per-point time
    motion_prior: odometry
  odom:
    use: pose              # CARMEN logs carry odometry poses only (tv = rv = 0)
    sigma_translation_per_m: 0.05
    sigma_rotation_per_rad: 0.05
