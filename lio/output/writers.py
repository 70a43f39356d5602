"""What a run leaves on disk: map PCDs, trajectories (TUM, KITTI, g2o) and the report.

PCD files follow LIO-SAM's save_map service so PCL tools and LIO-SAM users' scripts read them:
binary PCD, PointXYZI for maps and the trajectory, PointXYZIRPYT for transformations.pcd.
Poses are 4x4 ``T_map_lidar``; clouds handed in are in the LiDAR frame unless named ``_map``.
Every file is written to a temporary name and moved into place, so an interrupted run never
leaves a half-written file under a result name; lio.output.folder stages a run's files and moves
them into --out as one set.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from lio import geometry
from lio.io.trajfile import read_tum  # noqa: F401 - the reader of the files written here

REPORT_FILE = "report.json"
TIMING_FILE = "timing.json"
CONFIG_FILE = "config.yaml"
RUN_LOG_FILE = "run.log"
GLOBAL_MAP_FILE = "GlobalMap.pcd"
CORNER_MAP_FILE = "CornerMap.pcd"
SURF_MAP_FILE = "SurfMap.pcd"
TRAJECTORY_PCD_FILE = "trajectory.pcd"
TRANSFORMATIONS_PCD_FILE = "transformations.pcd"
TUM_FILE = "poses.tum"
KEYFRAMES_TUM_FILE = "keyframes.tum"
ODOMETRY_TUM_FILE = "odometry_keyframes.tum"
KITTI_FILE = "poses_kitti.txt"
G2O_FILE = "pose_graph.g2o"
LOOPS_SUMMARY_FILE = "loops_summary.json"
SCANS_DIR = "Scans"
GEOREF_FILE = "georef.json"
GEOJSON_FILE = "trajectory.geojson"
GPS_FIXES_FILE = "gps_fixes.csv"  # every fix the run read: ENU and map frame, accepted or outlier
LAS_FILE = "GlobalMap.las"
LAZ_FILE = "GlobalMap.laz"
PLOT_FILES = ("trajectory.png", "map.png", "elevation.png", "timing.png", "loops.png", "gps.png")

# Every name a run may write into --out; lio.output.folder refuses a folder holding any of them
# without --overwrite, and with it replaces exactly these.
RESULT_FILES: tuple[str, ...] = (
    REPORT_FILE,
    TIMING_FILE,
    CONFIG_FILE,
    RUN_LOG_FILE,
    GLOBAL_MAP_FILE,
    CORNER_MAP_FILE,
    SURF_MAP_FILE,
    TRAJECTORY_PCD_FILE,
    TRANSFORMATIONS_PCD_FILE,
    TUM_FILE,
    KEYFRAMES_TUM_FILE,
    ODOMETRY_TUM_FILE,
    KITTI_FILE,
    G2O_FILE,
    LOOPS_SUMMARY_FILE,
    SCANS_DIR,
    GEOREF_FILE,
    GEOJSON_FILE,
    GPS_FIXES_FILE,
    LAS_FILE,
    LAZ_FILE,
    *PLOT_FILES,
)


# What a 2D (LaserScan) run writes; a run folder holds one of the two sets.
RESULT_FILES_2D: tuple[str, ...] = (
    "map.pgm",
    "map.yaml",
    TUM_FILE,
    KEYFRAMES_TUM_FILE,
    "odometry.tum",
    "trajectory.png",
    "map.png",
    REPORT_FILE,
    TIMING_FILE,
    CONFIG_FILE,
    RUN_LOG_FILE,
)
PLOT_FILES_2D = ("trajectory.png", "map.png")
RUN_FAMILY: tuple[str, ...] = tuple(dict.fromkeys(RESULT_FILES + RESULT_FILES_2D))
# What ``lio simulate`` writes, 3D and 2D profiles: a set of either kind replaces the other's whole.
SIM_FILES: tuple[str, ...] = ("sim.bag", "sim_ros2", "gt_lidar.tum", "gt_imu.tum", "config.yaml", "metadata.json")
SIM_FILES_2D: tuple[str, ...] = (
    "sim.bag",
    "gt_base.tum",
    "true_map.pgm",
    "true_map.yaml",
    "world_map.pgm",
    "world_map.yaml",
    "metadata.json",
    "config.yaml",
)
SIM_FAMILY: tuple[str, ...] = tuple(dict.fromkeys(SIM_FILES + SIM_FILES_2D))


def run_names(cfg, write_plots: bool = True) -> tuple[str, ...]:
    """The names a run with ``cfg`` may write into --out: the user's files at the others
    (a map.png beside a run without plots, a GlobalMap.las beside a map-frame run) are left
    alone."""
    skip = set()
    if not write_plots:
        skip |= set(PLOT_FILES)
    if not cfg.output.save_scans:
        skip.add(SCANS_DIR)
    las = cfg.output.las if cfg.output.frame != "map" else "none"
    skip |= {LAS_FILE, LAZ_FILE} - ({LAS_FILE} if las == "las" else {LAZ_FILE} if las == "laz" else set())
    return tuple(n for n in RESULT_FILES if n not in skip)


# ---------------------------------------------------------------------------------------------
# Atomic writes
# ---------------------------------------------------------------------------------------------
def _temp_path(path: Path) -> Path:
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    # mkstemp makes the file 0600; results are for everyone the umask lets read them.
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(name, 0o666 & ~umask)
    return Path(name)


def write_text(path: str | os.PathLike, text: str) -> None:
    """A text result (summary.csv, ...), written atomically."""
    _write_text_atomic(Path(path), text)


def _write_text_atomic(path: Path, text: str) -> None:
    tmp = _temp_path(path)
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def _pcd_cloud(columns: Sequence[np.ndarray], fields: Sequence[str], types: Sequence[type]):
    """A pypcd4 PointCloud of these per-field columns."""
    from pypcd4 import PointCloud  # loaded when results are written, not at start-up

    columns = [np.ascontiguousarray(c, dtype=t).reshape(-1) for c, t in zip(columns, types)]
    return PointCloud.from_points(columns, fields, types)


def _save_pcd(
    path: str | os.PathLike, columns: Sequence[np.ndarray], fields: Sequence[str], types: Sequence[type]
) -> Path:
    return _save_cloud(path, _pcd_cloud(columns, fields, types))


def _save_cloud(path: str | os.PathLike, cloud) -> Path:
    from pypcd4 import Encoding

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temp_path(path)
    try:
        # With 0 points pypcd4 writes the header only (WIDTH 0, POINTS 0), which PCL reads as
        # an empty cloud.
        cloud.save(tmp, encoding=Encoding.BINARY)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


# ---------------------------------------------------------------------------------------------
# PCD
# ---------------------------------------------------------------------------------------------
class MapParts:
    """A map as parts, each (xyz (n,3), intensity (n,) float32), made again on every pass.

    The run's CornerMap and SurfMap are one part per keyframe, moved to its optimised pose as
    the part is asked for. The result files are written part by part (``write_map_files``), so a run never holds
    its whole map while it saves (that doubled its peak memory). ``whole()`` builds the
    arrays, for the Python API.
    """

    def __init__(self, n_points: int, make: Callable[[], Iterator[tuple[np.ndarray, np.ndarray]]]):
        self.n_points = int(n_points)
        self._make = make

    def __iter__(self) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        return self._make()

    def __len__(self) -> int:
        return self.n_points

    @classmethod
    def of_arrays(cls, xyz: np.ndarray, intensity: np.ndarray) -> MapParts:
        return cls(len(xyz), lambda: iter([(xyz, intensity)]))

    @classmethod
    def chain(cls, *maps: MapParts) -> MapParts:
        """The parts of ``maps`` one map after the other (GlobalMap: corners, then surfaces)."""
        return cls(sum(len(m) for m in maps), lambda: (part for m in maps for part in m))

    def moved(self, fn: Callable[[np.ndarray], np.ndarray]) -> MapParts:
        """The same parts with ``fn`` applied to each part's xyz (into an output frame)."""
        return MapParts(self.n_points, lambda: ((fn(xyz), i) for xyz, i in self))

    def whole(self) -> tuple[np.ndarray, np.ndarray]:
        """(xyz (N,3), intensity (N,) float32): the parts in one pair of arrays."""
        xyz, inten, end = None, np.empty(self.n_points, dtype=np.float32), 0
        for part_xyz, part_i in self:
            if xyz is None:
                xyz = np.empty((self.n_points, 3), dtype=part_xyz.dtype)
            xyz[end : end + len(part_xyz)] = part_xyz
            inten[end : end + len(part_xyz)] = part_i
            end += len(part_xyz)
        if end != self.n_points:
            raise ValueError(f"the map's parts hold {end} points, {self.n_points} expected")
        return (xyz if xyz is not None else np.zeros((0, 3), np.float32)), inten


def write_pcd_xyzi(
    path: str | os.PathLike, xyz: np.ndarray, intensity: np.ndarray, xyz_type: type = np.float32
) -> Path:
    """Binary PCD with fields x y z intensity, all float32 (PCL's PointXYZI); ``xyz_type``
    np.float64 keeps UTM coordinates (about 10^6 m) to the millimetre."""
    return _save_cloud(path, _xyzi_cloud(xyz, intensity, xyz_type))


def _xyzi_cloud(xyz: np.ndarray, intensity: np.ndarray, xyz_type: type):
    xyz = np.asarray(xyz, dtype=xyz_type).reshape(-1, 3)
    intensity = np.asarray(intensity, dtype=np.float32).reshape(-1)
    if intensity.shape[0] != xyz.shape[0]:
        raise ValueError(f"{len(intensity)} intensities for {len(xyz)} points")
    return _pcd_cloud(
        [xyz[:, 0], xyz[:, 1], xyz[:, 2], intensity],
        ("x", "y", "z", "intensity"),
        (xyz_type, xyz_type, xyz_type, np.float32),
    )


def _xyzi_header(n_points: int, xyz_type: type) -> tuple[bytes, np.dtype]:
    """The binary PCD header pypcd4 writes for ``n_points`` x y z intensity points, and the
    dtype of its records (a binary PCD's body is the points' packed records)."""
    from pypcd4 import Encoding

    empty = _xyzi_cloud(np.zeros((0, 3)), np.zeros(0), xyz_type)
    metadata = empty.metadata.derive(points=n_points, width=n_points)
    return metadata.compose_header(data=Encoding.BINARY).encode(), metadata.build_dtype()


def _save_xyzi_parts(path: Path, parts: MapParts, xyz_type: type) -> Path:
    """The binary PCD ``write_pcd_xyzi`` writes for the parts' points in order, written part
    by part so the whole cloud is never held: pypcd4's header for the whole count, then each
    part's records, made with the dtype pypcd4 builds from that header."""
    n_points = len(parts)
    header, dtype = _xyzi_header(n_points, xyz_type)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temp_path(path)
    try:
        written = 0
        with open(tmp, "wb") as f:
            f.write(header)
            for xyz, intensity in parts:
                xyz = np.asarray(xyz).reshape(-1, 3)
                records = np.empty(len(xyz), dtype=dtype)
                records["x"], records["y"], records["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
                records["intensity"] = np.asarray(intensity).reshape(-1)
                records.tofile(f)
                written += len(records)
        if written != n_points:
            raise ValueError(f"{path.name}: the parts held {written} points, {n_points} expected")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def _save_joined_pcds(path: Path, sources: Sequence[tuple[Path, int]], xyz_type: type) -> Path:
    """One binary x y z intensity PCD of the points of ``sources`` ((path, points) written by
    ``_save_xyzi_parts`` with this ``xyz_type``), in order: their records copied after
    pypcd4's header for the sum, without moving the points again."""
    header, _ = _xyzi_header(sum(n for _, n in sources), xyz_type)
    tmp = _temp_path(path)
    try:
        with open(tmp, "wb") as out:
            out.write(header)
            for source, n in sources:
                with open(source, "rb") as f:
                    f.seek(len(_xyzi_header(n, xyz_type)[0]))
                    shutil.copyfileobj(f, out, 1 << 20)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def write_transformations_pcd(
    path: str | os.PathLike,
    xyz: np.ndarray,
    index: np.ndarray,
    rpy: np.ndarray,
    time_s: np.ndarray,
    xyz_type: type = np.float32,
) -> Path:
    """LIO-SAM's PointXYZIRPYT: x y z intensity(=keyframe index) roll pitch yaw float32, time float64.

    ``rpy`` is in radians with R = Rz(yaw) Ry(pitch) Rx(roll), as PCL's getEulerAngles;
    ``time_s`` is the keyframe's ROS time in seconds.
    """
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    rpy = np.asarray(rpy, dtype=np.float64).reshape(-1, 3)
    f4, f8 = np.float32, np.float64
    return _save_pcd(
        path,
        [xyz[:, 0], xyz[:, 1], xyz[:, 2], index, rpy[:, 0], rpy[:, 1], rpy[:, 2], time_s],
        ("x", "y", "z", "intensity", "roll", "pitch", "yaw", "time"),
        (xyz_type, xyz_type, xyz_type, f4, f4, f4, f4, f8),
    )


def write_trajectory_pcd(path: str | os.PathLike, positions: np.ndarray, xyz_type: type = np.float32) -> Path:
    """One point per keyframe position, intensity = keyframe index (LIO-SAM's trajectory.pcd)."""
    positions = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    return write_pcd_xyzi(path, positions, np.arange(len(positions), dtype=np.float32), xyz_type)


def write_map_files(
    out_dir: str | os.PathLike,
    keyframe_poses: np.ndarray,
    stamps_s: np.ndarray,
    corner_map,
    surf_map,
    xyz_type: type = np.float32,
) -> dict[str, Path]:
    """LIO-SAM's save_map: the corner and surface maps, their union as GlobalMap (corners
    first), and the keyframe poses (``keyframe_poses`` (N,4,4) in the same frame, ``stamps_s``
    their ROS times). Returns {name: path}.

    A map is (xyz (N,3), intensity (N,)) arrays, or ``MapParts`` (as ``RunResult.corner_parts``,
    or moved into the output frame), written part by part.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    poses = np.asarray(keyframe_poses, dtype=np.float64).reshape(-1, 4, 4)
    corner, surf = (MapParts.of_arrays(*m) if isinstance(m, tuple) else m for m in (corner_map, surf_map))
    paths = {
        CORNER_MAP_FILE: _save_xyzi_parts(out_dir / CORNER_MAP_FILE, corner, xyz_type),
        SURF_MAP_FILE: _save_xyzi_parts(out_dir / SURF_MAP_FILE, surf, xyz_type),
    }
    paths[GLOBAL_MAP_FILE] = _save_joined_pcds(
        out_dir / GLOBAL_MAP_FILE, [(paths[CORNER_MAP_FILE], len(corner)), (paths[SURF_MAP_FILE], len(surf))], xyz_type
    )
    paths |= {
        TRAJECTORY_PCD_FILE: write_trajectory_pcd(out_dir / TRAJECTORY_PCD_FILE, poses[:, :3, 3], xyz_type),
        TRANSFORMATIONS_PCD_FILE: write_transformations_pcd(
            out_dir / TRANSFORMATIONS_PCD_FILE,
            poses[:, :3, 3],
            np.arange(len(poses), dtype=np.float32),
            geometry.rpy_from_rotations(poses[:, :3, :3]),
            np.asarray(stamps_s, dtype=np.float64),
            xyz_type,
        ),
    }
    return paths


def write_las(
    path: str | os.PathLike, xyz: np.ndarray, intensity: np.ndarray, crs, *, compress: bool, scale_m: float = 0.001
) -> Path:
    """LAS 1.4 (point format 6; LAZ when ``compress``) with x/y/z stored as integers of
    ``scale_m`` about an offset (the whole metre below the smallest coordinate), and ``crs``
    (a pyproj CRS) as WKT in the header. Intensity is rounded and clipped to LAS's 0..65535."""
    import laspy  # loaded only when a georeferenced map is written

    path = Path(path)
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.scales = np.full(3, scale_m)
    header.offsets = np.floor(xyz.min(axis=0)) if len(xyz) else np.zeros(3)
    header.add_crs(crs)
    las = laspy.LasData(header)
    las.x, las.y, las.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    las.intensity = np.clip(np.rint(np.asarray(intensity, dtype=np.float64).reshape(-1)), 0, 65535).astype(np.uint16)
    tmp = _temp_path(path)
    try:
        with open(tmp, "wb") as f:
            las.write(f, do_compress=compress)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def write_json(path: str | os.PathLike, content: dict) -> Path:
    """Any JSON result (georef.json, trajectory.geojson), atomically."""
    path = Path(path)
    _write_text_atomic(path, json.dumps(_json_safe(content), indent=1, allow_nan=False) + "\n")
    return path


def write_scans(
    scans_dir: str | os.PathLike,
    keyframe_poses: np.ndarray,
    scans: Iterable[tuple[np.ndarray, np.ndarray]],
    *,
    transform=None,
    xyz_type: type = np.float32,
) -> list[Path]:
    """SC-LIO-SAM's Scans/: each keyframe's deskewed scan (``scans``: (xyz LiDAR frame,
    intensity) per keyframe, taken one at a time) in the map frame (``keyframe_poses``
    T_map_lidar), then through ``transform`` (map-frame points -> output frame) when given."""
    scans_dir = Path(scans_dir)
    scans_dir.mkdir(parents=True, exist_ok=True)
    poses = np.asarray(keyframe_poses, dtype=np.float64).reshape(-1, 4, 4)
    move = transform if transform is not None else (lambda xyz: xyz)
    paths = []
    for k, (T, (xyz, inten)) in enumerate(zip(poses, scans)):
        paths.append(write_pcd_xyzi(scans_dir / f"{k:06d}.pcd", move(geometry.transform(T, xyz)), inten, xyz_type))
    if len(paths) != len(poses):
        raise ValueError(f"{len(poses)} poses but {len(paths)} scans")
    return paths


# ---------------------------------------------------------------------------------------------
# Trajectories
# ---------------------------------------------------------------------------------------------
def _stamp_text(stamp_ns: int) -> str:
    stamp_ns = int(stamp_ns)
    sign = "-" if stamp_ns < 0 else ""
    s, ns = divmod(abs(stamp_ns), 1_000_000_000)
    return f"{sign}{s}.{ns:09d}"


def _se3_texts(poses: np.ndarray) -> list[str]:
    """ "x y z qx qy qz qw" per pose (N,4,4); one rotation conversion for all of them."""
    if len(poses) == 0:
        return []
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    rows = np.hstack([poses[:, :3, 3], geometry.quat_from_matrix(poses[:, :3, :3])])
    return [" ".join(f"{v:.9f}" for v in row) for row in rows]


def write_tum(path: str | os.PathLike, stamps_ns: np.ndarray, poses: np.ndarray) -> Path:
    """TUM file "t x y z qx qy qz qw"; t in seconds with all nine decimals of the stamp."""
    path = Path(path)
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    stamps = np.asarray(stamps_ns).reshape(-1)
    if len(stamps) != len(poses):
        raise ValueError(f"{len(stamps)} stamps for {len(poses)} poses")
    lines = [f"{_stamp_text(stamp)} {text}\n" for stamp, text in zip(stamps, _se3_texts(poses))]
    _write_text_atomic(path, "".join(lines))
    return path


def write_kitti(path: str | os.PathLike, poses: np.ndarray) -> Path:
    """KITTI odometry format: the top 3x4 of each pose, row-major, 12 numbers per line."""
    path = Path(path)
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    rows = poses[:, :3, :].reshape(-1, 12)
    _write_text_atomic(path, "".join(" ".join(f"{v:.9e}" for v in r) + "\n" for r in rows))
    return path


# g2o's EDGE_SE3:QUAT error is (translation, quaternion vector part) and the vector part of
# a small rotation is half its rotation vector. Our information matrices are in GTSAM's Pose3
# tangent order (rotation vector first, then translation). Mapping x_gtsam = (theta, t) to
# y_g2o = (t, theta / 2) is y = M x, so Omega_g2o = M^-T Omega_gtsam M^-1.
_M_INV_GTSAM_FROM_G2O = np.block([[np.zeros((3, 3)), 2.0 * np.eye(3)], [np.eye(3), np.zeros((3, 3))]])
_UPPER = np.triu_indices(6)


def information_to_g2o(information_gtsam: np.ndarray) -> np.ndarray:
    """6x6 information in GTSAM order (rot [rad], trans [m]) -> g2o order (trans, quat vec)."""
    M_inv = _M_INV_GTSAM_FROM_G2O
    return M_inv.T @ np.asarray(information_gtsam, dtype=np.float64) @ M_inv


def write_g2o(
    path: str | os.PathLike, poses: np.ndarray, edges: Sequence[tuple[int, int, np.ndarray, np.ndarray]]
) -> Path:
    """Pose graph in g2o's text format (VERTEX_SE3:QUAT, EDGE_SE3:QUAT).

    ``edges`` are (i, j, T_i_j, information) with T_i_j = T_map_i^-1 T_map_j and the 6x6
    information in GTSAM's order (rotation first, radians; then translation, metres).
    """
    path = Path(path)
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)

    edges = list(edges)
    vertex_text = _se3_texts(poses)
    edge_text = _se3_texts(np.array([np.asarray(T_i_j, dtype=np.float64) for _, _, T_i_j, _ in edges]))
    lines = [f"VERTEX_SE3:QUAT {k} {text}\n" for k, text in enumerate(vertex_text)]
    for (i, j, _, information), text in zip(edges, edge_text):
        info = information_to_g2o(information)
        info = 0.5 * (info + info.T)
        upper = " ".join(f"{v:.9g}" for v in info[_UPPER])
        lines.append(f"EDGE_SE3:QUAT {int(i)} {int(j)} {text} {upper}\n")
    if len(poses):
        lines.append("FIX 0\n")
    _write_text_atomic(path, "".join(lines))
    return path


# ---------------------------------------------------------------------------------------------
# Report
# ---------------------------------------------------------------------------------------------
def _json_safe(value: Any) -> Any:
    """numpy arrays/scalars -> lists/numbers; NaN and inf -> None (strict JSON has neither)."""
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return _json_safe(value.tolist())
    if isinstance(value, np.generic):
        return _json_safe(value.item())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, Path):
        return str(value)
    return value


def write_report(path: str | os.PathLike, report: dict) -> Path:
    """The run report as JSON, written atomically (temp file + os.replace)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _write_text_atomic(path, json.dumps(_json_safe(report), indent=2, allow_nan=False) + "\n")
    return path


GPS_FIXES_HEADER = "stamp_s,east_m,north_m,up_m,x_map_m,y_map_m,z_map_m,status"


def write_gps_fixes(path: Path, stamps_s, enu: np.ndarray, xyz_map: np.ndarray | None, status) -> None:
    """The GPS fixes as CSV (GPS_FIXES_HEADER), in time order; the map columns are empty
    when the run never aligned the GPS to the map."""
    import csv

    order = np.argsort(np.asarray(stamps_s, dtype=float), kind="stable")
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(GPS_FIXES_HEADER.split(","))
        for k in order:
            in_map = [f"{v:.4f}" for v in xyz_map[k]] if xyz_map is not None else ["", "", ""]
            w.writerow([f"{stamps_s[k]:.9f}", *(f"{v:.4f}" for v in enu[k]), *in_map, status[k]])


def read_gps_fixes(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """gps_fixes.csv as (enu (N,3), xyz_map (N,3) NaN where absent, accepted (N,) bool);
    ValueError when it is not such a file."""
    import csv

    with open(path, newline="", encoding="utf-8") as f:
        rows = list(csv.reader(f))
    if not rows or ",".join(rows[0]) != GPS_FIXES_HEADER or any(len(r) != 8 for r in rows[1:]):
        raise ValueError(f"not a {GPS_FIXES_FILE} written by lio run")
    enu = np.array([[float(v) for v in r[1:4]] for r in rows[1:]]).reshape(-1, 3)
    xyz = np.array([[float(v) if v else np.nan for v in r[4:7]] for r in rows[1:]]).reshape(-1, 3)
    accepted = np.array([r[7] == "accepted" for r in rows[1:]], dtype=bool)
    return enu, xyz, accepted
