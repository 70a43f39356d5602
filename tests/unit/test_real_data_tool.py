"""tools/real_data.py: the config it writes beside converted KITTI scans, and its agreement with
configs/kitti.yaml (the same HDL-64E)."""

from __future__ import annotations

from pathlib import Path

import yaml

from tools.real_data import KITTI_CONFIG, refresh_config

REPO = Path(__file__).resolve().parents[2]


def test_a_config_from_an_older_version_is_rewritten_and_the_old_one_kept(tmp_path):
    old = KITTI_CONFIG.replace("downsample_rate: 4", "downsample_rate: 2")
    assert old != KITTI_CONFIG
    (tmp_path / "config.yaml").write_text(old)
    assert refresh_config(tmp_path)
    assert (tmp_path / "config.yaml").read_text() == KITTI_CONFIG
    assert (tmp_path / "config.yaml.old").read_text() == old


def test_an_earlier_kept_config_is_not_overwritten(tmp_path):
    (tmp_path / "config.yaml.old").write_text("first\n")
    (tmp_path / "config.yaml").write_text("second\n")
    assert refresh_config(tmp_path)
    assert (tmp_path / "config.yaml.old").read_text() == "first\n"
    assert (tmp_path / "config.yaml.old.1").read_text() == "second\n"
    assert (tmp_path / "config.yaml").read_text() == KITTI_CONFIG


def test_a_current_config_is_left_alone(tmp_path):
    path = tmp_path / "config.yaml"
    path.write_text(KITTI_CONFIG)
    before = path.stat().st_mtime_ns
    assert not refresh_config(tmp_path)
    assert path.stat().st_mtime_ns == before
    assert not (tmp_path / "config.yaml.old").exists()


def test_a_missing_config_is_written(tmp_path):
    assert refresh_config(tmp_path)
    assert (tmp_path / "config.yaml").read_text() == KITTI_CONFIG


def test_the_converted_scans_config_has_kitti_yamls_sensor():
    ours = yaml.safe_load(KITTI_CONFIG)["sensor"]
    kitti = yaml.safe_load((REPO / "configs" / "kitti.yaml").read_text())["sensor"]
    for key in ("n_scan", "horizon_scan", "downsample_rate", "vertical_fov_deg", "min_range_m", "max_range_m"):
        assert ours[key] == kitti[key], key
