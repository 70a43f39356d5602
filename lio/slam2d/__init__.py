"""2D LaserScan SLAM: a bag whose LiDAR topic is a sensor_msgs/LaserScan is mapped here.

Flow: ``bag2d`` reads scans, wheel odometry and the IMU's yaw rate; ``graphslam`` (scan
matching into a gtsam Pose2 graph with loop closures) or ``gmapping`` (a Rao-Blackwellised
particle filter) estimates the poses; ``grid`` builds the occupancy grid and writes it in ROS
map_server format; ``run2d`` checks the inputs, runs a method and writes the results.
"""

from lio.runtime import threads as _parallel  # noqa: F401 - the particle filter's threads
