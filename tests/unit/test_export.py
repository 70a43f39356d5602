"""Result files: PCD layouts PCL reads, exact TUM stamps, KITTI and g2o text, the output folder."""

from __future__ import annotations

import json
import tracemalloc
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
from evo.core import transformations as tf
from pypcd4 import PointCloud

from lio import geometry
from lio.mapping.keyframes import assemble_map
from lio.output import writers
from lio.output.writers import MapParts


def _header(path: Path) -> dict[str, str]:
    header = {}
    with open(path, "rb") as f:
        for raw in f:
            key, _, value = raw.decode("ascii").strip().partition(" ")
            header[key] = value
            if key == "DATA":
                break
    return header


def _random_poses(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    poses = np.zeros((n, 4, 4))
    for k in range(n):
        q = rng.normal(size=4)
        poses[k] = tf.quaternion_matrix(q / np.linalg.norm(q))
        poses[k, :3, 3] = rng.uniform(-100, 100, 3)
    return poses


def _rot_z(yaw: float) -> np.ndarray:
    T = np.eye(4)
    T[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    return T


# ---- PCD ------------------------------------------------------------------------------------
def test_xyzi_pcd_header_and_values(tmp_path):
    rng = np.random.default_rng(1)
    xyz = rng.uniform(-50, 50, (1000, 3))
    intensity = rng.uniform(0, 255, 1000).astype(np.float32)
    path = writers.write_pcd_xyzi(tmp_path / "cloud.pcd", xyz, intensity)

    h = _header(path)
    assert h["FIELDS"] == "x y z intensity"
    assert h["SIZE"] == "4 4 4 4"
    assert h["TYPE"] == "F F F F"
    assert h["COUNT"] == "1 1 1 1"
    assert h["WIDTH"] == "1000" and h["HEIGHT"] == "1" and h["POINTS"] == "1000"
    assert h["DATA"] == "binary"

    pc = PointCloud.from_path(path)
    assert pc.fields == ("x", "y", "z", "intensity")
    assert all(np.dtype(t) == np.float32 for t in pc.types)
    np.testing.assert_allclose(pc.numpy(("x", "y", "z")), xyz.astype(np.float32), atol=0)
    np.testing.assert_array_equal(pc.numpy(("intensity",))[:, 0], intensity)

    o3d_pc = o3d.t.io.read_point_cloud(str(path))
    np.testing.assert_allclose(o3d_pc.point.positions.numpy(), xyz.astype(np.float32), atol=0)
    np.testing.assert_array_equal(o3d_pc.point.intensity.numpy()[:, 0], intensity)


def test_empty_cloud_is_a_valid_pcd(tmp_path):
    path = writers.write_pcd_xyzi(tmp_path / "empty.pcd", np.zeros((0, 3)), np.zeros(0))
    h = _header(path)
    # PCL's reader accepts WIDTH 0 x HEIGHT 1 == POINTS 0 and warns "No points to read".
    assert (h["WIDTH"], h["HEIGHT"], h["POINTS"], h["DATA"]) == ("0", "1", "0", "binary")
    assert h["FIELDS"] == "x y z intensity"
    assert path.read_bytes().endswith(b"DATA binary\n")  # header only, no payload
    pc = PointCloud.from_path(path)
    assert pc.points == 0 and pc.fields == ("x", "y", "z", "intensity")
    # Open3D refuses any PCD with POINTS 0 ("PCD has no data") and hands back an empty cloud.
    assert o3d.t.io.read_point_cloud(str(path)).is_empty()


def test_transformations_pcd_keeps_time_as_float64(tmp_path):
    n = 5
    xyz = np.arange(3 * n, dtype=float).reshape(n, 3)
    rpy = np.linspace(-1, 1, 3 * n).reshape(n, 3)
    time_s = 1700000000.123456 + 0.1 * np.arange(n)
    path = writers.write_transformations_pcd(tmp_path / "t.pcd", xyz, np.arange(n), rpy, time_s)
    h = _header(path)
    assert h["FIELDS"] == "x y z intensity roll pitch yaw time"
    assert h["SIZE"] == "4 4 4 4 4 4 4 8"
    assert h["TYPE"] == "F F F F F F F F"
    assert h["DATA"] == "binary"
    data = PointCloud.from_path(path).pc_data
    assert data.dtype["time"] == np.float64 and data.dtype["roll"] == np.float32
    np.testing.assert_array_equal(data["time"], time_s)  # float32 would lose ~100 s here
    np.testing.assert_array_equal(data["intensity"], np.arange(n))
    np.testing.assert_allclose(data["yaw"], rpy[:, 2], atol=1e-7)
    o3d_pc = o3d.t.io.read_point_cloud(str(path))
    np.testing.assert_array_equal(o3d_pc.point.time.numpy()[:, 0], time_s)


def test_rpy_matches_zyx_convention():
    roll, pitch, yaw = 0.3, -0.4, 2.5
    R = tf.rotation_matrix(yaw, [0, 0, 1]) @ tf.rotation_matrix(pitch, [0, 1, 0]) @ tf.rotation_matrix(roll, [1, 0, 0])
    np.testing.assert_allclose(geometry.rpy_from_rotations(R[:3, :3])[0], [roll, pitch, yaw], atol=1e-12)


def test_map_files_transform_voxelise_and_keep_intensity(tmp_path):
    poses = np.stack([np.eye(4), _rot_z(np.pi / 2)])
    poses[1, :3, 3] = [10.0, 0.0, 0.0]
    corner = [np.array([[1.0, 0.0, 0.0]]), np.array([[1.0, 0.0, 0.0]])]
    corner_i = [np.array([5.0]), np.array([7.0])]
    # Two points 1 cm apart share a 0.5 m voxel; a third is far away.
    surf = [np.array([[0.1, 0.1, 0.1], [0.11, 0.1, 0.1]]), np.array([[3.0, 3.0, 0.2]])]
    surf_i = [np.array([10.0, 20.0]), np.array([1.0])]
    stamps_s = np.array([1700000000.0, 1700000001.5])

    paths = writers.write_map_files(
        tmp_path, poses, stamps_s, assemble_map(poses, corner, corner_i, 0.5), assemble_map(poses, surf, surf_i, 0.5)
    )
    assert set(paths) == {"GlobalMap.pcd", "CornerMap.pcd", "SurfMap.pcd", "trajectory.pcd", "transformations.pcd"}
    assert all(name in writers.RESULT_FILES for name in paths)

    corner_pc = PointCloud.from_path(paths["CornerMap.pcd"]).numpy()
    order = np.argsort(corner_pc[:, 3])
    # Keyframe 1 is rotated 90 deg about z and 10 m along x: (1,0,0) -> (10,1,0).
    np.testing.assert_allclose(corner_pc[order], [[1, 0, 0, 5], [10, 1, 0, 7]], atol=1e-6)

    surf_pc = PointCloud.from_path(paths["SurfMap.pcd"]).numpy()
    assert len(surf_pc) == 2
    merged = surf_pc[np.argmin(surf_pc[:, 0])]
    np.testing.assert_allclose(merged, [0.105, 0.1, 0.1, 15.0], atol=1e-6)

    global_pc = PointCloud.from_path(paths["GlobalMap.pcd"]).numpy()
    assert len(global_pc) == 4
    assert _header(paths["GlobalMap.pcd"])["FIELDS"] == "x y z intensity"

    traj = PointCloud.from_path(paths["trajectory.pcd"]).numpy()
    np.testing.assert_allclose(traj, [[0, 0, 0, 0], [10, 0, 0, 1]], atol=1e-6)
    tr = PointCloud.from_path(paths["transformations.pcd"]).pc_data
    np.testing.assert_allclose(tr["yaw"], [0.0, np.pi / 2], atol=1e-6)
    np.testing.assert_array_equal(tr["time"], stamps_s)


def test_map_without_resolution_keeps_every_point(tmp_path):
    poses = np.stack([np.eye(4)] * 3)
    clouds = [np.random.default_rng(k).uniform(0, 0.01, (50, 3)) for k in range(3)]
    inten = [np.full(50, k, dtype=np.float32) for k in range(3)]
    paths = writers.write_map_files(
        tmp_path, poses, np.arange(3.0), assemble_map(poses, clouds, inten, 0.0), assemble_map(poses, clouds, inten)
    )
    assert PointCloud.from_path(paths["GlobalMap.pcd"]).points == 300
    assert PointCloud.from_path(paths["CornerMap.pcd"]).points == 150


def test_scans_are_written_in_map_frame(tmp_path):
    poses = np.stack([np.eye(4), np.eye(4)])
    poses[1, :3, 3] = [0.0, 5.0, 0.0]
    scans = [(np.array([[1.0, 2.0, 3.0]]), np.array([1.0])), (np.array([[1.0, 2.0, 3.0]]), np.array([2.0]))]
    paths = writers.write_scans(tmp_path / "Scans", poses, iter(scans))
    assert [p.name for p in paths] == ["000000.pcd", "000001.pcd"]
    np.testing.assert_allclose(PointCloud.from_path(paths[1]).numpy(), [[1, 7, 3, 2]])
    with pytest.raises(ValueError, match="2 poses but 1 scans"):
        writers.write_scans(tmp_path / "Scans2", poses, iter(scans[:1]))


# ---- trajectories ---------------------------------------------------------------------------
def test_tum_round_trip_keeps_nanoseconds(tmp_path):
    stamps_ns = np.array([5, 1700000000_000000001, 1700000000_123456789, 1700000001_999999999], dtype=np.int64)
    poses = _random_poses(4)
    path = writers.write_tum(tmp_path / "t.tum", stamps_ns, poses)
    first = path.read_text().splitlines()[2].split()
    assert first[0] == "1700000000.123456789"
    assert path.read_text().splitlines()[0].split()[0] == "0.000000005"
    assert len(first) == 8
    q = np.array(first[4:], dtype=float)
    assert q[3] >= 0 and abs(np.linalg.norm(q) - 1.0) < 1e-8  # qx qy qz qw, w last

    stamps_back, poses_back = writers.read_tum(path)
    np.testing.assert_array_equal(stamps_back, stamps_ns)
    np.testing.assert_allclose(poses_back, poses, atol=1e-8)
    # The quaternions are scipy's (x, y, z, w), with the sign that makes w >= 0.
    from scipy.spatial.transform import Rotation

    expected = Rotation.from_matrix(poses[:, :3, :3]).as_quat()
    expected *= np.where(expected[:, 3:] < 0, -1.0, 1.0)
    written = np.array([line.split()[4:] for line in path.read_text().splitlines()], dtype=float)
    np.testing.assert_allclose(written, expected, atol=2e-9)


def test_kitti_rows_are_3x4_row_major(tmp_path):
    poses = _random_poses(3, seed=2)
    path = writers.write_kitti(tmp_path / "k.txt", poses)
    rows = np.loadtxt(path)
    assert rows.shape == (3, 12)
    np.testing.assert_allclose(rows.reshape(3, 3, 4), poses[:, :3, :], rtol=1e-9, atol=1e-9)


def test_g2o_lines_quaternions_and_information(tmp_path):
    poses = _random_poses(4, seed=3)
    T01 = np.linalg.inv(poses[0]) @ poses[1]
    # GTSAM order: rotation sigma 0.1 rad, translation sigma 0.2 m.
    info = np.diag([100.0, 100.0, 100.0, 25.0, 25.0, 25.0])
    edges = [
        (0, 1, T01, info),
        (1, 2, np.linalg.inv(poses[1]) @ poses[2], info),
        (3, 0, np.linalg.inv(poses[3]) @ poses[0], info),
    ]
    path = writers.write_g2o(tmp_path / "g.g2o", poses, edges)
    lines = [line.split() for line in path.read_text().splitlines()]
    vertices = [v for v in lines if v[0] == "VERTEX_SE3:QUAT"]
    edge_lines = [e for e in lines if e[0] == "EDGE_SE3:QUAT"]
    assert len(vertices) == 4 and len(edge_lines) == 3
    for v in vertices:
        assert len(v) == 9
        assert abs(np.linalg.norm(np.array(v[5:9], dtype=float)) - 1.0) < 1e-8
    e = edge_lines[0]
    assert len(e) == 3 + 7 + 21 and (e[1], e[2]) == ("0", "1")
    np.testing.assert_allclose(np.array(e[3:6], dtype=float), T01[:3, 3], atol=1e-8)
    q = np.array(e[6:10], dtype=float)
    T = tf.quaternion_matrix([q[3], *q[:3]])
    np.testing.assert_allclose(T[:3, :3], T01[:3, :3], atol=1e-8)
    upper = np.array(e[10:], dtype=float)
    full = np.zeros((6, 6))
    full[np.triu_indices(6)] = upper
    # g2o: translation first; rotation in quaternion-vector units (theta / 2) -> 4x information.
    np.testing.assert_allclose(np.diag(full), [25, 25, 25, 400, 400, 400])
    assert np.count_nonzero(full - np.diag(np.diag(full))) == 0


def test_g2o_information_maps_cross_terms():
    rng = np.random.default_rng(5)
    A = rng.normal(size=(6, 6))
    info_gtsam = A @ A.T + np.eye(6)
    info_g2o = writers.information_to_g2o(info_gtsam)
    # The same small error must cost the same in both parameterisations.
    theta, t = rng.normal(size=3) * 1e-3, rng.normal(size=3) * 1e-2
    x = np.r_[theta, t]
    y = np.r_[t, theta / 2]
    assert x @ info_gtsam @ x == pytest.approx(y @ info_g2o @ y, rel=1e-12)


# ---- report ---------------------------------------------------------------------------------
def test_report_is_numpy_safe_json(tmp_path):
    report = {
        "ate": np.float64(0.25),
        "n": np.int64(3),
        "xyz": np.arange(3.0),
        "nested": {"bad": float("nan"), "flag": np.bool_(True)},
        "path": tmp_path,
    }
    path = writers.write_report(tmp_path / "report.json", report)
    loaded = json.loads(path.read_text())
    assert loaded == {
        "ate": 0.25,
        "n": 3,
        "xyz": [0.0, 1.0, 2.0],
        "nested": {"bad": None, "flag": True},
        "path": str(tmp_path),
    }
    assert [p.name for p in tmp_path.iterdir()] == ["report.json"]  # no temp file left


def test_g2o_file_loads_in_gtsam(tmp_path):
    import gtsam

    poses = _random_poses(3, seed=4)
    info = np.diag([100.0, 100.0, 100.0, 25.0, 25.0, 25.0])
    edges = [(k, k + 1, np.linalg.inv(poses[k]) @ poses[k + 1], info) for k in range(2)]
    path = writers.write_g2o(tmp_path / "g.g2o", poses, edges)
    graph, initial = gtsam.readG2o(str(path), True)
    assert graph.size() == 2 and initial.size() == 3
    np.testing.assert_allclose(initial.atPose3(2).matrix(), poses[2], atol=1e-8)
    factor = graph.at(0)
    np.testing.assert_allclose(factor.measured().matrix(), edges[0][2], atol=1e-8)
    # GTSAM reads g2o's translation block as is: sigma 0.2 m comes back.
    np.testing.assert_allclose(factor.noiseModel().sigmas()[3:], 0.2, rtol=1e-9)


def test_map_files_of_a_run_without_keyframes(tmp_path):
    empty = assemble_map(np.zeros((0, 4, 4)), [], [], 0.4)
    paths = writers.write_map_files(tmp_path, np.zeros((0, 4, 4)), np.zeros(0), empty, empty)
    for path in paths.values():
        assert _header(path)["POINTS"] == "0"
    assert _header(paths["transformations.pcd"])["TYPE"] == "F F F F F F F F"


def _parts_map(n_keyframes: int, n_points: int, seed: int) -> tuple[MapParts, tuple[np.ndarray, np.ndarray]]:
    """A map as one part per keyframe (as a run's), and the same points as whole arrays."""
    rng = np.random.default_rng(seed)
    poses = _random_poses(n_keyframes, seed)
    clouds = [rng.normal(0, 20, (n_points, 3)).astype(np.float32) for _ in range(n_keyframes)]
    inten = [rng.uniform(0, 255, n_points).astype(np.float32) for _ in range(n_keyframes)]

    def make():
        for T, c, i in zip(poses, clouds, inten):
            yield geometry.transform(T, c).astype(np.float32), i

    return MapParts(n_keyframes * n_points, make), assemble_map(poses, clouds, inten)


@pytest.mark.parametrize("xyz_type", [np.float32, np.float64])
def test_map_files_written_part_by_part_are_the_whole_maps_files(tmp_path, xyz_type):
    corner_parts, corner = _parts_map(4, 30, 1)
    surf_parts, surf = _parts_map(4, 70, 2)
    poses, stamps = _random_poses(4, 3), np.arange(4.0)
    by_parts = writers.write_map_files(tmp_path / "parts", poses, stamps, corner_parts, surf_parts, xyz_type)
    whole = writers.write_map_files(tmp_path / "whole", poses, stamps, corner, surf, xyz_type)
    for name in (writers.CORNER_MAP_FILE, writers.SURF_MAP_FILE, writers.GLOBAL_MAP_FILE):
        assert by_parts[name].read_bytes() == whole[name].read_bytes()
    # and pypcd4's own file of the same points, to the byte
    xyz, inten = np.concatenate([corner[0], surf[0]]), np.concatenate([corner[1], surf[1]])
    writers.write_pcd_xyzi(tmp_path / "pypcd4.pcd", xyz, inten, xyz_type)
    assert (tmp_path / "pypcd4.pcd").read_bytes() == by_parts[writers.GLOBAL_MAP_FILE].read_bytes()
    glob = PointCloud.from_path(by_parts[writers.GLOBAL_MAP_FILE]).numpy()
    np.testing.assert_array_equal(glob[:, :3], xyz.astype(xyz_type))


def test_map_files_are_written_without_holding_the_whole_map(tmp_path):
    """40 keyframes of 20,000 points: 12.8 MB of map, never all in memory at once."""
    parts, _ = _parts_map(40, 20_000, 4)
    map_bytes = len(parts) * 16
    tracemalloc.start()
    try:
        writers.write_map_files(tmp_path, np.tile(np.eye(4), (40, 1, 1)), np.arange(40.0), parts, parts)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < map_bytes / 4, f"peak {peak / 1e6:.1f} MB while writing a {map_bytes / 1e6:.1f} MB map"
    assert PointCloud.from_path(tmp_path / writers.GLOBAL_MAP_FILE).points == 2 * len(parts)


def test_map_parts_that_do_not_hold_their_count_fail_and_leave_no_file(tmp_path):
    parts, _ = _parts_map(3, 10, 5)
    short = MapParts(len(parts) + 1, parts.__iter__)
    with pytest.raises(ValueError, match="31 expected"):
        writers.write_map_files(tmp_path, np.zeros((0, 4, 4)), np.zeros(0), short, parts)
    assert sorted(p.name for p in tmp_path.iterdir()) == []
