"""Reading the inputs: ROS1/ROS2 bags (rosbags), PointCloud2 decoding, the records passed on,
trajectory files, and returns from the sensor's own vehicle.
"""
