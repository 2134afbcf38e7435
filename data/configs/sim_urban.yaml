# graphloc simulate urban (graphloc/sim defaults): VLP-16 at (0, 0, 1.9) m, MEMS IMU at (0.8, 0.2, 0.6) m,
# GNSS antenna at (0.3, 0, 1.7) m, wheel odometry at the body origin.
keyframes:
  trigger: lidar
  min_distance_m: 1.0
  min_angle_rad: 0.1
  max_interval_s: 1.0
sensors:
  lidar:
    extrinsic: {xyz: [0.0, 0.0, 1.9]}
    max_range: 100.0
  imu:
    extrinsic: {xyz: [0.8, 0.2, 0.6]}
    orientation: none        # a bare MEMS part, no AHRS
    preintegration: true     # gravity holds pitch and roll: VLP-16 odometry alone drifts in pitch
    # Bosch BMI088 datasheet densities (the simulator's defaults), bias walks of that class of part
    accel_noise_density: 1.72e-3
    gyro_noise_density: 2.44e-4
    accel_bias_random_walk: 4.0e-4
    gyro_bias_random_walk: 3.9e-5
    bias_prior_sigma_accel: 0.05
    bias_prior_sigma_gyro: 0.003
  odom:
    use: twist
  gnss:
    lever_arm: [0.3, 0.0, 1.7]
    vertical: "off"          # canyon altitude errors are several times the horizontal ones; gravity and the
                             # LiDAR hold z
