"""2D LaserScan SLAM: a bag whose LiDAR topic is a sensor_msgs/LaserScan is mapped here.

Flow: ``bag2d`` reads scans, wheel odometry and the IMU's yaw rate; ``graphslam`` (scan
matching into a gtsam Pose2 graph with loop closures) or ``gmapping`` (a Rao-Blackwellised
particle filter) estimates the poses; ``grid`` builds the occupancy grid and writes it in ROS
map_server format; ``run2d`` checks the inputs, runs a method and writes the results.
"""

import os as _os

import numba as _numba

if "NUMBA_THREADING_LAYER" not in _os.environ:
    # The particle filter's parallel loops: OpenMP or numba's own queue; the TBB these wheels
    # find is too old and would print a warning on every run.
    _numba.config.THREADING_LAYER_PRIORITY = ["omp", "workqueue", "tbb"]
