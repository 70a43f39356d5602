"""Config: native YAML, LIO-SAM's params.yaml unchanged, and errors caught before processing."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lio.config import LIOSAM_KEYS, Config, from_dict, load_config
from lio.errors import ConfigError

DATA = Path(__file__).parents[1] / "data"
CONFIGS = Path(__file__).parents[2] / "configs"


def test_liosam_params_are_read_with_liosam_meaning():
    cfg, notes = load_config(DATA / "liosam_params.yaml")
    assert cfg.topics.pointcloud == "points_raw"
    assert cfg.topics.gps == "odometry/gpsz"
    assert cfg.sensor.n_scan == 16 and cfg.sensor.horizon_scan == 1800
    np.testing.assert_allclose(cfg.imu.R_lidar_imu, [[-1, 0, 0], [0, 1, 0], [0, 0, -1]])
    np.testing.assert_allclose(cfg.imu.R_rpy, [[0, 1, 0], [-1, 0, 0], [0, 0, 1]])
    assert cfg.imu.use_heading_init is True
    assert cfg.mapping.z_tolerance_m == 1000
    assert cfg.mapping.process_interval_s == pytest.approx(0.15)
    assert cfg.loop.fitness_score == pytest.approx(0.3)
    assert cfg.loop.search_num == 25
    assert cfg.mapping.threads == min(4, os.cpu_count() or 1)  # clamped to the machine, with a note
    assert any("navsat" in n for n in notes)
    assert any("savePCDDirectory" in n for n in notes)


def test_every_liosam_key_maps_to_a_real_field():
    cfg = Config()
    for key, target in LIOSAM_KEYS.items():
        if target is None:
            continue
        section, field = target
        assert hasattr(getattr(cfg, section), field), key


def test_ros2_liosam_params_block(tmp_path):
    params = yaml.safe_load((DATA / "liosam_params.yaml").read_text())["lio_sam"]
    params["N_SCAN"] = 32
    p = tmp_path / "ros2.yaml"
    p.write_text(yaml.safe_dump({"/**": {"ros__parameters": params}}))
    cfg, _ = load_config(p)
    assert cfg.sensor.n_scan == 32


@pytest.mark.parametrize("name", ["sim", "walking", "kitti", "ouster"])
def test_shipped_profiles_load(name):
    cfg, _ = load_config(CONFIGS / f"{name}.yaml")
    assert cfg.sensor.n_scan > 0


def test_native_round_trip(tmp_path):
    cfg = Config()
    cfg.sensor.n_scan = 64
    cfg.loop.method = "radius"
    p = tmp_path / "c.yaml"
    p.write_text(cfg.to_yaml())
    back, _ = load_config(p)
    assert back == cfg


def test_unknown_native_key_suggests_closest():
    with pytest.raises(ConfigError, match="did you mean 'n_scan'"):
        from_dict({"sensor": {"nscan": 16}})
    with pytest.raises(ConfigError, match="did you mean 'mapping'"):
        from_dict({"maping": {}})


def test_unknown_liosam_key_suggests_closest():
    with pytest.raises(ConfigError, match="did you mean 'N_SCAN'"):
        from_dict({"lio_sam": {"N_SCANS": 16}})


def test_negative_leaf_size_is_rejected_with_reason():
    with pytest.raises(ConfigError, match="mappingSurfLeafSize.*greater than 0"):
        from_dict({"lio_sam": {"mappingSurfLeafSize": -0.4}})
    with pytest.raises(ConfigError, match="surf_leaf_m"):
        from_dict({"mapping": {"surf_leaf_m": -1}})


def test_extrinsic_rot_must_be_a_rotation():
    with pytest.raises(ConfigError, match="extrinsicRot is not a rotation matrix"):
        from_dict({"lio_sam": {"extrinsicRot": [1, 0, 0, 0, 2, 0, 0, 0, 1]}})
    with pytest.raises(ConfigError, match="9 numbers"):
        from_dict({"imu": {"extrinsic_rot": [1, 0, 0]}})
    with pytest.raises(ConfigError, match="not a rotation"):  # a reflection
        from_dict({"imu": {"extrinsic_rot": [[-1, 0, 0], [0, 1, 0], [0, 0, 1]]}})


def test_bad_file_errors(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("sensor: [unclosed\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(bad)
    lst = tmp_path / "list.yaml"
    lst.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="mapping"):
        load_config(lst)


yaml_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(10**6), 10**6) | st.floats(allow_nan=True) | st.text(max_size=8),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8), children, max_size=4),
    max_leaves=12,
)
section_names = st.sampled_from(["topics", "sensor", "imu", "features", "mapping", "loop", "gps", "output", "lio_sam"])
field_names = st.sampled_from(
    [
        "n_scan",
        "N_SCAN",
        "extrinsic_rot",
        "extrinsicRot",
        "surf_leaf_m",
        "method",
        "vertical_fov_deg",
        "scan_context",
        "enable",
        "pointcloud",
        "bogus",
    ]
)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.dictionaries(section_names, st.dictionaries(field_names, yaml_values, max_size=4) | yaml_values, max_size=4))
def test_fuzz_structured_config_ends_in_config_error_only(data):
    try:
        cfg, _ = from_dict(data)
    except ConfigError:
        return
    assert isinstance(cfg, Config)


@settings(max_examples=100, deadline=None)
@given(st.binary(max_size=200))
def test_fuzz_random_bytes_as_config_file(tmp_path_factory, raw):
    p = tmp_path_factory.mktemp("fuzz") / "c.yaml"
    p.write_bytes(raw)
    with contextlib.suppress(ConfigError):
        load_config(p)


def test_a_forks_extra_liosam_key_is_read_past_with_a_note():
    cfg, notes = from_dict({"lio_sam": {"N_SCAN": 32, "lidarTimeOffsetFromFork": 0.0}})
    assert cfg.sensor.n_scan == 32
    assert any("lidarTimeOffsetFromFork" in n for n in notes)


def test_extrinsic_rot_of_the_wrong_shape_or_type_is_a_config_error():
    for bad in ({}, "abc", [[1, 2], [3]], None):
        with pytest.raises(ConfigError, match="extrinsicRot"):
            from_dict({"lio_sam": {"extrinsicRot": bad}})


def test_our_blocks_beside_liosam_params_are_applied(tmp_path):
    """A LIO-SAM params.yaml with one of our sections added beside ``lio_sam:`` (users add our
    options to the file they have): the section applies, a setting given twice with two values
    is refused, and a near miss of a section name is a typo."""
    path = tmp_path / "params.yaml"
    path.write_text("lio_sam:\n  lidarMinRange: 2.0\noutput:\n  frame: utm\nmapping:\n  keyframe_dist_m: 0.5\n")
    cfg, notes = load_config(path)
    assert cfg.output.frame == "utm" and cfg.mapping.keyframe_dist_m == 0.5 and cfg.sensor.min_range_m == 2.0
    assert any("applied" in n for n in notes)
    path.write_text("lio_sam:\n  lidarMinRange: 2.0\nsensor:\n  min_range_m: 3.0\n")
    with pytest.raises(ConfigError, match="lidarMinRange is 2.0 and sensor.min_range_m beside it is 3.0"):
        load_config(path)
    path.write_text("lio_sam:\n  lidarMinRange: 2.0\noutpt:\n  frame: utm\n")
    with pytest.raises(ConfigError, match="did you mean 'output'"):
        load_config(path)
