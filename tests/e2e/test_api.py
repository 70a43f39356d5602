"""The Python API: ``from lio import Pipeline, load_config`` gives the same poses as ``lio run``."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lio.commands.cli import main
from lio.output.writers import read_tum

DURATION_S = 8.0  # of the 12 s drive: three runs stay fast


@pytest.fixture(scope="module")
def cli_poses(drive_bag, tmp_path_factory):
    out = tmp_path_factory.mktemp("api") / "cli"
    rc = main(
        [
            "run",
            str(drive_bag.bag_path),
            "--config",
            str(drive_bag.config_yaml),
            "--out",
            str(out),
            "--duration",
            str(DURATION_S),
            "--quiet",
            "--no-plots",
        ]
    )
    assert rc == 0
    return read_tum(out / "poses.tum")


def _assert_same_poses(stamps_a, poses_a, stamps_b, poses_b):
    np.testing.assert_array_equal(stamps_a, stamps_b)
    # poses.tum prints 9 decimals of metres and of the quaternion
    np.testing.assert_allclose(poses_a[:, :3, 3], poses_b[:, :3, 3], atol=2e-9)
    dR = Rotation.from_matrix(np.einsum("kji,kjl->kil", poses_a[:, :3, :3], poses_b[:, :3, :3]))
    assert np.max(dR.magnitude()) < 1e-7


def test_public_names():
    import lio

    for name in ("Pipeline", "RunResult", "Config", "load_config", "LioError"):
        assert hasattr(lio, name)
    with pytest.raises(AttributeError):
        lio.NoSuchThing  # noqa: B018


def test_run_without_out_dir_returns_poses(drive_bag, cli_poses):
    from lio import Pipeline, load_config

    cfg, _ = load_config(drive_bag.config_yaml)
    result = Pipeline(cfg).run(drive_bag.bag_path, duration_s=DURATION_S)
    assert result.out_dir is None and result.files == {}
    assert result.poses.shape == (len(result.stamps_ns), 4, 4) and len(result.stamps_ns) > 20
    assert result.stamps_ns.dtype == np.int64
    assert len(result.keyframe_poses) == result.report["keyframes"] >= 5
    np.testing.assert_allclose(result.poses[:, 3], np.tile([0, 0, 0, 1.0], (len(result.poses), 1)))
    _assert_same_poses(result.stamps_ns, result.poses, *cli_poses)


def test_run_with_out_dir_matches_cli_files(drive_bag, cli_poses, tmp_path):
    from lio import Pipeline, load_config

    cfg, _ = load_config(drive_bag.config_yaml)
    result = Pipeline(cfg).run(drive_bag.bag_path, tmp_path / "api", duration_s=DURATION_S, write_plots=False)
    assert result.out_dir == tmp_path / "api"
    assert (tmp_path / "api" / "poses.tum").is_file() and (tmp_path / "api" / "GlobalMap.pcd").is_file()
    _assert_same_poses(result.stamps_ns, result.poses, *cli_poses)
    _assert_same_poses(*read_tum(tmp_path / "api" / "poses.tum"), *cli_poses)
    # The maps it returns are the maps it wrote.
    import open3d as o3d

    for name, (xyz, intensity) in (
        ("GlobalMap", result.global_map),
        ("CornerMap", result.corner_map),
        ("SurfMap", result.surf_map),
    ):
        pcd = o3d.t.io.read_point_cloud(str(tmp_path / "api" / f"{name}.pcd"))
        assert len(xyz) == len(intensity) == len(pcd.point.positions) > 100, name
        np.testing.assert_allclose(np.sort(xyz[:, 2]), np.sort(pcd.point.positions.numpy()[:, 2]), atol=1e-4)


def test_a_full_disk_for_the_feature_archive_keeps_features_in_memory(drive_bag, cli_poses, tmp_path, monkeypatch):
    """The keyframe features' temporary file (lio.mapping.keyframes.FeatureArchive) cannot be written:
    the run goes on with them in memory, maps the same, and says so in report.json."""
    from lio import Pipeline, load_config

    def full_disk(*args):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr("lio.mapping.keyframes.os.pwrite", full_disk)
    cfg, _ = load_config(drive_bag.config_yaml)
    result = Pipeline(cfg).run(drive_bag.bag_path, tmp_path / "full", duration_s=DURATION_S, write_plots=False)
    _assert_same_poses(result.stamps_ns, result.poses, *cli_poses)
    report = json.loads((tmp_path / "full" / "report.json").read_text())
    assert any("kept in memory from keyframe 0 on" in w and "No space left" in w for w in report["warnings"])
    assert len(result.global_map[0]) > 100


def test_pipeline_errors_are_lio_errors(tmp_path):
    from lio import LioError, Pipeline

    with pytest.raises(LioError, match="does not exist"):
        Pipeline().run(tmp_path / "missing.bag")


def test_only_lio_is_installed_at_the_top_level(tmp_path):
    """`pip install` puts one name into site-packages: features/, factors/, loop/ and the
    simulator are lio.features, lio.factors, lio.loop and lio.sim; the benchmarks are not installed."""
    import subprocess
    import sys

    probe = (
        "import importlib.util as u; import lio.features, lio.factors, lio.loop, lio.sim; "
        "print([n for n in ('features', 'factors', 'loop', 'tools') if u.find_spec(n) is not None])"
    )
    out = subprocess.run([sys.executable, "-c", probe], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


def test_points_the_robust_gate_rejects_stay_out_of_the_keyframes(drive_bag, monkeypatch):
    """Each mapped scan reaches the map without the points its registration took for things
    that moved (RegistrationResult.outlier_*), and only without those."""
    from lio import Pipeline, load_config
    from lio.mapping.optimization import MapOptimizer

    registered, added = {}, []
    register, add_scan = MapOptimizer.register, MapOptimizer.add_scan

    def spy_register(self, info, local_map, guess, robust=True):
        res = register(self, info, local_map, guess, robust=robust)
        registered[info.stamp_ns] = (info, res)  # the last registration of a scan is the one kept
        return res

    def spy_add_scan(self, info, T):
        added.append(info)
        return add_scan(self, info, T)

    monkeypatch.setattr(MapOptimizer, "register", spy_register)
    monkeypatch.setattr(MapOptimizer, "add_scan", spy_add_scan)
    cfg, _ = load_config(drive_bag.config_yaml)
    Pipeline(cfg).run(drive_bag.bag_path, duration_s=DURATION_S)
    dropped = 0
    for info in added[1:]:  # the first scan is not registered
        before, res = registered[info.stamp_ns]
        out = np.zeros(0, dtype=int) if res.outlier_surf is None else res.outlier_surf  # None: gate off
        keep = np.setdiff1d(np.arange(len(before.surf_xyz)), out)
        np.testing.assert_array_equal(info.surf_xyz, before.surf_xyz[keep])
        dropped += len(out)
    assert len(added) > 20 and dropped > 0
