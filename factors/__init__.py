"""factors: measurements into gtsam factors: IMU preintegration, GPS, loop and odometry factors."""
