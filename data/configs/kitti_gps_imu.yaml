# GTSAM's KITTI GPS+IMU example data (gtsam/Data): IMU noise from KittiEquivBiasedImu_metadata.txt.
keyframes:
  trigger: imu
  min_interval_s: 0.1       # 10 Hz poses between the 1 Hz fixes
  also_on: [gnss]           # and a pose exactly at every fix
sensors:
  imu:
    orientation: none       # the OXTS stream here carries no orientation
    preintegration: true
    gravity: 9.8
    # The metadata's 0.01 m/s^2/sqrt(Hz) is a bench figure; on a driving car vibration and the
    # unmodelled OXTS lever arm add to it. Rule: 10x the datasheet accelerometer density on a car.
    accel_noise_density: 0.1
    gyro_noise_density: 0.000175
    accel_bias_random_walk: 0.00167    # 0.000167 per sample at 100 Hz
    gyro_bias_random_walk: 2.91e-5      # 2.91e-6 per sample at 100 Hz
    integration_sigma: 1.0e-4
    max_gap_s: 0.5
  gnss:
    vertical: full
    sigma_min_m: 0.05
    max_keyframe_dt_s: 0.001
smoother:
  gating_rounds: 1
