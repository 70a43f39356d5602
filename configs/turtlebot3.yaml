# TurtleBot3 (Waffle / Waffle Pi) with its LDS-01 laser: 360 beams at 5 Hz, 0.12-3.5 m.
# A bag whose LiDAR topic is a sensor_msgs/LaserScan runs the 2D pipeline (lio run, lio compare2d).
# For a Burger, set slam2d.base_T_laser to [-0.032, 0.0, 0.0] (its base_scan joint).
topics:
  pointcloud: /scan   # the LiDAR topic; a LaserScan selects slam2d
  imu: /imu           # yaw rate between scans (wheels slip in turns, a gyro does not)
  wheel_odom: /odom   # nav_msgs/Odometry from the wheels: the motion guess (gmapping needs it)
slam2d:
  method: graphslam          # graphslam | gmapping
  base_T_laser: [-0.064, 0.0, 0.0]   # base_scan in base_footprint: x, y (m), yaw (rad)
  laser_upside_down: false   # true for a laser mounted with its z axis down
  delta: 0.05                # grid resolution, m (GMapping delta)
  maxUrange: 3.5             # beams used up to this range, m (the LDS-01's range_max)
  # graphslam
  keyframe_dist_m: 0.25
  keyframe_angle_rad: 0.35
  loop_search_radius_m: 2.0
  loop_time_diff_s: 20.0
  loop_gap_keyframes: 4      # after a loop closes, the next search waits this many keyframes
  # gmapping: GMapping's parameter names; the motion noise is GMapping's default
  particles: 30
  linearUpdate: 0.25
  angularUpdate: 0.25
  resampleThreshold: 0.5
  srr: 0.1
  srt: 0.2
  str: 0.1
  stt: 0.2
