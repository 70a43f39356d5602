"""A LIO-SAM user's params.yaml, brought unchanged but for topic names, maps a bag."""

from __future__ import annotations

import json
from pathlib import Path

import yaml

from lio.commands.cli import main

DATA = Path(__file__).parents[1] / "data"


def test_liosam_params_yaml_maps_a_bag_and_finds_the_navsatfix(drive_bag, tmp_path, capsys):
    params = yaml.safe_load((DATA / "liosam_params.yaml").read_text())
    lio_sam = params["lio_sam"]
    lio_sam.update(
        pointCloudTopic="points_raw",
        imuTopic="imu_raw",
        # LIO-SAM's GPS input when on: robot_localization's output, which no bag records.
        gpsTopic="odometry/gps",
        extrinsicRot=[1, 0, 0, 0, 1, 0, 0, 0, 1],
        extrinsicRPY=[1, 0, 0, 0, 1, 0, 0, 0, 1],
    )
    cfg = tmp_path / "params.yaml"
    cfg.write_text(yaml.safe_dump(params, sort_keys=False))
    out = tmp_path / "out"
    rc = main(
        [
            "run",
            str(drive_bag.bag_path),
            "--config",
            str(cfg),
            "--out",
            str(out),
            "--gt",
            str(drive_bag.gt_lidar_tum),
            "--quiet",
            "--no-plots",
        ]
    )
    assert rc == 0, capsys.readouterr().err
    report = json.loads((out / "report.json").read_text())
    assert any("using its NavSatFix topic '/gps/fix'" in w for w in report["warnings"])
    assert report["gps"]["received"] > 20
    assert report["evaluation"]["ate_rmse_m"] < 0.3
    # The effective config written next to the results is ours, with LIO-SAM's values in it.
    effective = yaml.safe_load((out / "config.yaml").read_text())
    assert effective["mapping"]["z_tolerance_m"] == 1000 and effective["loop"]["search_num"] == 25
