"""The simulator's harder worlds and sensors: vegetation, traffic, the tunnel, range noise,
dropouts, mixed pixels, IMU noise levels, self returns; all off by default, seeded."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import open3d as o3d
import pytest
import yaml
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from lio.commands.cli import main
from lio.sim import simulate
from lio.sim.gps import simulate_gps
from lio.sim.imu import IMU_NOISE_LEVELS, ImuModel, imu_model, simulate_imu
from lio.sim.lidar import LidarModel, SensorEffects, render_scan
from lio.sim.selfbody import SelfBody
from lio.sim.traffic import build_traffic
from lio.sim.trajectory import Trajectory
from lio.sim.world import (
    ALL_CLASSES,
    TUNNEL_HALF_WIDTH_M,
    TUNNEL_HEIGHT_M,
    TUNNEL_X_M,
    build_tunnel,
    build_world,
    in_tunnel,
)

SMALL = LidarModel(n_scan=16, horizon_scan=600)
TREE, PERSON, CAR = ALL_CLASSES.index("tree"), ALL_CLASSES.index("person"), ALL_CLASSES.index("car")

# What simulate(tmp, profile="drive", seed=3, duration_s=4.0) wrote before any of these options
# existed: per topic the message count and the sums of the measured values (PointCloud2: points,
# x, y, z, intensity and their absolute values; Imu: acceleration and rate; NavSatFix: lat, lon,
# alt). Sums, not checksums: a new numpy or Open3D may move the last bit of a float, and a new
# config field changes config.yaml, while a changed default moves these at the third digit.
DEFAULT_SUMS = {
    "/points_raw": [
        40,
        997638.0,
        730679.7540628836,
        4315045.13082486,
        594111.107171759,
        38003621.74144077,
        14937592.638219513,
        13235081.881615393,
        2327995.773447439,
        38003621.74144077,
    ],  # fmt: skip
    "/imu_raw": [
        801,
        -55.07895470422758,
        -2.319814603236798,
        7871.504052557086,
        0.9780208602415758,
        0.04837052625830272,
        -0.8319200538651352,
    ],  # fmt: skip
    "/gps/fix": [19, 930.999988025514, 159.61297026905646, 2129.7052350508948],
}
DEFAULT_GT_MD5 = {"gt_lidar.tum": "aed71bb28ba2f00bf0b69617a6f4b772", "gt_imu.tum": "e20688ff5405c6000873630c8f512fe6"}


def _md5s(folder):
    return {p.name: hashlib.md5(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir()) if p.is_file()}


def _bag_sums(bag) -> dict:
    sums = {}
    with AnyReader([bag]) as reader:
        for conn in reader.connections:
            rows = []
            for con, _, raw in reader.messages(connections=[conn]):
                msg = reader.deserialize(raw, con.msgtype)
                if con.msgtype.endswith("PointCloud2"):
                    a = np.frombuffer(msg.data.tobytes(), dtype=np.uint8).reshape(-1, msg.point_step)
                    cols = [f.offset for f in msg.fields if f.name in ("x", "y", "z", "intensity")]
                    v = np.stack([a[:, o : o + 4].copy().view(np.float32)[:, 0] for o in cols], 1).astype(float)
                    rows.append([len(a), *v.sum(0), *np.abs(v).sum(0)])
                elif con.msgtype.endswith("Imu"):
                    la, av = msg.linear_acceleration, msg.angular_velocity
                    rows.append([la.x, la.y, la.z, av.x, av.y, av.z])
                else:
                    rows.append([msg.latitude, msg.longitude, msg.altitude])
            sums[conn.topic] = [len(rows), *np.asarray(rows).sum(0).tolist()]
    return sums


@pytest.fixture(scope="module")
def town():
    return build_world(0)


@pytest.fixture(scope="module")
def green():
    return build_world(0, vegetation=True)


@pytest.fixture(scope="module")
def drive(town):
    return Trajectory("drive", town.terrain, 0, laps=None, duration_s=40.0)


def _world_xyz(traj, t0, pts):
    R, p = traj.pose(t0 + pts.t_rel_s)
    return np.einsum("nij,nj->ni", R, pts.xyz_lidar.astype(float)) + p


def _columns(pts, model):
    return np.round(pts.t_rel_s / model.period_s * model.horizon_scan).astype(int)


def _grid(pts, model, values):
    """Per-ray (column, ring) grid of a scan's values, NaN where there is no return."""
    g = np.full((model.horizon_scan, model.n_scan), np.nan)
    g[_columns(pts, model), pts.ring] = values
    return g


# --- defaults ----------------------------------------------------------------------------------


def test_default_bag_is_what_it_was_before(tmp_path):
    simulate(tmp_path, profile="drive", seed=3, duration_s=4.0)
    md5 = _md5s(tmp_path)
    assert {k: md5[k] for k in DEFAULT_GT_MD5} == DEFAULT_GT_MD5
    sums = _bag_sums(tmp_path / "sim.bag")
    assert sums.keys() == DEFAULT_SUMS.keys()
    for topic, want in DEFAULT_SUMS.items():
        np.testing.assert_allclose(sums[topic], want, rtol=1e-7, err_msg=topic)


def test_all_options_rerun_byte_identical_at_2_hz(tmp_path):
    """Everything on at once, at a low scan rate (large motion per sweep): same seed, same bytes."""
    kw = dict(
        profile="drive",
        seed=5,
        duration_s=5.0,
        n_scan=16,
        horizon_scan=600,
        lidar_rate_hz=2.0,
        vegetation=True,
        traffic=8,
        range_noise_m=0.03,
        dropout=0.1,
        mixed_pixels=True,
        imu_noise="consumer",
        self_returns=True,
    )
    a = simulate(tmp_path / "a", **kw)
    simulate(tmp_path / "b", **kw)
    assert a.n_scans == 10
    assert _md5s(tmp_path / "a") == _md5s(tmp_path / "b")
    meta = json.loads(a.metadata_json.read_text())
    assert meta["lidar"]["dropout"]["share"] == 0.1 and "mixed_pixels" in meta["lidar"]
    assert meta["lidar"]["range_sigma_m"] == 0.03 and meta["imu"]["noise_level"] == "consumer"
    assert meta["traffic"]["n_agents"] == 8 and meta["world"]["classes"] == list(ALL_CLASSES)
    with AnyReader([a.bag_path], default_typestore=get_typestore(Stores.ROS1_NOETIC)) as reader:
        conns = [c for c in reader.connections if c.topic == "/points_raw"]
        widths = [reader.deserialize(raw, c.msgtype).width for c, _, raw in reader.messages(connections=conns)]
    assert len(widths) == 10 and min(widths) > 0.5 * 16 * 600


# --- vegetation --------------------------------------------------------------------------------


def test_vegetation_adds_tree_points_and_clutter(town, green, drive):
    counts = {}
    for name, world in (("plain", town), ("green", green)):
        c = np.zeros(len(ALL_CLASSES))
        for k, t0 in enumerate(np.arange(12.0, 40.0, 4.0)):
            pts = render_scan(world, drive, t0, SMALL, np.random.default_rng(k), noise=False)
            c += np.bincount(pts.class_id, minlength=len(ALL_CLASSES))
        counts[name] = c
    assert counts["green"][TREE] > 1.2 * counts["plain"][TREE]
    assert counts["green"][ALL_CLASSES.index("clutter")] > 0 and counts["plain"][ALL_CLASSES.index("clutter")] == 0
    info = green.info["vegetation"]
    assert info["hedges"] > 10 and info["bushes"] > 10 and info["benches"] + info["bins"] + info["signs"] > 10
    assert town.info == {} and town.classes == ALL_CLASSES[:5]


def _through_crowns(world, n_crowns=25):
    """Vertical rays down through crowns, off their trunks: the share that passes the crown,
    and the spread of the depths at which the others hit leaves (in crown radii)."""
    passed, depth = [], []
    rng = np.random.default_rng(0)
    for x, y, zc, r in world.crowns[:n_crowns]:
        a = rng.uniform(0, 2 * np.pi, 60)
        b = r * np.sqrt(rng.uniform(0.05, 0.5, 60))
        top = zc + r + 2.0
        rays = np.column_stack(
            [x + b * np.cos(a), y + b * np.sin(a), np.full(60, top), np.zeros((60, 2)), -np.ones(60)]
        )
        t = world.scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))["t_hit"].numpy()
        z_hit = top - t
        leaf = z_hit > zc - 0.85 * r
        passed.append(np.mean(~leaf))
        depth.append((zc + 0.85 * r - z_hit[leaf]) / r)
    return float(np.mean(passed)), float(np.std(np.concatenate(depth)))


def test_leafy_crowns_let_some_rays_through_at_varying_depth(town, green):
    passed, spread = _through_crowns(green)
    assert 0.05 < passed < 0.6  # partly transparent
    assert spread > 0.2  # hits spread through the crown, not on one surface
    passed_solid, _ = _through_crowns(town)
    assert passed_solid < 0.01  # the default crowns are closed spheres


def test_vegetation_leaves_the_buildings_where_they_are(town, green):
    assert np.array_equal(np.asarray(town.meshes["building"].vertices), np.asarray(green.meshes["building"].vertices))
    assert np.array_equal(np.asarray(town.meshes["ground"].vertices), np.asarray(green.meshes["ground"].vertices))


# --- traffic -----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def busy():
    world = build_world(0, more_parked=True)
    traj = Trajectory("drive", world.terrain, 0, laps=None, duration_s=30.0)
    world.traffic = build_traffic(world, traj, 20, 0, (2.6, 1.0))
    return world, traj


def test_traffic_agents_move_between_scans(busy):
    world, traj = busy
    seen = {}
    for t0 in np.arange(14.0, 30.0, 0.5):
        pts = render_scan(world, traj, t0, SMALL, np.random.default_rng(0), noise=False)
        xyz = _world_xyz(traj, t0, pts)
        t_pt = t0 + pts.t_rel_s
        for a in np.unique(pts.agent_id[pts.agent_id >= 0]):
            sel = pts.agent_id == a
            # Each agent point lies on the agent's body where the agent was when it was hit.
            pos, cs = world.traffic.poses(t_pt[sel], [a])
            rel = xyz[sel] - pos[0]
            fwd = rel[:, 0] * cs[0, :, 0] + rel[:, 1] * cs[0, :, 1]
            side = -rel[:, 0] * cs[0, :, 1] + rel[:, 1] * cs[0, :, 0]
            length, width, height = world.traffic.agents[a].size_m
            assert np.all(np.abs(fwd) < 0.5 * length + 0.05) and np.all(np.abs(side) < 0.5 * width + 0.05)
            assert np.all((rel[:, 2] > -0.05) & (rel[:, 2] < height + 0.05))
            seen.setdefault(int(a), []).append((t0, xyz[sel].mean(axis=0), int(sel.sum())))
        assert np.all(np.isin(pts.class_id[pts.agent_id >= 0], [CAR, PERSON]))
    cars = [a for a in seen if world.traffic.agents[a].kind == "car" and len(seen[a]) >= 2]
    people = [a for a in seen if world.traffic.agents[a].kind == "person"]
    assert len(cars) >= 2 and len(people) >= 1
    moved = [np.linalg.norm(seen[a][-1][1] - seen[a][0][1]) for a in cars]
    assert max(moved) > 5.0  # their points move with them from scan to scan


def test_traffic_keeps_clear_of_the_ego_and_of_each_other(busy):
    world, traj = busy
    t = np.arange(0.0, traj.duration_s, 0.05)
    _, p = traj.pose(t)
    pos, _ = world.traffic.poses(t)
    gap = np.linalg.norm(pos[:, :, :2] - p[None, :, :2], axis=2)
    assert gap.min() > 1.5  # nothing drives through the sensor
    for i in range(len(pos)):
        for j in range(i + 1, len(pos)):
            d = np.linalg.norm(pos[i, :, :2] - pos[j, :, :2], axis=1)
            a, b = world.traffic.agents[i], world.traffic.agents[j]
            assert d.min() > 0.5 * (a.size_m[1] + b.size_m[1]), (a.lane.spec.name, b.lane.spec.name)
    kinds = {a.kind for a in world.traffic.agents}
    assert kinds == {"car", "person"}
    speeds = {round(a.lane.cruise_mps, 3) for a in world.traffic.agents}
    assert len(speeds) > 5  # each at its own pace


def test_traffic_trajectories_in_metadata(tmp_path):
    res = simulate(tmp_path, profile="drive", seed=2, duration_s=4.0, n_scan=8, horizon_scan=360, traffic=6)
    meta = json.loads(res.metadata_json.read_text())
    agents = meta["traffic"]["agents"]
    assert meta["traffic"]["n_agents"] == 6 == len(agents)
    gt = [int(line.split()[0].replace(".", "")) for line in res.gt_lidar_tum.read_text().splitlines()]
    for a in agents:
        rows = np.array(a["trajectory"], dtype=float)
        assert [int(r[0]) for r in a["trajectory"]] == gt
        step = np.linalg.norm(np.diff(rows[:, 1:3], axis=0), axis=1)
        assert np.all(step > 0.0) and np.all(step < 0.1 * 20.0)  # moving, at a plausible speed
        assert a["kind"] in ("car", "person") and a["cruise_mps"] > 0
    assert meta["world"]["extra_parked_cars"] > 0


# --- tunnel ------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tunnel():
    world = build_tunnel(0)
    return world, Trajectory("tunnel", world.terrain, 0, laps=None, duration_s=40.0)


def test_tunnel_is_driven_through(tunnel):
    world, traj = tunnel
    t = np.arange(0.0, traj.duration_s, 0.05)
    _, p = traj.pose(t)
    inside = (p[:, 0] > TUNNEL_X_M[0]) & (p[:, 0] < TUNNEL_X_M[1]) & (np.abs(p[:, 1]) < TUNNEL_HALF_WIDTH_M)
    assert inside[0] == inside[-1] == False  # noqa: E712  entered and left
    length_inside = np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1)[inside[1:] & inside[:-1]])
    assert length_inside >= 150.0 and TUNNEL_X_M[1] - TUNNEL_X_M[0] >= 150.0
    assert np.ptp(p[inside, 1]) < 0.5 and np.ptp(p[inside, 2]) < 1e-9  # straight, level
    fix = simulate_gps(traj, 5.0, np.random.default_rng(0), covered=in_tunnel)
    assert not np.any(in_tunnel(fix.enu_true_m[:, :2])) and len(fix.t_s) > 0  # no GPS inside


def test_tunnel_scans_see_walls_ceiling_and_floor(tunnel):
    world, traj = tunnel
    t = np.arange(0.0, traj.duration_s, 0.05)
    _, p = traj.pose(t)
    t_mid = t[np.argmin(np.abs(p[:, 0] - 0.5 * sum(TUNNEL_X_M)))]
    pts = render_scan(world, traj, float(t_mid), SMALL, np.random.default_rng(0), noise=False)
    xyz = _world_xyz(traj, t_mid, pts)
    wall = np.abs(np.abs(xyz[:, 1]) - TUNNEL_HALF_WIDTH_M) < 0.01
    ceiling = np.abs(xyz[:, 2] - TUNNEL_HEIGHT_M) < 0.01
    floor = np.abs(xyz[:, 2]) < 0.01
    assert np.mean(wall | ceiling | floor) > 0.97  # constant cross-section, few features
    assert wall.mean() > 0.3 and ceiling.mean() > 0.03 and floor.mean() > 0.1
    assert np.ptp(xyz[wall, 0]) > 100.0  # walls out to the sensor's range both ways


# --- LiDAR artefacts ---------------------------------------------------------------------------


def test_range_noise_has_the_requested_sigma(town, drive):
    clean = render_scan(town, drive, 20.0, SMALL, np.random.default_rng(1), noise=False)
    noisy = render_scan(town, drive, 20.0, SMALL, np.random.default_rng(1), effects=SensorEffects(range_sigma_m=0.05))
    assert np.array_equal(clean.ring, noisy.ring) and np.array_equal(clean.t_rel_s, noisy.t_rel_s)
    resid = noisy.range_m - clean.range_m
    assert abs(np.std(resid) - 0.05) < 0.003 and abs(np.mean(resid)) < 0.003
    default = render_scan(town, drive, 20.0, SMALL, np.random.default_rng(1))
    assert abs(np.std(default.range_m - clean.range_m) - SMALL.range_sigma_m) < 0.002  # the default model


def test_dropouts_lose_the_share_asked_for_in_clusters(town, drive):
    shares, cond = [], []
    for k, t0 in enumerate((15.0, 22.0, 31.0)):
        clean = render_scan(town, drive, t0, SMALL, np.random.default_rng(k), noise=False)
        lossy = render_scan(town, drive, t0, SMALL, np.random.default_rng(k), effects=SensorEffects(dropout=0.2))
        shares.append(1.0 - len(lossy.ring) / len(clean.ring))
        had = ~np.isnan(_grid(clean, SMALL, 1.0))
        lost = had & np.isnan(_grid(lossy, SMALL, 1.0))
        # Given a loss, is the next column of the ring lost too (when it had a return)?
        both = had[:-1] & had[1:]
        cond.append(np.sum(lost[:-1] & lost[1:] & both) / np.sum(lost[:-1] & both))
    assert np.allclose(shares, 0.2, atol=0.002)
    assert np.mean(cond) > 1.5 * 0.2  # clustered, not only uniform


def test_dropouts_prefer_the_same_dark_patches_every_scan(town, drive):
    """Two scans from one place: losses repeat on the same surface patches more than by chance."""
    fx = SensorEffects(dropout=0.15)
    a = render_scan(town, drive, 1.0, SMALL, np.random.default_rng(1), noise=False)
    la = render_scan(town, drive, 1.0, SMALL, np.random.default_rng(1), effects=fx)
    lb = render_scan(town, drive, 1.0, SMALL, np.random.default_rng(2), effects=fx)  # at rest: same rays
    had = ~np.isnan(_grid(a, SMALL, 1.0))
    lost_a, lost_b = had & np.isnan(_grid(la, SMALL, 1.0)), had & np.isnan(_grid(lb, SMALL, 1.0))
    assert np.sum(lost_a & lost_b) / np.sum(lost_a) > 1.3 * 0.15


def test_mixed_pixels_lie_between_foreground_and_background(town, drive):
    clean = render_scan(town, drive, 20.0, SMALL, np.random.default_rng(1), noise=False)
    fx = SensorEffects(mixed_pixels=True)
    mixed = render_scan(town, drive, 20.0, SMALL, np.random.default_rng(1), noise=False, effects=fx)
    g0, g1 = _grid(clean, SMALL, clean.range_m), _grid(mixed, SMALL, mixed.range_m)
    assert np.array_equal(np.isnan(g0), np.isnan(g1))  # no return added or lost
    changed = np.argwhere(np.abs(g1 - g0) > 1e-9)
    assert 20 < len(changed) < 0.1 * np.sum(~np.isnan(g0))
    for c, r in changed:
        between = [
            min(g0[c, r], g0[n, r]) < g1[c, r] < max(g0[c, r], g0[n, r])
            for n in (c - 1, c + 1)
            if 0 <= n < SMALL.horizon_scan and not np.isnan(g0[n, r])
        ]
        assert any(between)
    # Mixed points float in the air between the surfaces.
    xyz = _world_xyz(drive, 20.0, mixed)
    d = town.distance(xyz)
    is_mixed = np.abs(g1 - g0)[_columns(mixed, SMALL), mixed.ring] > 1e-9
    assert np.median(d[is_mixed]) > 0.2 and np.median(d[~is_mixed]) < 1e-3


# --- IMU noise levels ----------------------------------------------------------------------------


def test_imu_noise_levels_scale_the_densities(town, drive):
    d = ImuModel()
    for level, (white, walk, turn_on, _) in IMU_NOISE_LEVELS.items():
        m = imu_model(level)
        assert m.acc_noise == pytest.approx(d.acc_noise * white) and m.gyr_noise == pytest.approx(d.gyr_noise * white)
        assert m.acc_bias_n == pytest.approx(d.acc_bias_n * walk) and m.gyr_bias_n == pytest.approx(d.gyr_bias_n * walk)
        assert m.acc_bias0_sigma == pytest.approx(d.acc_bias0_sigma * turn_on)
    assert repr(imu_model("default")) == repr(ImuModel())
    # The white noise in the readings is the level's.
    truth = simulate_imu(drive, ImuModel(noise=False), None)
    for level in ("low", "consumer"):
        m = imu_model(level)
        data = simulate_imu(drive, m, np.random.default_rng(0))
        resid = data.acc_imu - data.acc_bias - truth.acc_imu
        assert np.std(resid) == pytest.approx(m.acc_noise * np.sqrt(m.rate_hz), rel=0.03)
    with pytest.raises(ValueError, match="imu_noise"):
        imu_model("military")


def test_config_states_the_imu_noise_used(tmp_path):
    res = simulate(tmp_path, profile="walk", seed=0, duration_s=3.0, n_scan=8, horizon_scan=360, imu_noise="consumer")
    cfg = yaml.safe_load(res.config_yaml.read_text())
    m = imu_model("consumer")
    imu = cfg["imu"]
    assert (imu["acc_noise"], imu["gyr_noise"], imu["acc_bias_n"], imu["gyr_bias_n"]) == pytest.approx(
        (m.acc_noise, m.gyr_noise, m.acc_bias_n, m.gyr_bias_n)
    )
    assert imu["acc_noise"] == pytest.approx(4.0 * ImuModel().acc_noise)
    meta = json.loads(res.metadata_json.read_text())
    assert meta["imu"]["noise_level"] == "consumer" and meta["imu"]["acc_noise"] == m.acc_noise


# --- self returns --------------------------------------------------------------------------------


@pytest.mark.parametrize("carrier, profile", [("car", "drive"), ("person", "walk")])
def test_self_returns_put_points_close_to_the_sensor(town, carrier, profile):
    traj = Trajectory(profile, town.terrain, 0, laps=None, duration_s=30.0)
    body = SelfBody(carrier)
    plain = render_scan(town, traj, 20.0, SMALL, np.random.default_rng(0), noise=False)
    seen = render_scan(town, traj, 20.0, SMALL, np.random.default_rng(0), noise=False, self_body=body)
    near = (seen.range_m >= 0.3) & (seen.range_m <= 3.0)
    assert np.mean(plain.range_m <= 3.0) < 0.01
    assert 0.04 < np.mean(near) < 0.3
    ego = seen.class_id == ALL_CLASSES.index("ego")
    assert np.all(seen.range_m[ego] < 3.0) and np.mean(ego) > 0.04
    if carrier == "car":  # the roof occludes the lowest beams: fewer far ground returns on ring 0
        assert np.mean(seen.ring[ego] <= 3) > 0.95
    else:  # the operator fills the back of every ring
        assert len(np.unique(seen.ring[ego])) == SMALL.n_scan
        az = np.arctan2(seen.xyz_lidar[ego, 1], seen.xyz_lidar[ego, 0])
        assert np.all(np.abs(az) > np.deg2rad(120))


# --- the command ---------------------------------------------------------------------------------


def _lio(capsys, *args):
    rc = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return rc, out, err


def test_lio_simulate_passes_the_options(capsys, tmp_path):
    out = tmp_path / "t"
    rc, _, err = _lio(
        capsys,
        "simulate",
        out,
        "--profile",
        "tunnel",
        "--duration",
        "3",
        "--n-scan",
        "8",
        "--horizon-scan",
        "360",
        "--traffic",
        "3",
        "--vegetation",
        "--range-noise",
        "0.04",
        "--dropout",
        "0.05",
        "--mixed-pixels",
        "--imu-noise",
        "high",
        "--self-returns",
    )
    assert rc == 0, err
    meta = json.loads((out / "metadata.json").read_text())
    assert meta["profile"] == "tunnel" and meta["traffic"]["n_agents"] == 3 and "vegetation" in meta["world"]
    assert meta["lidar"]["range_sigma_m"] == 0.04 and meta["lidar"]["dropout"]["share"] == 0.05
    assert meta["imu"]["noise_level"] == "high" and meta["lidar"]["self_returns"]["body"] == "car"
    assert meta["world"]["tunnel"]["length_m"] >= 150.0 and meta["gps"]["no_fix_in_tunnel"]


@pytest.mark.parametrize(
    "args, words",
    [
        (["--traffic", "-1"], ("--traffic", ">= 0")),
        (["--traffic", "1000"], ("--traffic", "<= 200")),
        (["--range-noise", "-0.1"], ("--range-noise",)),
        (["--range-noise", "nan"], ("--range-noise", "finite")),
        (["--dropout", "1.5"], ("--dropout", "<= 0.95")),
        (["--dropout", "-0.1"], ("--dropout",)),
        (["--imu-noise", "bogus"], ("--imu-noise", "consumer")),
        (["--profile", "corridor", "--traffic", "3"], ("--traffic", "street profiles")),
        (["--profile", "corridor", "--vegetation"], ("--vegetation", "street profiles")),
        (["--profile", "turtlebot-house", "--vegetation"], ("--vegetation", "3D profiles")),
        (["--profile", "turtlebot-world", "--traffic", "2", "--self-returns"], ("--traffic", "--self-returns")),
        (["--profile", "turtlebot-house", "--imu-noise", "consumer"], ("--imu-noise", "3D profiles")),
        (["--profile", "turtlebot-house", "--dropout", "0.1", "--mixed-pixels"], ("--dropout", "--mixed-pixels")),
        (["--profile", "turtlebot-house", "--range-noise", "0.1"], ("--range-noise", "3D profiles")),
    ],
)
def test_lio_simulate_refuses_bad_option_values(capsys, tmp_path, args, words):
    out = tmp_path / "sim"
    rc, _, err = _lio(capsys, "simulate", out, "--duration", "3", *args)
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and lines[0].startswith("lio: error: "), err
    for w in words:
        assert w in lines[0]
    assert not out.exists()
