"""Georeferenced outputs (issue 14): frames enu/utm, georef.json, LAS, GeoJSON, GPS agreement."""

from __future__ import annotations

import json

import numpy as np
import pymap3d
import pytest
import yaml

from lio.commands.cli import main
from lio.config import Config, load_config
from lio.errors import ConfigError
from lio.io.trajfile import read_tum
from lio.output.georef import Georeference, check_frame, utm_epsg_for
from lio.pipeline import Pipeline


@pytest.fixture(scope="module")
def utm_run(drive_bag, tmp_path_factory):
    """The 12 s GPS drive mapped with output.frame utm."""
    cfg, _ = load_config(drive_bag.config_yaml)
    cfg.output.frame = "utm"
    out = tmp_path_factory.mktemp("utm") / "out"
    result = Pipeline(cfg).run(drive_bag.bag_path, out)
    return drive_bag, result, out


def _truth_lla(sim, stamps_ns):
    meta = json.loads(sim.metadata_json.read_text())
    lat0, lon0, h0 = meta["world"]["origin_lat_lon_alt"]
    gt_stamps, gt = read_tum(sim.gt_lidar_tum)
    index = {int(s): k for k, s in enumerate(gt_stamps)}
    enu = gt[[index[int(s)] for s in stamps_ns], :3, 3]
    return np.column_stack(pymap3d.enu2geodetic(*enu.T, lat0, lon0, h0)), (lat0, lon0, h0)


def test_utm_trajectory_is_absolute_to_half_a_metre(utm_run):
    from pyproj import Transformer

    sim, _, out = utm_run
    georef = json.loads((out / "georef.json").read_text())
    assert georef["frame"] == "utm" and georef["epsg"] == 32632  # 8.4 E, 49 N: UTM zone 32N
    stamps, poses = read_tum(out / "poses.tum")
    assert 4e5 < poses[0, 0, 3] < 5e5 and 5.4e6 < poses[0, 1, 3] < 5.5e6  # easting, northing
    lon, lat = Transformer.from_crs("EPSG:32632", "EPSG:4326", always_xy=True).transform(poses[:, 0, 3], poses[:, 1, 3])
    truth, origin = _truth_lla(sim, stamps)
    e, n, _ = pymap3d.geodetic2enu(lat, lon, truth[:, 2], *origin)
    te, tn, _ = pymap3d.geodetic2enu(truth[:, 0], truth[:, 1], truth[:, 2], *origin)
    rms = float(np.sqrt(np.mean((e - te) ** 2 + (n - tn) ** 2)))
    assert rms < 0.5, f"horizontal RMS {rms:.3f} m against the true latitude/longitude"
    # The attitude is in grid coordinates too: the LiDAR's x axis points where it drives.
    step = np.diff(poses[:, :2, 3], axis=0)
    moving = np.linalg.norm(step, axis=1) > 0.5
    heading_motion = np.arctan2(step[moving, 1], step[moving, 0])
    heading_pose = np.arctan2(poses[:-1][moving, 1, 0], poses[:-1][moving, 0, 0])
    assert np.median(np.abs(np.angle(np.exp(1j * (heading_motion - heading_pose))))) < np.deg2rad(3)


def test_report_has_gps_agreement_and_the_plot(utm_run):
    _, result, out = utm_run
    gps = json.loads((out / "report.json").read_text())["gps"]
    agreement = gps["agreement"]
    assert agreement["fixes_compared"] > 20
    # The simulator's fixes scatter 0.7 m per axis: about 1 m horizontally.
    assert 0.5 < agreement["horizontal_rms_m"] < 1.6 and agreement["horizontal_max_m"] >= agreement["horizontal_rms_m"]
    assert isinstance(gps["rejected_fixes"], list)
    assert (out / "gps.png").stat().st_size > 10_000
    assert json.loads((out / "report.json").read_text())["output_frame"] == "utm"


def test_las_matches_the_float64_pcd_to_a_millimetre(utm_run):
    import laspy
    from pypcd4 import PointCloud

    _, _, out = utm_run
    pcd = PointCloud.from_path(out / "GlobalMap.pcd")
    assert [np.dtype(t).name for t in pcd.types[:3]] == ["float64"] * 3  # UTM kept to the millimetre
    xyz = pcd.numpy(("x", "y", "z"))
    las = laspy.read(out / "GlobalMap.las")
    assert las.header.version.major == 1 and las.header.version.minor == 4
    assert las.header.point_count == len(xyz)
    crs = las.header.parse_crs()
    assert crs is not None and crs.to_epsg() == 32632
    las_xyz = np.column_stack([las.x, las.y, las.z])
    assert np.max(np.abs(las_xyz - xyz)) <= 0.0005 + 1e-9


def test_geojson_is_rfc7946_wgs84(utm_run):
    sim, result, out = utm_run
    doc = json.loads((out / "trajectory.geojson").read_text())
    assert doc["type"] == "FeatureCollection" and "crs" not in doc  # RFC 7946: WGS84 only, no crs member
    kinds = {}
    for f in doc["features"]:
        assert f["type"] == "Feature" and isinstance(f["properties"], dict)
        geom = f["geometry"]
        coords = geom["coordinates"] if geom["type"] == "LineString" else [geom["coordinates"]]
        assert geom["type"] in ("LineString", "Point")
        for c in coords:
            assert len(c) == 3 and -180 <= c[0] <= 180 and -90 <= c[1] <= 90
        kinds.setdefault(f["properties"]["kind"], []).append(f)
    (line,) = kinds["trajectory"]
    coords = np.array(line["geometry"]["coordinates"])
    assert len(coords) == len(result.poses) >= 2
    # [lon, lat]: the simulated world is at 8.4 E, 49 N.
    assert np.all(np.abs(coords[:, 0] - 8.4) < 0.01) and np.all(np.abs(coords[:, 1] - 49.0) < 0.01)
    assert len(kinds["keyframe"]) == len(result.keyframe_poses)
    assert all("time_s" in f["properties"] for f in kinds["keyframe"])
    assert {f["properties"]["status"] for f in kinds["gps_fix"]} >= {"accepted"}


def test_enu_frame_writes_float32_maps_and_a_local_crs(drive_bag, tmp_path):
    import laspy

    cfg, _ = load_config(drive_bag.config_yaml)
    cfg.output.frame, cfg.output.las = "enu", "laz"
    out = tmp_path / "enu"
    result = Pipeline(cfg).run(drive_bag.bag_path, out, write_plots=False)
    georef = json.loads((out / "georef.json").read_text())
    assert georef["frame"] == "enu" and georef["pcd_xyz_type"] == "float32"
    T = np.array(georef["T_enu_map"])
    _, poses = read_tum(out / "poses.tum")
    np.testing.assert_allclose(poses[:, :3, 3], result.poses[:, :3, 3] @ T[:3, :3].T + T[:3, 3], atol=1e-6)
    las = laspy.read(out / "GlobalMap.laz")
    assert las.header.parse_crs().is_engineering
    assert not (out / "GlobalMap.las").exists()


def test_utm_without_gps_is_an_error_before_anything_is_written(drive_bag, tmp_path, capsys):
    cfg = yaml.safe_load(drive_bag.config_yaml.read_text())
    cfg["topics"]["gps"] = "/no/such/fix"
    cfg.setdefault("output", {})["frame"] = "utm"
    path = tmp_path / "cfg.yaml"
    path.write_text(yaml.safe_dump(cfg))
    out = tmp_path / "out"
    rc = main(["run", str(drive_bag.bag_path), "--config", str(path), "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "output.frame is 'utm'" in err and "topics.gps" in err
    assert not out.exists()


def test_check_frame_needs_navsatfix_for_utm_and_a_metric_projection():
    cfg = Config()
    cfg.output.frame = "utm"
    with pytest.raises(ConfigError, match="needs latitude/longitude"):
        check_frame(cfg, True, "nav_msgs/msg/Odometry", "/odometry/gps")
    check_frame(cfg, True, "sensor_msgs/msg/NavSatFix", "/gps/fix")
    cfg.output.utm_epsg = 4326  # geographic degrees, not a projection
    with pytest.raises(ConfigError, match="not a projected CRS"):
        check_frame(cfg, True, "sensor_msgs/msg/NavSatFix", "/gps/fix")
    cfg.output.utm_epsg = 25832  # ETRS89 / UTM 32N: fine
    check_frame(cfg, True, "sensor_msgs/msg/NavSatFix", "/gps/fix")
    cfg.output.frame = "enu"
    check_frame(cfg, True, "nav_msgs/msg/Odometry", "/odometry/gps")  # enu: the odometry's own frame


def test_utm_zone_from_the_first_fix():
    assert utm_epsg_for(49.0, 8.4) == 32632
    assert utm_epsg_for(-33.9, 18.4) == 32734  # Cape Town: southern hemisphere
    assert utm_epsg_for(60.4, 5.3) == 32631  # the regular 6-degree zones (set utm_epsg for Norway's 32V)


def test_utm_attitude_turns_by_the_grid_convergence():
    """Far from the central meridian (9 E for zone 32), grid north and true north differ by
    about 1.9 degrees at 11.5 E, 49 N: a LiDAR facing true north faces west of grid north."""
    geo = Georeference(
        origin_lla=(49.0, 11.5, 300.0),
        yaw_rad=0.0,
        translation_m=np.zeros(3),
        sigma_yaw_rad=0.0,
        sigma_xy_m=0.0,
        sigma_z_m=0.0,
        residual=np.zeros((0, 3)),
        fix_times_s=np.zeros(0),
        epsg=32632,
    )
    T = np.eye(4)
    T[:3, :3] = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # x axis to true north
    T_utm = geo.poses(T[None], "utm")[0]
    heading_deg = np.rad2deg(np.arctan2(T_utm[1, 0], T_utm[0, 0]))
    lat, lon = np.deg2rad(49.0), np.deg2rad(11.5 - 9.0)
    convergence_deg = np.rad2deg(np.arctan(np.tan(lon) * np.sin(lat)))  # spherical approximation
    assert abs(heading_deg - (90.0 + convergence_deg)) < 0.05
    assert convergence_deg > 1.5


def _factorizer_with(fixes_enu: np.ndarray, t_s: np.ndarray):
    from lio.config import Gps
    from lio.factors.gps import GpsFactorizer
    from lio.io.records import GpsOdom

    fz = GpsFactorizer(Gps())
    for t, p in zip(t_s, fixes_enu):
        fz.add_measurement(GpsOdom(int(round(t * 1e9)), p, np.diag([0.25, 0.25, 1.0])))
    return fz


def test_fit_recovers_yaw_tilt_and_translation_and_leaves_an_unobservable_tilt_alone():
    from lio.geometry import exp_so3, rot_z
    from lio.output.georef import fit_georeference

    rng = np.random.default_rng(3)
    t = np.arange(0.0, 120.0, 0.1)
    loop = np.column_stack([60 * np.cos(t / 19.1), 40 * np.sin(t / 19.1), 2 * np.sin(t / 7)])  # 2 laps
    poses = np.tile(np.eye(4), (len(t), 1, 1))
    poses[:, :3, 3] = loop
    R = exp_so3(np.deg2rad([0.4, -0.7, 0.0])) @ rot_z(np.deg2rad(30.0))
    truth = loop @ R.T + [100.0, -50.0, 3.0]
    fixes = truth[::2] + rng.normal(0, [0.5, 0.5, 1.0], truth[::2].shape)
    geo = fit_georeference(_factorizer_with(fixes, t[::2]), (t * 1e9).astype(np.int64), poses)
    assert abs(np.rad2deg(geo.yaw_rad) - 30.0) < 0.1
    # 1 m height noise over a 120 x 80 m loop: about 0.08 degrees of tilt sigma.
    assert geo.sigma_tilt_rad < np.deg2rad(0.15)
    assert np.all(np.abs(geo.tilt_rad - np.deg2rad([0.4, -0.7])) < 3 * geo.sigma_tilt_rad)
    assert np.max(np.linalg.norm(geo.enu(loop) - truth, axis=1)) < 0.3

    line = np.column_stack([8.0 * t[:200], np.zeros(200), np.zeros(200)])  # a straight road
    poses = np.tile(np.eye(4), (200, 1, 1))
    poses[:, :3, 3] = line
    fixes = line + rng.normal(0, [0.5, 0.5, 1.0], line.shape)
    geo = fit_georeference(_factorizer_with(fixes, t[:200]), (t[:200] * 1e9).astype(np.int64), poses)
    np.testing.assert_array_equal(geo.tilt_rad, [0.0, 0.0])  # nothing across the road to tilt about


# --- GPS that cannot place the map: found before the run, or the map-frame results kept --------


def _gps_edited(bag, tmp_path, edit, name="edited.bag"):
    """The drive bag with ``edit(k, msg)`` applied to every NavSatFix (k counts them)."""
    from rosmsgs import decode, encode, read_raw, write_raw

    msgs, k = [], 0
    for topic, typ, rec, raw in read_raw(bag):
        if typ == "sensor_msgs/msg/NavSatFix":
            msg = decode(raw, typ)
            edit(k, msg)
            raw = encode(msg, typ)
            k += 1
        msgs.append([topic, typ, rec, raw])
    return write_raw(tmp_path / name, msgs)


def _config(drive_bag, tmp_path, frame: str, **output) -> str:
    cfg, _ = load_config(drive_bag.config_yaml)
    cfg.output.frame = frame
    for key, value in output.items():
        setattr(cfg.output, key, value)
    path = tmp_path / f"{frame}.yaml"
    path.write_text(cfg.to_yaml())
    return str(path)


@pytest.mark.parametrize(
    "case, edit",
    [
        ("every fix NaN", lambda k, m: setattr(m, "latitude", float("nan"))),
        ("every status -1", lambda k, m: setattr(m.status, "status", -1)),
        ("all fixes identical", lambda k, m: (setattr(m, "latitude", 48.1), setattr(m, "longitude", 11.5))),
        ("an infinite longitude", lambda k, m: setattr(m, "longitude", float("inf"))),
    ],
)
def test_gps_that_cannot_place_the_map_is_an_error_before_the_run(drive_bag, tmp_path, capsys, case, edit):
    bag = _gps_edited(drive_bag.bag_path, tmp_path, edit)
    out = tmp_path / "out"
    for frame in ("utm", "enu"):
        rc = main(["run", str(bag), "-c", _config(drive_bag, tmp_path, frame), "-o", str(out), "-q"])
        err = capsys.readouterr().err
        assert rc == 2, (case, err)
        assert "cannot place the map" in err and "usable fixes" in err, err
        assert not out.exists()


def test_utm_near_the_pole_names_ups_and_enu_needs_no_zone(drive_bag, tmp_path, capsys):
    meta = json.loads(drive_bag.metadata_json.read_text())
    lat0, lon0, h0 = meta["world"]["origin_lat_lon_alt"]

    def polar(k, msg):  # the same route, its origin moved to 89.9° north
        enu = pymap3d.geodetic2enu(msg.latitude, msg.longitude, msg.altitude, lat0, lon0, h0)
        msg.latitude, msg.longitude, msg.altitude = pymap3d.enu2geodetic(*enu, 89.9, lon0, h0)

    bag = _gps_edited(drive_bag.bag_path, tmp_path, polar)
    out = tmp_path / "utm"
    rc = main(["run", str(bag), "-c", _config(drive_bag, tmp_path, "utm"), "-o", str(out), "-q"])
    err = capsys.readouterr().err
    assert rc == 2 and "5041" in err and "UTM zones" in err, err
    assert not out.exists()
    out = tmp_path / "enu"
    rc = main(["run", str(bag), "-c", _config(drive_bag, tmp_path, "enu"), "-o", str(out), "-q", "--no-plots"])
    err = capsys.readouterr().err
    assert rc == 0, err
    geo = json.loads((out / "georef.json").read_text())
    assert geo["epsg"] is None and geo["frame"] == "enu"
    rc = main(
        [
            "run",
            str(bag),
            "-c",
            _config(drive_bag, tmp_path, "utm", utm_epsg=5041),
            "-o",
            str(tmp_path / "ups"),
            "-q",
            "--no-plots",
        ]
    )
    assert rc == 0, capsys.readouterr().err


def test_a_fit_that_fails_at_the_end_keeps_the_map_frame_results(drive_bag, tmp_path, capsys, monkeypatch):
    from lio.output import georef

    def fails(*args, **kwargs):
        raise georef.GeorefError("the fixes do not fall on the mapped trajectory")

    monkeypatch.setattr(georef, "fit_georeference", fails)
    out = tmp_path / "out"
    rc = main(
        ["run", str(drive_bag.bag_path), "-c", _config(drive_bag, tmp_path, "utm"), "-o", str(out), "-q", "--no-plots"]
    )
    err = capsys.readouterr().err
    assert rc == 2 and "map frame" in err and str(out) in err, err
    report = json.loads((out / "report.json").read_text())
    assert report["output_frame"] == "map" and report["scans"]["mapped"] > 20
    assert (out / "poses.tum").is_file() and (out / "GlobalMap.pcd").is_file()


def test_frame_option_and_the_summary_name_the_frame(drive_bag, tmp_path, capsys):
    out = tmp_path / "out"
    rc = main(["run", str(drive_bag.bag_path), "-c", str(drive_bag.config_yaml), "-o", str(out), "--frame", "utm",
               "--no-plots"])  # fmt: skip
    stdout = capsys.readouterr().out
    assert rc == 0
    assert json.loads((out / "georef.json").read_text())["frame"] == "utm"
    assert "frame: utm (EPSG:32632)" in stdout and "GlobalMap.las" in stdout
    assert main(["run", str(drive_bag.bag_path), "-o", str(tmp_path / "x"), "--frame", "wgs84"]) == 2
    assert "give map, enu or utm" in capsys.readouterr().err and not (tmp_path / "x").exists()


def test_plot_redraws_gps_png_and_the_trajectory_in_the_map_frame_of_a_utm_run(capsys, tmp_path, utm_run):
    """`lio plot` on a UTM run: gps.png is redrawn with the run's fixes, and the poses go back
    to the map frame the run drew in (they were UTM coordinates, some 10^6 m)."""
    import shutil

    from lio.commands import plot

    _, result, out = utm_run
    copy = tmp_path / "run"
    shutil.copytree(out, copy)
    (copy / "gps.png").unlink()
    assert main(["plot", str(copy)]) == 0
    assert str(copy / "gps.png") in capsys.readouterr().out and (copy / "gps.png").stat().st_size > 10_000
    report = json.loads((copy / "report.json").read_text())
    to_map = plot._to_map_frame(copy, "utm")
    _, kf_utm = read_tum(copy / "keyframes.tum")
    assert np.abs(to_map(kf_utm)[:, :3, 3] - result.keyframe_poses[:, :3, 3]).max() < 0.01
    antenna_en, fixes_en, outliers_en, agreement = plot._gps_plot(copy, report, to_map, plot._gps_fixes(copy))
    assert len(fixes_en) == len(result.gps.accepted) and len(outliers_en) == len(result.gps.outliers)
    assert np.abs(fixes_en - result.gps.fixes_enu[:, :2]).max() < 1e-3
    assert agreement == report["gps"]["agreement"]
    fixes = plot._gps_fixes(copy)
    assert np.abs(fixes[1][fixes[2]] - result.gps_fixes_map).max() < 1e-3  # the trajectory's GPS marks
