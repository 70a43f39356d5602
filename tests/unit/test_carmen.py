"""CARMEN logs as 2D input (lio.io.carmen) and the relations metric (lio.output.relations), on a
slice of the real ACES log (tests/data/README.md) and on hand-made lines."""

from __future__ import annotations

import bz2
import gzip
import math
from pathlib import Path

import numpy as np
import pytest

from lio.config import Topics
from lio.errors import BagError, LioError
from lio.io.carmen import flaser_angles, is_carmen_log, read_log
from lio.output.relations import format_relations, read_relations, relation_errors
from lio.slam2d.bag2d import read_inputs

DATA = Path(__file__).parents[1] / "data"
ACES = DATA / "aces_0-60s.clf.bz2"
ACES_RELATIONS = DATA / "aces_0-60s.relations"


def test_the_aces_slice_is_read_as_sick_scans_stamped_by_ipc_timestamp():
    log = read_log(ACES)
    assert log.message == "FLASER" and len(log.scans) == 371
    stamp_ns, first = log.scans[0]
    assert stamp_ns == 70_289_900_000  # the first FLASER line's ipc_timestamp, 70.289900
    assert len(first.ranges) == 180 and first.ranges[0] == pytest.approx(46.56)
    assert first.angle_min == pytest.approx(-math.pi / 2) and first.angle_increment == pytest.approx(math.pi / 180)
    assert first.range_max == pytest.approx(50.0)  # ACES's saturated "no return" reading
    assert log.odom_source == "FLASER odometry pose" and len(log.odom) == 371
    assert log.odom[0][1:] == pytest.approx((-0.000602, 0.012727, -1.570796))
    assert np.allclose(log.base_T_laser, 0.0, atol=1e-9)  # laser pose = odometry pose on ACES


def test_plain_gzip_and_bzip2_logs_read_alike_and_other_files_are_not_logs(tmp_path):
    text = bz2.decompress(ACES.read_bytes())
    (tmp_path / "aces.clf").write_bytes(text)
    (tmp_path / "aces.log.gz").write_bytes(gzip.compress(text))
    a, b = read_inputs(ACES, Topics()), read_inputs(tmp_path / "aces.log.gz", Topics())
    c = read_inputs(tmp_path / "aces.clf", Topics())
    for other in (b, c):
        assert np.array_equal(a.stamps_ns, other.stamps_ns) and np.array_equal(a.ranges, other.ranges, equal_nan=True)
        assert np.array_equal(a.T_odom_base, other.T_odom_base)
    assert a.has_odometry and a.beams["no_return"] > 0
    (tmp_path / "notes.txt").write_text("hello\nworld\n")
    (tmp_path / "empty.clf").write_bytes(b"")
    assert not is_carmen_log(tmp_path / "notes.txt") and not is_carmen_log(tmp_path / "empty.clf")
    assert is_carmen_log(tmp_path / "aces.clf")


def test_the_window_and_odometry_lines_when_scans_carry_no_pose(tmp_path):
    log = tmp_path / "raw.clf"
    lines = ["# message_name [message contents] ipc_timestamp ipc_hostname logger_timestamp"]
    for k in range(5):
        t = 10.0 + 0.2 * k
        lines.append(f"ODOM {0.1 * k:.3f} 0.0 0.0 0 0 0 {t - 0.05:.6f} host 0")
        ranges = " ".join(["2.5"] * 181)
        lines.append(f"RAWLASER1 0 -1.570796 3.141593 0.017453 81.9 0.01 0 181 {ranges} 0 {t:.6f} host 0")
    log.write_text("\n".join(lines) + "\n")
    got = read_log(log)
    assert got.message == "RAWLASER1" and len(got.scans) == 5 and got.odom_source == "ODOM" and len(got.odom) == 5
    assert got.scans[0][1].angle_increment == pytest.approx(0.017453) and got.scans[0][1].range_max == pytest.approx(
        81.9
    )
    part = read_log(log, start_s=0.3, duration_s=0.3)
    assert [s for s, _ in part.scans] == [10_400_000_000]


def test_flaser_beam_angles_follow_gmappings_reader():
    assert flaser_angles(180) == pytest.approx((-math.pi / 2, math.pi / 180, True))
    assert flaser_angles(361) == pytest.approx((-math.pi / 2, math.pi / 360, True))
    assert flaser_angles(541)[1] == pytest.approx(math.pi / 720)
    assert flaser_angles(401)[2] is False  # spread over 180 degrees, with a warning


def test_a_log_without_scans_is_a_clear_error(tmp_path):
    log = tmp_path / "odom_only.clf"
    log.write_text("ODOM 0 0 0 0 0 0 1.0 host 0\nODOM 0.1 0 0 0 0 0 1.1 host 0\n")
    with pytest.raises(BagError, match="without laser scans.*2 ODOM"):
        read_log(log)


def _pose(x, y, yaw_deg):
    T = np.eye(4)
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    T[:2, :2] = [[c, -s], [s, c]]
    T[:2, 3] = x, y
    return T


def test_the_relations_metric_against_a_relation_computed_by_hand():
    # Estimate: at t = 1 s at (1, 2) heading 90 deg; at t = 2 s at (1, 3) heading 100 deg. In the
    # first pose's frame the second is 1 m ahead (x) and turned 10 deg. The relation says 1.1 m
    # ahead, 0.2 m to the left, turned 12 deg. Error of the estimate in the relation's frame:
    # translation (1 - 1.1, 0 - 0.2) rotated by -12 deg, angle -2 deg.
    stamps_ns = np.array([1_000_000_000, 2_000_000_000, 3_000_000_000])
    poses = np.stack([_pose(1, 2, 90), _pose(1, 3, 100), _pose(5, 5, 0)])
    relations = np.array(
        [[1.0, 2.0, 1.1, 0.2, 0.0, 0.0, 0.0, math.radians(12)], [1.0, 7.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]]
    )
    m = relation_errors(relations, stamps_ns, poses)
    c, s = math.cos(math.radians(-12)), math.sin(math.radians(-12))
    ex, ey = c * (1 - 1.1) - s * (0 - 0.2), s * (1 - 1.1) + c * (0 - 0.2)
    assert m["translation_m"]["mean"] == pytest.approx(math.hypot(ex, ey))
    assert m["rotation_deg"]["mean"] == pytest.approx(2.0)
    assert m["translation_squared_m2"]["mean"] == pytest.approx(ex**2 + ey**2)
    assert (m["used"], m["not_estimated"]) == (1, 1)  # t = 7 s has no pose: counted, not dropped silently
    assert "1 not estimated" in format_relations(m)


def test_the_odometry_of_the_aces_slice_against_its_relations():
    relations = read_relations(ACES_RELATIONS)
    log = read_log(ACES)
    stamps = np.array([o[0] for o in log.odom])
    poses = np.stack([_pose(x, y, math.degrees(yaw)) for _, x, y, yaw in log.odom])
    m = relation_errors(relations, stamps, poses)
    assert m["used"] == len(relations) == 45
    # Raw odometry over a minute: centimetres and a degree or two of error per relation.
    assert 0.005 < m["translation_m"]["mean"] < 0.2 and m["rotation_deg"]["mean"] < 5.0


def test_a_relations_file_that_is_not_one_names_the_line(tmp_path):
    bad = tmp_path / "r.txt"
    bad.write_text("1 2 3 4 5 6 7 8\n1 2 3\n")
    with pytest.raises(LioError, match=r"r.txt:2: a relation is 8 numbers"):
        read_relations(bad)


def test_scans_stamped_out_of_order_keep_the_logs_order():
    """Intel's log stamps scans by receive time: now and then one comes late or early. Sorted
    by stamp, such scans were mapped out of sequence and the map folded over itself."""
    from lio.io.carmen import monotone_stamps

    s = 1_000_000_000
    late = np.array([10.0, 10.2, 11.3, 10.4, 10.6]) * s
    fixed, moved, worst_s = monotone_stamps(late.astype(np.int64))
    assert np.all(np.diff(fixed) > 0) and moved == 1 and fixed[2] == int(10.3 * s) and worst_s == pytest.approx(1.0)
    early = (np.array([10.0, 10.2, 9.1, 10.6]) * s).astype(np.int64)
    fixed, moved, _ = monotone_stamps(early)
    assert fixed[2] == int(10.4 * s) and moved == 1
    dup = np.array([5, 5, 5, 6], dtype=np.int64) * s
    assert np.all(np.diff(monotone_stamps(dup)[0]) > 0)


def test_a_log_with_a_late_stamp_is_read_in_its_order(tmp_path):
    log = tmp_path / "late.clf"
    rows = []
    for k, t in enumerate([1.0, 1.2, 2.9, 1.6, 1.8]):  # the third scan's stamp is late
        ranges = " ".join(["3.0"] * 180)
        rows.append(f"FLASER 180 {ranges} {0.1 * k} 0 0 {0.1 * k} 0 0 {t:.6f} host {t:.6f}")
    log.write_text("\n".join(rows) + "\n")
    inputs = read_inputs(log, Topics())
    assert len(inputs.stamps_ns) == 5 and np.all(np.diff(inputs.stamps_ns) > 0)
    assert np.allclose(inputs.T_odom_base[:, 0], [0.0, 0.1, 0.2, 0.3, 0.4])  # the log's order, none dropped
    assert any("out of order" in w for w in inputs.warnings)
