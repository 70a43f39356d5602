"""BagReader: round trips in ROS1 / ROS2 sqlite3 / mcap, topics, errors, truncation, IMU order."""

import logging
import shutil

import numpy as np
import pytest
from rosmsgs import (
    IMU,
    NAVSATFIX,
    NOETIC,
    ODOMETRY,
    POINTCLOUD2,
    TYPESTORE,
    encode_humble,
    make_imu,
    make_navsatfix,
    make_odometry,
    make_pointcloud2,
    write_bag,
    write_raw,
)

from lio.config import Sensor, Topics
from lio.errors import BagError, TopicError
from lio.io.bag import BagReader, RawImu, _raw_imu
from lio.io.records import GpsFix, GpsOdom, ImuSample, Scan

T0 = 1_700_000_000 * 10**9
SENSOR = Sensor()


def _scan_msg(k, stamp_ns):
    xyz = np.random.default_rng(k).normal(size=(500, 3)).astype(np.float32) * 10
    fields = {"intensity": np.full(500, float(k)), "ring": np.arange(500) % 16, "time": np.linspace(0, 0.1, 500)}
    return make_pointcloud2(xyz, fields, layout="velodyne", stamp_ns=stamp_ns)


def messages(n_scans=10, gps_topic="/gps/fix"):
    out = []
    for k in range(n_scans):
        ts = T0 + k * 10**8
        out.append(("/points_raw", POINTCLOUD2, ts + 5 * 10**6, _scan_msg(k, ts)))  # record 5 ms after stamp
        out += [
            ("/imu_correct", IMU, ts + j * 10**7, make_imu(ts + j * 10**7, quat_xyzw=(0, 0, 0, 1))) for j in range(10)
        ]
        if gps_topic:
            out.append((gps_topic, NAVSATFIX, ts, make_navsatfix(ts, lat=48.0 + k * 1e-5)))
    out.sort(key=lambda m: m[2])
    return out


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    d = tmp_path_factory.mktemp("bags")
    msgs = messages()
    return {
        fmt: write_bag(d / ("b.bag" if fmt == "ros1" else fmt), fmt, msgs, chunk_threshold=100_000)
        for fmt in ("ros1", "ros2", "mcap")
    }


TOPICS = Topics(pointcloud="points_raw", imu="/imu_correct", gps="gps/fix")


@pytest.mark.parametrize("fmt", ["ros1", "ros2", "mcap"])
def test_round_trip(bags, fmt):
    with BagReader(bags[fmt], TOPICS, SENSOR) as reader:
        assert reader.has_imu and reader.has_gps
        assert reader.topics["/points_raw"] == (POINTCLOUD2, 10)
        assert reader.topics["/imu_correct"] == (IMU, 100)
        assert reader.duration_s == pytest.approx(0.99, abs=1e-6)  # last IMU sample at +0.99 s
        assert reader.start_s == pytest.approx(T0 * 1e-9)
        records = list(reader.messages())
        stats = reader.stats
    scans = [r for r in records if isinstance(r, Scan)]
    imus = [r for r in records if isinstance(r, ImuSample)]
    fixes = [r for r in records if isinstance(r, GpsFix)]
    assert (len(scans), len(imus), len(fixes)) == (10, 100, 10)
    assert stats.messages == {"scan": 10, "imu": 100, "gps": 10} and stats.skipped == {}
    assert [s.stamp_ns for s in scans] == [T0 + k * 10**8 for k in range(10)]  # header stamp, not record time
    np.testing.assert_allclose(scans[3].intensity, 3.0)
    assert len(scans[0]) == 500 and scans[0].ring.max() == 15
    np.testing.assert_allclose(imus[0].acc_imu, [0, 0, 9.81])
    np.testing.assert_allclose(imus[0].quat_xyzw, [0, 0, 0, 1])
    assert fixes[2].latitude_deg == pytest.approx(48.00002) and fixes[0].status == 0
    np.testing.assert_allclose(fixes[0].covariance_enu, np.diag([1.0, 1.0, 4.0]))
    stamps = [r.stamp_ns for r in records]
    assert stamps[:3] == sorted(stamps[:3])


def test_start_and_duration_window(bags):
    with BagReader(bags["ros1"], TOPICS, SENSOR) as reader:
        scans = [r for r in reader.messages(start_s=0.25, duration_s=0.3) if isinstance(r, Scan)]
    assert [s.stamp_ns for s in scans] == [T0 + k * 10**8 for k in (3, 4, 5)]


def test_missing_lidar_topic_lists_pointcloud_topics(bags):
    with pytest.raises(TopicError, match=r"velodyne_points.*/points_raw"):
        BagReader(bags["ros2"], Topics(pointcloud="velodyne_points"), SENSOR)


def test_wrong_type_is_topic_error(bags):
    with pytest.raises(TopicError, match="sensor_msgs/msg/Imu"):
        BagReader(bags["ros1"], Topics(pointcloud="imu_correct"), SENSOR)
    with pytest.raises(TopicError, match="topics.imu"):
        BagReader(bags["ros1"], Topics(imu="points_raw"), SENSOR)


def test_missing_imu_and_default_gps_topic_warn(bags, caplog):
    with (
        caplog.at_level(logging.WARNING, logger="lio"),
        BagReader(bags["mcap"], Topics(imu="imu/data"), SENSOR) as reader,
    ):
        assert not reader.has_imu and not reader.has_gps
        kinds = {type(r) for r in reader.messages()}
        warnings = reader.stats.warnings
    assert kinds == {Scan}
    assert any("imu/data" in w and "without IMU" in w for w in warnings)
    assert any("odometry/gpsz" in w and "switches GPS off" in w for w in warnings)
    assert any("switches GPS off" in r.getMessage() for r in caplog.records)


def test_bad_paths_are_bag_errors(tmp_path):
    with pytest.raises(BagError, match="does not exist.*ROS1 .bag file or a ROS2 bag folder"):
        BagReader(tmp_path / "nope.bag", TOPICS, SENSOR)
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(BagError, match="notes.txt: not a ROS1 bag"):
        BagReader(tmp_path / "notes.txt", TOPICS, SENSOR)
    with pytest.raises(BagError, match="metadata.yaml"):
        BagReader(tmp_path, TOPICS, SENSOR)
    folder = tmp_path / "b"
    folder.mkdir()
    (folder / "metadata.yaml").write_text(
        "rosbag2_bagfile_information:\n  storage_identifier: cdr_tape\n  relative_file_paths: []\n"
    )
    with pytest.raises(BagError, match="storage 'cdr_tape' is not supported"):
        BagReader(folder, TOPICS, SENSOR)


def _cut(src, dst, fraction):
    data = src.read_bytes()
    dst.write_bytes(data[: int(len(data) * fraction)])


def test_truncated_ros1_bag_reads_readable_part(bags, tmp_path):
    cut = tmp_path / "cut.bag"
    _cut(bags["ros1"], cut, 0.5)
    with BagReader(cut, TOPICS, SENSOR) as reader:
        scans = [r for r in reader.messages() if isinstance(r, Scan)]
        stats = reader.stats
    assert 2 <= len(scans) < 10
    assert [s.stamp_ns for s in scans] == [T0 + k * 10**8 for k in range(len(scans))]
    assert stats.truncated_at_s is not None and T0 * 1e-9 < stats.truncated_at_s < T0 * 1e-9 + 0.9
    assert any("truncated" in w for w in stats.warnings)


def test_truncated_ros2_db3_reads_readable_part(bags, tmp_path):
    folder = tmp_path / "cut"
    shutil.copytree(bags["ros2"], folder)
    db3 = folder / "ros2.db3"
    _cut(db3, db3, 0.5)
    with BagReader(folder, TOPICS, SENSOR) as reader:
        records = list(reader.messages())
        stats = reader.stats
    scans = [r for r in records if isinstance(r, Scan)]
    assert 2 <= len(scans) < 10
    np.testing.assert_allclose(scans[1].intensity, 1.0)
    assert stats.truncated_at_s is not None


def test_imu_duplicates_backwards_and_orientation(tmp_path):
    imu_stamps = [0, 10, 20, 20, 15, 30, 40]
    msgs = [("/points_raw", POINTCLOUD2, T0, _scan_msg(0, T0))]
    for k, ms in enumerate(imu_stamps):
        quat = (0, 0, 0, 0) if k == 0 else (0, 0, 0, 1)
        cov0 = -1.0 if k == 1 else 0.0
        msgs.append(
            ("imu_correct", IMU, T0 + 10**6 * (k + 1), make_imu(T0 + ms * 10**6, quat_xyzw=quat, orientation_cov0=cov0))
        )
    msgs.append(("odom_gps", ODOMETRY, T0 + 10**8, make_odometry(T0 + 10**8, position=(1, 2, 3), cov_diag=(4, 5, 6))))
    msgs.append(("gps_fix", NAVSATFIX, T0 + 10**8, make_navsatfix(T0 + 10**8, lat=float("nan"))))
    bag = write_bag(tmp_path / "imu.bag", "ros1", msgs)
    with BagReader(bag, Topics(gps="odom_gps"), SENSOR) as reader:
        records = list(reader.messages())
        stats = reader.stats
    imus = [r for r in records if isinstance(r, ImuSample)]
    assert [i.stamp_ns - T0 for i in imus] == [0, 10**7, 2 * 10**7, 3 * 10**7, 4 * 10**7]
    assert stats.skipped == {"imu_duplicate": 1, "imu_backwards": 1}
    assert imus[0].quat_xyzw is None and imus[1].quat_xyzw is None and imus[2].quat_xyzw is not None
    odom = [r for r in records if isinstance(r, GpsOdom)]
    np.testing.assert_allclose(odom[0].position_m, [1, 2, 3])
    np.testing.assert_allclose(odom[0].covariance, np.diag([4.0, 5.0, 6.0]))
    with BagReader(bag, Topics(gps="gps_fix"), SENSOR) as reader:
        assert not any(isinstance(r, GpsFix) for r in reader.messages())
        assert reader.stats.skipped["gps_nan"] == 1


def test_zero_header_stamp_falls_back_to_record_time_at_the_sweep_end(tmp_path):
    bag = write_bag(tmp_path / "z.bag", "ros1", [("/points_raw", POINTCLOUD2, T0 + 7, _scan_msg(0, 0))])
    with BagReader(bag, TOPICS, SENSOR) as reader:
        (scan,) = list(reader.messages())
        stats = reader.stats
    # The message was recorded as its sweep (point times 0..0.1 s) ended: the last point is at
    # the record time, so the stamp is 0.1 s before it.
    assert abs(scan.stamp_ns - (T0 + 7 - 100_000_000)) < 1_000  # float32 point times
    assert abs(scan.stamp_ns + float(scan.t_rel_s.max()) * 1e9 - (T0 + 7)) < 1e3
    assert stats.repaired == {"scan_zero_stamp": 1}
    assert any("header stamps are zero" in w and "record time" in w for w in stats.warnings)


def _random_imu(rng, stamp_ns: int, frame_id: str):
    msg = make_imu(
        stamp_ns, acc=rng.normal(size=3), gyr=rng.normal(size=3), quat_xyzw=rng.normal(size=4), frame_id=frame_id
    )
    msg.orientation_covariance = rng.normal(size=9)
    msg.angular_velocity_covariance = rng.normal(size=9)
    msg.linear_acceleration_covariance = rng.normal(size=9)
    return msg


@pytest.mark.parametrize("form", ["ros1", "cdr", "cdr_big_endian"])
def test_imu_read_in_place_is_what_rosbags_decodes(form):
    rng = np.random.default_rng(7)
    cdr = form != "ros1"
    for n in range(10):  # frame ids of every length up to 9: every padding before the floats
        msg = _random_imu(rng, T0 + 123_456_789 * n, "i" * n)
        if cdr:
            data = bytes(TYPESTORE.serialize_cdr(msg, IMU, little_endian=form == "cdr"))
            decoded = TYPESTORE.deserialize_cdr(data, IMU)
        else:
            data = encode_humble(msg, IMU)  # with the Header's seq, as ROS1 drivers write it
            decoded = NOETIC.deserialize_ros1(data, IMU)
        raw, expected = _raw_imu(data, cdr=cdr), RawImu.of(decoded)
        assert raw.stamp_ns == expected.stamp_ns == T0 + 123_456_789 * n
        assert raw.values.dtype == np.float64 and raw.values.dtype.isnative
        assert np.array_equal(raw.values, expected.values)
        # Any other length is not this layout: rosbags decodes it.
        assert _raw_imu(data + bytes(8), cdr=cdr) is None and _raw_imu(data[:-8], cdr=cdr) is None


def test_imu_read_in_place_only_where_the_first_message_agrees_with_rosbags(tmp_path):
    rng = np.random.default_rng(8)
    stamps = [T0 + 10**7 * k for k in range(20)]
    imus = [_random_imu(rng, t, "imu_link") for t in stamps]
    scan = ("/points_raw", POINTCLOUD2, T0, _scan_msg(0, T0))
    # A ROS1 bag as drivers write it (Header with seq), and one whose Header has no seq (ROS2
    # definitions in a ROS1 bag): the bytes read in place would be shifted by 4.
    with_seq = write_raw(
        tmp_path / "seq.bag",
        [[scan[0], scan[1], scan[2], encode_humble(scan[3], POINTCLOUD2)]]
        + [["/imu_correct", IMU, t, encode_humble(m, IMU)] for t, m in zip(stamps, imus)],
    )
    without_seq = write_bag(
        tmp_path / "noseq.bag", "ros1", [scan] + [("/imu_correct", IMU, t, m) for t, m in zip(stamps, imus)]
    )
    read = {}
    for name, bag in (("seq", with_seq), ("noseq", without_seq)):
        for fast in (True, False):
            with BagReader(bag, TOPICS, SENSOR) as reader:
                if not fast:
                    reader._fast_imu["/imu_correct"] = False
                read[name, fast] = [r for r in reader.messages() if isinstance(r, ImuSample)]
                if fast:
                    assert reader._fast_imu == {"/imu_correct": name == "seq"}
    for key, samples in read.items():
        assert [s.stamp_ns for s in samples] == stamps, key
        for s, m in zip(samples, imus):
            assert np.array_equal(
                s.acc_imu, [m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z]
            )
            assert np.array_equal(s.gyr_imu, [m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z])
        assert all(
            np.array_equal(a.quat_xyzw, b.quat_xyzw) and np.array_equal(a.acc_imu, b.acc_imu)
            for a, b in zip(samples, read["seq", False])
        )


@pytest.mark.parametrize("compression", [None, "lz4", "bz2"])
def test_message_heads_are_the_first_bytes_of_each_message_in_any_window(tmp_path, compression):
    """The clock check reads each message's first bytes: where the index puts them in an
    uncompressed ROS1 bag (several chunks, each with its connection records), else through
    rosbags' reader; the same messages, the same bytes, in the same order."""
    from lio.io.bag import HEAD_BYTES, open_source

    bag = write_bag(tmp_path / "c.bag", "ros1", messages(n_scans=6), chunk_threshold=20_000, compression=compression)
    src = open_source(bag)
    names = list(src.topics)
    windows = [(None, None), (src.start_ns + 150_000_000, src.start_ns + 420_000_000), (src.end_ns, None)]
    for start_ns, stop_ns in windows:
        whole = [(t, m, r, d[:HEAD_BYTES]) for t, m, r, d in src.raw(names, start_ns, stop_ns)]
        heads = list(src.heads(names, start_ns, stop_ns))
        assert [(t, m, r, bytes(d[:HEAD_BYTES])) for t, m, r, d in heads] == [
            (t, m, r, bytes(d)) for t, m, r, d in whole
        ]
        if compression is None:  # read in place: no more than the head
            assert all(len(d) <= HEAD_BYTES for *_, d in heads)
    assert len(list(src.heads(["/points_raw"]))) == 6
    assert src.read_error is None
    src.close()


def test_message_heads_go_on_through_rosbags_from_a_record_the_index_misplaces(tmp_path, monkeypatch):
    """A record that is not message data where the index points: from it on, the messages come
    through rosbags' reader, none twice, none left out."""
    import lio.io.bag as bag_module

    # Three records at each sweep's stamp (the IMU sample, the GPS fix, an odometry message):
    # rosbags' reader is resumed at a time some of them were read at.
    msgs = messages(n_scans=6) + [("/odom", ODOMETRY, T0 + k * 10**8, make_odometry(T0 + k * 10**8)) for k in range(6)]
    bag = write_bag(tmp_path / "c.bag", "ros1", sorted(msgs, key=lambda m: m[2]), chunk_threshold=20_000)
    src = bag_module.open_source(bag)
    names = list(src.topics)
    whole = [(t, m, r, bytes(d[: bag_module.HEAD_BYTES])) for t, m, r, d in src.raw(names)]
    read = bag_module._ros1_message_head
    for fail_at in range(len(whole)):
        calls = [0]

        def flaky(f, pos, time_ns, nbytes, fail_at=fail_at, calls=calls):
            calls[0] += 1
            if calls[0] > fail_at:
                raise ValueError("not message data")
            return read(f, pos, time_ns, nbytes)

        monkeypatch.setattr(bag_module, "_ros1_message_head", flaky)
        got = [(t, m, r, bytes(d[: bag_module.HEAD_BYTES])) for t, m, r, d in src.heads(names)]
        assert got == whole, fail_at
    src.close()


def test_a_message_head_is_read_only_where_the_index_names_that_message(tmp_path):
    import lio.io.bag as bag_module

    bag = write_bag(tmp_path / "c.bag", "ros1", messages(n_scans=2), chunk_threshold=20_000)
    src = bag_module.open_source(bag)
    ros1 = bag_module._uncompressed_ros1(src._reader)
    conn = next(c for c in ros1.connections if c.topic == "/points_raw")
    entry = ros1.indexes[conn.id][1]
    pos = ros1.chunks[entry.chunk_pos].datapos + entry.offset
    whole = [d for t, _, r, d in src.raw(["/points_raw"]) if r == entry.time][0]
    with open(bag, "rb") as f:
        assert bag_module._ros1_message_head(f, pos, entry.time, 16) == (conn.id, bytes(whole[:16]))
        with pytest.raises(ValueError, match="not the message the index names"):
            bag_module._ros1_message_head(f, pos, entry.time + 1, 16)
        with pytest.raises(ValueError, match="not message data"):
            bag_module._ros1_message_head(f, ros1.chunks[entry.chunk_pos].datapos - 8, entry.time, 16)
    src.close()


def test_an_index_pointing_into_a_message_ends_the_read_as_damage_both_ways(tmp_path):
    """rosbags' own reader errors (an index entry pointing inside a record) end the stream as a
    damaged bag does, with the reason kept, instead of escaping; the heads read goes the same
    way once rosbags takes over."""
    from rosbags.rosbag1.reader import IndexData

    import lio.io.bag as bag_module

    bag = write_bag(tmp_path / "c.bag", "ros1", messages(n_scans=4), chunk_threshold=20_000)
    src = bag_module.open_source(bag)
    ros1 = bag_module._uncompressed_ros1(src._reader)
    conn = next(c for c in ros1.connections if c.topic == "/points_raw")
    entry = ros1.indexes[conn.id][2]
    ros1.indexes[conn.id][2] = IndexData(entry.time, entry.chunk_pos, entry.offset + 3)
    names = list(src.topics)
    for read in (src.raw, src.heads):
        got = list(read(names))
        assert 0 < len(got) < sum(c.msgcount for c in ros1.connections)
        assert src.read_error
        src.read_error = None
    src.close()
