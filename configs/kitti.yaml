# KITTI raw drives converted with kitti2bag: Velodyne HDL-64E at 10 Hz (x y z intensity only:
# rings are computed from elevation, point times from azimuth), OXTS RT3003 IMU/GPS.
# When adapting it, check:
#  - use the *unsynced* raw data for the IMU (the synced one is 10 Hz, far too slow);
#  - the topics with `lio info BAG`;
#  - vertical_fov_deg, or better beam_angles_deg with your sensor's calibration, so the
#    computed rings match the real beams;
#  - KITTI's scans (raw synced and odometry alike) are motion-compensated and carry no point
#    times: deskew off. Its files store each ring with the azimuth rising, which is not the
#    firing order (an HDL-64E spins clockwise), so point times cannot be derived from it.
topics:
  pointcloud: /kitti/velo/pointcloud
  imu: /kitti/oxts/imu
  gps: /kitti/oxts/gps/fix
sensor:
  type: velodyne
  n_scan: 64
  horizon_scan: 2083
  # 64 rings to 16, as LIO-SAM's params.yaml advises for 64-beam sensors (16 = 64 / 4): its
  # feature thresholds are set for 16 rings. Real KITTI odometry, 101 scans: ATE 0.080 -> 0.072 m
  # at 10 Hz, 0.074 -> 0.070 m at 2 Hz against rate 2, and about 15 % less time. The maps keep
  # those 16 rings' points (GlobalMap of the 101 scans: 324k -> 191k points): set 2 for denser.
  downsample_rate: 4
  vertical_fov_deg: [-24.8, 2.0]
  min_range_m: 2.0
  max_range_m: 120.0
  spin: cw
  deskew: off
imu:
  acc_noise: 3.9939570888238808e-03
  gyr_noise: 1.5636343949698187e-03
  acc_bias_n: 6.4356659353532566e-05
  gyr_bias_n: 3.5640318696367613e-05
  gravity: 9.80511
  # KITTI calib_imu_to_velo.txt
  extrinsic_trans: [-8.086759e-01, 3.195559e-01, -7.997231e-01]
  extrinsic_rot: [[9.999976e-01, 7.553071e-04, -2.035826e-03],
                  [-7.854027e-04, 9.998898e-01, -1.482298e-02],
                  [2.024406e-03, 1.482454e-02, 9.998881e-01]]
  extrinsic_rpy: [[9.999976e-01, 7.553071e-04, -2.035826e-03],
                  [-7.854027e-04, 9.998898e-01, -1.482298e-02],
                  [2.024406e-03, 1.482454e-02, 9.998881e-01]]
mapping:
  keyframe_search_radius_m: 50.0
loop:
  method: both
