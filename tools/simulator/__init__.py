"""Simulated LiDAR-inertial(-GPS) bags with exact ground truth.

``simulate(out_dir, ...)`` builds a seeded town (world.py), drives or walks a closed route
through it (trajectory.py), renders a spinning LiDAR by ray casting (lidar.py), derives the
IMU (imu.py) and GPS (gps.py) from the same smooth trajectory and writes a bag (bagout.py)
together with ground truth (TUM), metadata.json and a config.yaml for ``lio run``.
Run time t = 0 is header stamp EPOCH_NS; every stamp is an exact integer nanosecond.

Harder worlds and sensors, each off by default (without them every file is byte-identical to
what it was before they existed): vegetation (vegetation.py), traffic (traffic.py), the tunnel
profile (world.build_tunnel), range noise, dropouts and mixed pixels (lidar.SensorEffects),
IMU noise levels (imu.IMU_NOISE_LEVELS) and returns from the ego vehicle (selfbody.py).
"""

from __future__ import annotations

import json
import re
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from lio.config import Config
from lio.errors import LioError
from lio.sim import bagout
from lio.sim import gps as gps_mod
from lio.sim.imu import (
    GRAVITY_MPS2,
    IMU_NOISE_LEVELS,
    ROTATED_EXTRINSIC_ROT,
    ROTATED_EXTRINSIC_TRANS,
    ImuModel,
    simulate_imu,
)
from lio.sim.imu import imu_model as make_imu_model
from lio.sim.lidar import (
    DARK_PATCH_SHARE,
    FRAME_IDS,
    LAYOUTS,
    MIXED_JUMP_M,
    MIXED_JUMP_REL,
    MIXED_SHARE,
    SENSOR_TYPES,
    LidarModel,
    SensorEffects,
    pack_points,
    point_fields,
    render_scan,
)
from lio.sim.selfbody import FOOTPRINT_HALF_M, SelfBody
from lio.sim.trajectory import PROFILES, REST_S, Trajectory
from lio.sim.world import ALL_CLASSES, build_corridor, build_tunnel, build_world, in_tunnel

__all__ = ["simulate", "SimResult", "EPOCH_NS"]

EPOCH_NS = 1_700_000_000 * 10**9  # a realistic ROS time: float64 seconds lose sub-microsecond digits here
IMU_LATENCY_NS = 500_000
SCAN_LATENCY_NS = 2_000_000  # after the end of the sweep, when the driver publishes
GPS_LATENCY_NS = 30_000_000


@dataclass
class SimResult:
    bag_path: Path  # sim.bag (ros1) or the folder sim_ros2/ (ros2, mcap)
    gt_lidar_tum: Path  # LiDAR pose in the world (ENU) at every scan header stamp
    gt_imu_tum: Path  # IMU pose in the world at every IMU stamp
    metadata_json: Path
    config_yaml: Path
    duration_s: float
    length_m: float
    n_scans: int


def _stamp_str(stamp_ns: int) -> str:
    return f"{stamp_ns // 10**9}.{stamp_ns % 10**9:09d}"


def write_tum(path: Path, stamps_ns: np.ndarray, R: np.ndarray, p: np.ndarray) -> None:
    """TUM trajectory: 'stamp x y z qx qy qz qw', stamps with all 9 decimals."""
    q = Rotation.from_matrix(R).as_quat()
    lines = [
        f"{_stamp_str(int(s))} {x:.6f} {y:.6f} {z:.6f} {a:.9f} {b:.9f} {c:.9f} {d:.9f}"
        for s, (x, y, z), (a, b, c, d) in zip(stamps_ns, p, q)
    ]
    path.write_text("\n".join(lines) + "\n")


def _config(layout: str, lidar: LidarModel, imu: ImuModel, gps: bool, antenna_lidar_m=(0.0, 0.0, 0.0)) -> Config:
    cfg = Config()
    cfg.topics.pointcloud = bagout.POINTS_TOPIC
    cfg.topics.imu = bagout.IMU_TOPIC
    if gps:
        cfg.topics.gps = bagout.GPS_TOPIC
        # gps.antenna_offset_m is measured from the IMU (the base frame), the antenna sits at
        # antenna_lidar_m in the LiDAR frame, and the IMU at t_lidar_imu.
        cfg.gps.antenna_offset_m = [float(v) for v in np.asarray(antenna_lidar_m) - imu.t_lidar_imu]
    cfg.sensor.type = SENSOR_TYPES[layout]
    cfg.sensor.n_scan = lidar.n_scan
    cfg.sensor.horizon_scan = lidar.horizon_scan
    cfg.sensor.vertical_fov_deg = tuple(float(v) for v in lidar.vfov_deg)
    cfg.sensor.beam_angles_deg = [round(float(v), 9) for v in np.rad2deg(lidar.elevations_rad)]
    cfg.sensor.scan_period_s = lidar.period_s
    cfg.sensor.spin = lidar.spin
    if layout == "xyzi":  # no per-point time field: the sweep is stored in firing order, so azimuth gives the times
        cfg.sensor.deskew = "azimuth"
    cfg.sensor.max_range_m = lidar.max_range_m
    cfg.imu.acc_noise, cfg.imu.gyr_noise = imu.acc_noise, imu.gyr_noise
    cfg.imu.acc_bias_n, cfg.imu.gyr_bias_n = imu.acc_bias_n, imu.gyr_bias_n
    cfg.imu.gravity = GRAVITY_MPS2
    cfg.imu.extrinsic_rot = imu.R_lidar_imu.tolist()
    cfg.imu.extrinsic_rpy = imu.R_lidar_imu.tolist()
    cfg.imu.extrinsic_trans = [float(v) for v in imu.t_lidar_imu]
    return cfg


def simulate(
    out_dir,
    profile: str = "drive",
    seed: int = 0,
    duration_s: float | None = None,
    laps: float | None = None,
    fmt: str = "ros1",
    layout: str = "velodyne",
    n_scan: int = 16,
    horizon_scan: int = 1800,
    vfov_deg: tuple[float, float] = (-15.0, 15.0),
    imu_rate_hz: float = 200.0,
    six_axis: bool = False,
    imu_rotated: bool = False,
    gps: bool = True,
    gps_rate_hz: float = 5.0,
    gps_sigma_m: float = gps_mod.HORIZONTAL_SIGMA_M,
    gps_antenna_lidar_m=(0.0, 0.0, 0.0),
    progress: Callable[[int, int], None] | None = None,
    noise: bool = True,
    overwrite: bool = False,
    lidar_rate_hz: float = 10.0,
    imu: bool = True,
    imu_clock_offset_s: float = 0.0,
    spin: str = "cw",
    vegetation: bool = False,
    traffic: int = 0,
    range_noise_m: float | None = None,
    dropout: float = 0.0,
    mixed_pixels: bool = False,
    imu_noise: str = "default",
    self_returns: bool = False,
) -> SimResult:
    """Simulate a run and write bag, ground truth, metadata and config into out_dir.

    progress(done_scans, total_scans) is called after every scan. noise=False gives perfect
    sensors (tests). An existing sim.bag / sim_ros2 in out_dir is an error unless ``overwrite``
    (``lio simulate`` stages its files instead, see lio.commands.cli). Degenerate but legal set-ups:
    ``lidar_rate_hz`` (2 Hz scans far apart), ``imu=False`` (LiDAR only), ``imu_clock_offset_s``
    (IMU header stamps on a clock that many seconds ahead of the LiDAR's), ``spin="ccw"``
    (counter-clockwise sensor; the config still says cw), profile "corridor" (a featureless
    hallway, degenerate along its axis), profile "tunnel" (a drive through a 250 m road tunnel,
    degenerate along it, no GPS inside).

    Harder conditions: ``vegetation`` (leafy crowns rays pass through, bushes, hedges, clutter),
    ``traffic`` (that many moving cars and pedestrians, and more parked cars; their
    trajectories go to metadata.json), ``range_noise_m`` (range noise sigma instead of the
    model's 2 cm), ``dropout`` (that share of the returns lost, partly clustered),
    ``mixed_pixels`` (returns between foreground and background at edges), ``imu_noise`` (one
    of imu.IMU_NOISE_LEVELS), ``self_returns`` (the car's roof or the operator in view). The
    LiDAR artefacts apply even with ``noise=False``, which only switches off the default models.
    """
    if profile not in PROFILES:
        raise ValueError(f"profile must be one of {sorted(PROFILES)}, got {profile!r}")
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
    if not 100.0 <= imu_rate_hz <= 1000.0:
        raise ValueError(f"imu_rate_hz must be within 100-1000 Hz, got {imu_rate_hz}")
    if not 1.0 <= lidar_rate_hz <= 20.0:
        raise ValueError(f"lidar_rate_hz must be within 1-20 Hz, got {lidar_rate_hz}")
    if spin not in ("cw", "ccw"):
        raise ValueError(f"spin must be 'cw' or 'ccw', got {spin!r}")
    _check_extras(profile, vegetation, traffic, range_noise_m, dropout, imu_noise)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if laps is None and duration_s is None:
        laps = 1
    if profile == "corridor":
        world = build_corridor(seed)
    else:
        world = (build_tunnel if profile == "tunnel" else build_world)(
            seed, vegetation=vegetation, more_parked=traffic > 0
        )
    traj = Trajectory(profile, world.terrain, seed, laps, duration_s)
    carrier = "person" if profile in ("walk", "corridor") else "car"
    self_body = SelfBody(carrier) if self_returns else None
    if traffic:
        from lio.sim.traffic import build_traffic  # open3d scenes of its own, only when asked for

        world.traffic = build_traffic(world, traj, traffic, seed, FOOTPRINT_HALF_M[carrier])
    effects = SensorEffects(range_noise_m, float(dropout), bool(mixed_pixels))
    effects = effects if effects.active else None
    lidar = LidarModel(
        n_scan=n_scan, horizon_scan=horizon_scan, vfov_deg=tuple(vfov_deg), period_s=1.0 / lidar_rate_hz, spin=spin
    )
    imu_model = make_imu_model(
        imu_noise,
        rate_hz=imu_rate_hz,
        noise=noise,
        R_lidar_imu=ROTATED_EXTRINSIC_ROT if imu_rotated else np.eye(3),
        t_lidar_imu=ROTATED_EXTRINSIC_TRANS if imu_rotated else np.zeros(3),
    )
    imu_data = simulate_imu(traj, imu_model, np.random.default_rng([seed, 4]))
    with_imu, imu = imu, imu_data
    antenna = np.asarray(gps_antenna_lidar_m, dtype=float).reshape(3)
    covered = in_tunnel if profile == "tunnel" else None
    fix = (
        gps_mod.simulate_gps(traj, gps_rate_hz, np.random.default_rng([seed, 5]), gps_sigma_m, antenna, covered)
        if gps
        else None
    )

    # Scans whose whole sweep lies within the run (the IMU covers every scan's end).
    n_scans = int(np.floor(traj.duration_s / lidar.period_s + 1e-9))
    period_ns = int(round(lidar.period_s * 1e9))
    scan_ns = EPOCH_NS + np.arange(n_scans, dtype=np.int64) * period_ns
    imu_ns = EPOCH_NS + np.round(imu.t_s * 1e9).astype(np.int64)

    path = bagout.bag_path(out, fmt)
    if path.exists() and not overwrite:
        raise LioError(f"{path} already exists; pass overwrite=True to replace it")
    if path.is_dir():
        shutil.rmtree(path)
    elif path.exists():
        path.unlink()
    imu_stamp_offset_ns = int(round(imu_clock_offset_s * 1e9))
    _write_bag(
        path,
        fmt,
        layout,
        world,
        traj,
        lidar,
        imu if with_imu else None,
        imu_model,
        fix,
        scan_ns,
        imu_ns,
        period_ns,
        six_axis,
        noise,
        np.random.default_rng([seed, 3]),
        progress,
        imu_stamp_offset_ns,
        effects,
        self_body,
        seed,
    )

    R_l, p_l = traj.pose((scan_ns - EPOCH_NS) * 1e-9)
    gt_lidar, gt_imu = out / "gt_lidar.tum", out / "gt_imu.tum"
    write_tum(gt_lidar, scan_ns, R_l, p_l)
    write_tum(gt_imu, imu_ns, imu.R_world_imu, imu.p_world_imu)

    cfg_path, meta_path = out / "config.yaml", out / "metadata.json"
    cfg_path.write_text(_config(layout, lidar, imu_model, gps, antenna).to_yaml())
    meta = {
        "profile": profile,
        "seed": seed,
        "laps": laps,
        "requested_duration_s": duration_s,
        "duration_s": traj.duration_s,
        "length_m": traj.length_m,
        "lap_length_m": traj.lap_m,
        "rest_at_start_s": REST_S,
        "epoch_ns": EPOCH_NS,
        "format": fmt,
        "noise": noise,
        "world": {
            "frame": "ENU, z up, metres",
            "origin_lat_lon_alt": list(gps_mod.ORIGIN_LAT_LON_ALT),
            "bounds_xy_m": list(world.bounds_xy),
            "classes": list(ALL_CLASSES if traffic or self_returns else world.classes),
            "max_grade": world.terrain.max_grade(),
        },
        "lidar": {
            "layout": layout,
            "frame_id": FRAME_IDS[layout],
            "topic": bagout.POINTS_TOPIC,
            "n_scan": n_scan,
            "horizon_scan": horizon_scan,
            "vfov_deg": list(vfov_deg),
            "scan_period_s": lidar.period_s,
            "spin": spin,
            "max_range_m": lidar.max_range_m,
            "range_sigma_m": range_noise_m if range_noise_m is not None else (lidar.range_sigma_m if noise else 0.0),
            "n_scans": n_scans,
            "no_return": "dropped (unorganised cloud, height 1)",
            "ring0": "lowest beam",
            "stamp": "sweep start; per-point time relative to it (hesai: absolute)",
        },
        "imu": {
            "topic": bagout.IMU_TOPIC,
            "frame_id": bagout.IMU_FRAME,
            "rate_hz": imu_rate_hz,
            "six_axis": six_axis,
            "rotated": imu_rotated,
            "extrinsic_rot": imu_model.R_lidar_imu.tolist(),
            "extrinsic_rpy": imu_model.R_lidar_imu.tolist(),
            "extrinsic_trans": imu_model.t_lidar_imu.tolist(),
            "gravity": GRAVITY_MPS2,
            "acc_noise": imu_model.acc_noise,
            "gyr_noise": imu_model.gyr_noise,
            "acc_bias_n": imu_model.acc_bias_n,
            "gyr_bias_n": imu_model.gyr_bias_n,
            "initial_acc_bias": imu.acc_bias[0].tolist(),
            "initial_gyr_bias": imu.gyr_bias[0].tolist(),
            "in_bag": with_imu,
            "header_clock_offset_s": imu_clock_offset_s,
        },
        "gps": None
        if fix is None
        else {
            "topic": bagout.GPS_TOPIC,
            "rate_hz": gps_rate_hz,
            "antenna_lidar_m": antenna.tolist(),
            "sigma_enu_m": [gps_sigma_m] * 2 + [gps_sigma_m * gps_mod.VERTICAL_SIGMA_M / gps_mod.HORIZONTAL_SIGMA_M],
            "outage_s": list(fix.outage_s),
            "n_fixes": len(fix.t_s),
        },
    }
    _extras_metadata(meta, world, profile, imu_noise, imu_model, effects, self_body, lidar, scan_ns)
    meta_path.write_text(_dumps(meta))
    return SimResult(path, gt_lidar, gt_imu, meta_path, cfg_path, traj.duration_s, traj.length_m, n_scans)


def _check_extras(profile, vegetation, traffic, range_noise_m, dropout, imu_noise) -> None:
    if profile == "corridor" and (vegetation or traffic):
        raise ValueError("vegetation and traffic need a street: profile drive, walk or tunnel")
    if isinstance(traffic, bool) or not isinstance(traffic, (int, np.integer)) or not 0 <= traffic <= 200:
        raise ValueError(f"traffic must be a whole number of agents within 0-200, got {traffic!r}")
    if range_noise_m is not None and not 0.0 <= range_noise_m <= 1.0:
        raise ValueError(f"range_noise_m must be within 0-1 m, got {range_noise_m}")
    if not 0.0 <= dropout <= 0.95:
        raise ValueError(f"dropout must be within 0-0.95, got {dropout}")
    if imu_noise not in IMU_NOISE_LEVELS:
        raise ValueError(f"imu_noise must be one of {list(IMU_NOISE_LEVELS)}, got {imu_noise!r}")


def _extras_metadata(meta, world, profile, imu_noise, imu_model, effects, self_body, lidar, scan_ns) -> None:
    """What the options added; nothing at all without them (metadata.json stays as it was)."""
    meta["world"].update(world.info)
    if profile == "tunnel" and meta["gps"] is not None:
        meta["gps"]["no_fix_in_tunnel"] = True
    if effects is not None and effects.dropout > 0.0:
        meta["lidar"]["dropout"] = {
            "share": effects.dropout,
            "model": "the highest-scoring share of returns is lost; score = white + clustered (Gaussian over "
            f"~6 columns, 1 ring) + dark patch (a fixed {DARK_PATCH_SHARE:.0%} of the surface triangles)",
        }
    if effects is not None and effects.mixed_pixels:
        meta["lidar"]["mixed_pixels"] = {
            "edge": f"range jump between adjacent columns of a ring > max({MIXED_JUMP_M} m, {MIXED_JUMP_REL} x range)",
            "share_of_edges": MIXED_SHARE,
            "range": "near + U(0.1, 0.9) x (far - near), on one of the two returns",
        }
    if self_body is not None:
        t_self, _ = self_body.ranges(lidar)
        seen = (t_self >= lidar.min_range_m) & (t_self <= lidar.max_range_m)
        meta["lidar"]["self_returns"] = {
            "body": self_body.kind,
            "class": "ego",
            "share_of_rays": round(float(np.mean(seen)), 6),
            "range_m": [round(float(t_self[seen].min()), 3), round(float(t_self[seen].max()), 3)] if seen.any() else [],
        }
    if imu_noise != "default":
        meta["imu"]["noise_level"] = imu_noise
        meta["imu"]["turn_on_bias_sigma"] = {"acc": imu_model.acc_bias0_sigma, "gyr": imu_model.gyr_bias0_sigma}
        meta["imu"]["orientation_error_deg"] = float(np.rad2deg(imu_model.orientation_error_rad))
    if world.traffic is not None:
        meta["traffic"] = world.traffic.metadata((scan_ns - EPOCH_NS) * 1e-9, scan_ns)


def _dumps(meta: dict) -> str:
    """json.dumps(meta, indent=2), but an agent's trajectory one row per line (not one number)."""
    if "traffic" not in meta:
        return json.dumps(meta, indent=2)
    rows = {}
    for k, agent in enumerate(meta["traffic"]["agents"]):
        rows[k], agent["trajectory"] = agent["trajectory"], f"@@trajectory {k}@@"
    text = json.dumps(meta, indent=2)
    pad = " " * 10

    def table(m: re.Match) -> str:
        return "[\n" + ",\n".join(pad + json.dumps(r) for r in rows[int(m.group(1))]) + "\n" + pad[:-2] + "]"

    return re.sub(r'"@@trajectory (\d+)@@"', table, text)


def _write_bag(
    path,
    fmt,
    layout,
    world,
    traj,
    lidar,
    imu,
    imu_model,
    fix,
    scan_ns,
    imu_ns,
    period_ns,
    six_axis,
    noise,
    rng,
    progress,
    imu_stamp_offset_ns: int = 0,
    effects: SensorEffects | None = None,
    self_body: SelfBody | None = None,
    seed: int = 0,
) -> None:
    """Stream all messages in record-time order; scans are rendered one at a time."""
    fields, _ = point_fields(layout)
    frame_id = FRAME_IDS[layout]
    var_acc = (imu_model.acc_noise**2) * imu_model.rate_hz
    var_gyr = (imu_model.gyr_noise**2) * imu_model.rate_hz
    var_ori = None if six_axis else float(imu_model.orientation_error_rad**2)
    gps_ns = np.zeros(0, np.int64) if fix is None else EPOCH_NS + np.round(fix.t_s * 1e9).astype(np.int64)
    if imu is None:  # LiDAR only: no IMU topic in the bag
        imu_ns = np.zeros(0, np.int64)
    # Events (record_ns, kind, index); scans sort after the IMU covering them, as real bags do.
    rec = np.concatenate([imu_ns + IMU_LATENCY_NS, gps_ns + GPS_LATENCY_NS, scan_ns + period_ns + SCAN_LATENCY_NS])
    kind = np.concatenate([np.zeros(len(imu_ns), int), np.ones(len(gps_ns), int), np.full(len(scan_ns), 2)])
    index = np.concatenate([np.arange(len(imu_ns)), np.arange(len(gps_ns)), np.arange(len(scan_ns))])
    order = np.lexsort((index, kind, rec))
    bag = bagout.BagOut(path, fmt, gps=fix is not None, imu=imu is not None)
    try:
        for e in order:
            k, i, r = kind[e], int(index[e]), int(rec[e])
            if k == 0:
                bag.imu(
                    int(imu_ns[i]) + imu_stamp_offset_ns,
                    r,
                    imu.acc_imu[i],
                    imu.gyr_imu[i],
                    imu.quat_xyzw[i],
                    var_acc,
                    var_gyr,
                    var_ori,
                )
            elif k == 1:
                bag.navsat(
                    int(gps_ns[i]),
                    r,
                    fix.lat_deg[i],
                    fix.lon_deg[i],
                    fix.alt_m[i],
                    fix.covariance,
                    gps_mod.COVARIANCE_TYPE_DIAGONAL_KNOWN,
                    gps_mod.STATUS_FIX,
                )
            else:
                t0 = (int(scan_ns[i]) - EPOCH_NS) * 1e-9
                pts = render_scan(world, traj, t0, lidar, rng, noise, effects, self_body, seed)
                data, step = pack_points(layout, pts, int(scan_ns[i]))
                bag.points(int(scan_ns[i]), r, frame_id, fields, step, data)
                if progress is not None:
                    progress(i + 1, len(scan_ns))
    except BaseException:
        bag.close()
        raise
    bag.close()
