"""factors: measurements into gtsam factors: IMU preintegration, GPS, loop and odometry factors.

Installed as ``lio.factors`` (pyproject.toml maps this folder into the ``lio`` package; import
it by that name). The IMU odometry that uses these factors is ``lio.imu``; the graph, ``lio.mapping.graph``.
"""
