# Clearpath Husky of robot_localization's test1.bag (data/bags/husky_test1.bag).
# The IMU extrinsic is not in the bag: base_link -> imu_link is translation (0, -0.3, 0.52) m,
# rotation yaw -pi/2, pitch 0, roll +pi/2 (robot_localization's test launch file).
keyframes:
  trigger: odom            # a pose per wheel-odometry message (10 Hz)
sensors:
  odom:
    use: twist             # fuse the velocities, as the EKF regression test does
    use_rotation: false    # skid-steer yaw rates are poor: the IMU turns the robot
  imu:
    extrinsic:
      xyz: [0.0, -0.3, 0.52]
      rpy: [1.5707963267948966, 0.0, -1.5707963267948966]
    orientation: auto      # full AHRS orientation alone; roll/pitch + yaw change when GNSS sets the heading
  gnss:
    vertical: weak         # the fix altitude wanders 40 m on this log
