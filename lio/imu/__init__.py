"""LIO-SAM's imuPreintegration node: the IMU odometry that predicts each sweep and pose guess
and is corrected by every mapped pose. The gtsam factors it uses are in ``lio.factors``
(the repository's ``factors/`` folder).
"""
