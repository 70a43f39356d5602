"""`lio info BAG`: what a bag holds and what the pipeline will make of it.

Reads a bounded amount: topic counts from the bag's metadata, then a short sample from the
start (SAMPLE_S of messages, one PointCloud2 decoded) and at most GPS_SAMPLE GPS messages.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np

from lio.config import Sensor, Topics
from lio.errors import BagError, LayoutError
from lio.factors.imu_init import acc_units
from lio.io.bag import GPS_TYPES, IMU, NAVSATFIX, ODOMETRY, POINTCLOUD2, laser_topic, match_topic, open_source
from lio.io.pointcloud import RING_NAMES, TIME_NAMES, describe_fields, deskew_mode

SAMPLE_S = 2.0  # bag seconds sampled for rates and the IMU check
IMU_WINDOW_S = 1.0  # accelerometer norm over the first second of IMU data
GPS_SAMPLE = 500


def _dominant_axis(v) -> str:
    k = int(np.argmax(np.abs(v)))
    return ("+" if v[k] >= 0 else "-") + "xyz"[k]


def _choose(src, wanted: str | None, types) -> str | None:
    if wanted is not None:
        name = match_topic(wanted, src.topics)
        if name is not None and src.topics[name][0] in types:
            return name
    return next((t for t, (typ, _) in sorted(src.topics.items()) if typ in types), None)


def bag_info(
    path: str | Path, topics: Topics | None = None, sensor: Sensor | None = None, method_2d: str = "graphslam"
) -> dict:
    """Facts about a bag as a dict (see format_info for the printed form)."""
    sensor = sensor or Sensor()
    src = open_source(path)
    try:
        if not sum(count for _, count in src.topics.values()):
            damage = next((n for n in src.notes if "truncated" in n or "damaged" in n), None)
            why = f" ({damage})" if damage else ""
            raise BagError(
                f"{path}: no message can be read{why}; the file is damaged or was cut short (a copy that did "
                "not finish?): copy or record it again"
            )
        scan2d = laser_topic(src.topics, topics.pointcloud if topics else "")
        pc = None if scan2d else _choose(src, topics.pointcloud if topics else None, (POINTCLOUD2,))
        odom2d = _choose(src, topics.wheel_odom if topics else None, (ODOMETRY,)) if scan2d else None
        imu = _choose(src, topics.imu if topics else None, (IMU,))
        gps = None if scan2d else _choose(src, topics.gps if topics else None, GPS_TYPES)
        times: dict[str, list[int]] = {t: [] for t in src.topics}
        layout, acc_norms, acc_vectors, has_quat, laser = None, [], [], [], None
        stop_ns = src.start_ns + int(SAMPLE_S * 1e9)
        undecodable = 0
        for topic, msgtype, t_ns, data in src.raw(list(src.topics), src.start_ns, stop_ns):
            times[topic].append(t_ns)
            if topic == scan2d and laser is None:
                try:
                    laser = _laser(src.deserialize(data, msgtype), topic)
                except Exception:  # noqa: BLE001 - rosbags raises several types for a corrupt message
                    undecodable += 1
                continue
            if (
                topic not in (pc, imu)
                or (topic == pc and layout is not None)
                or (topic == imu and acc_norms and t_ns - times[imu][0] >= IMU_WINDOW_S * 1e9)
            ):
                continue
            try:
                msg = src.deserialize(data, msgtype)
            except Exception:  # noqa: BLE001 - rosbags raises several types for a corrupt message
                undecodable += 1
                continue
            if topic == pc:
                layout = _layout(msg, topic)
            else:
                a = msg.linear_acceleration
                if not np.isfinite([a.x, a.y, a.z]).all():  # the run drops such samples too
                    continue
                acc_norms.append(float(np.linalg.norm([a.x, a.y, a.z])))
                acc_vectors.append((a.x, a.y, a.z))
                q = msg.orientation
                has_quat.append(msg.orientation_covariance[0] != -1 and any((q.x, q.y, q.z, q.w)))
        if src.read_error:
            src.notes.append(f"the bag is not readable past {SAMPLE_S:g} s or less ({src.read_error})")
            src.read_error = None
        if undecodable:
            src.notes.append(f"{undecodable} messages in the first {SAMPLE_S:g} s are not decodable")
        rows = []
        for name, (typ, count) in sorted(src.topics.items()):
            t = np.asarray(times[name], dtype=np.float64) * 1e-9
            rate = (len(t) - 1) / (t[-1] - t[0]) if len(t) >= 2 and t[-1] > t[0] else None
            rows.append(
                {
                    "name": name,
                    "type": typ,
                    "count": count,
                    "rate_hz": rate,
                    "span_s": (count - 1) / rate if rate else None,
                }
            )
        info = {
            "path": str(path),
            "storage": src.storage,
            "start_s": src.start_ns * 1e-9,
            "duration_s": max(src.end_ns - src.start_ns, 0) * 1e-9,
            "topics": rows,
            "pointcloud": layout,
            "laserscan": None,
            "imu": None,
            "gps": None,
            "notes": list(src.notes),
        }
        if imu is not None and acc_norms:
            norm = float(np.mean(acc_norms))
            info["imu"] = {
                "topic": imu,
                "rate_hz": next(r["rate_hz"] for r in rows if r["name"] == imu),
                "orientation": bool(np.mean(has_quat) > 0.5),
                "acc_norm": norm,
                "acc_unit": acc_units(norm),
                "acc_mean_imu": np.mean(acc_vectors, axis=0).tolist(),
            }
        if gps is not None:
            info["gps"] = _gps_summary(src, gps)
        if scan2d is not None:
            info["laserscan"] = laser or {"topic": scan2d}
            info["laserscan"]["rate_hz"] = next(r["rate_hz"] for r in rows if r["name"] == scan2d)
            info["laserscan"]["wheel_odom"] = odom2d
            info["laserscan"]["method"] = method_2d
    finally:
        src.close()
    info["advice"] = _advice(info, sensor)
    return info


def shown_text(text: str, limit: int = 80) -> str:
    """A name from the bag, cut for the terminal (a driver can write anything there)."""
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


def _laser(msg, topic: str) -> dict:
    r = np.asarray(msg.ranges, dtype=np.float64)
    return {
        "topic": topic,
        "frame_id": shown_text(str(msg.header.frame_id)),
        "beams": int(len(r)),
        "angle_min_deg": float(np.degrees(msg.angle_min)),
        "angle_max_deg": float(np.degrees(msg.angle_max)),
        "angle_increment_deg": float(np.degrees(msg.angle_increment)),
        "range_min_m": float(msg.range_min),
        "range_max_m": float(msg.range_max),
        "nan": int(np.isnan(r).sum()),
        "inf": int(np.isinf(r).sum()),
        "zero": int((r == 0).sum()),
    }


def _layout(msg, topic: str) -> dict:
    names = [f.name for f in msg.fields]
    ring = next((n for n in RING_NAMES if n in names), None)
    time = next((n for n in TIME_NAMES if n in names), None)
    return {
        "topic": topic,
        "fields": describe_fields(msg),
        "ring_field": ring,
        "time_field": time,
        "points": int(msg.width) * int(msg.height),
        "height": int(msg.height),
        "point_step": int(msg.point_step),
    }


def _gps_summary(src, topic: str) -> dict:
    status, cov_diag, n = Counter(), [], 0
    msgtype = src.topics[topic][0]
    for _, typ, _, data in src.raw([topic]):
        try:
            msg = src.deserialize(data, typ)
        except Exception:  # noqa: BLE001 - a corrupt GPS message: the run skips it as well
            continue
        if typ == NAVSATFIX:
            status[int(msg.status.status)] += 1
            cov_diag.append(np.asarray(msg.position_covariance, dtype=float).reshape(3, 3).diagonal())
            if not np.isfinite(cov_diag[-1]).all():
                cov_diag.pop()
        else:
            cov_diag.append(np.asarray(msg.pose.covariance, dtype=float).reshape(6, 6).diagonal()[:3])
            if not np.isfinite(cov_diag[-1]).all():
                cov_diag.pop()
        n += 1
        if n >= GPS_SAMPLE:
            break
    cov = np.asarray(cov_diag) if cov_diag else np.zeros((0, 3))
    return {
        "topic": topic,
        "type": msgtype,
        "sampled": n,
        "status_counts": dict(sorted(status.items())),
        "cov_min": float(cov.min()) if cov.size else None,
        "cov_max": float(cov.max()) if cov.size else None,
    }


def _advice_2d(info: dict) -> list[str]:
    las = info["laserscan"]
    count = next((r["count"] for r in info["topics"] if r["name"] == las["topic"]), 0)
    if not count:
        return [f"the LaserScan topic {las['topic']} has no message: nothing to map (record the laser's topic)"]
    advice = [
        f"LaserScan bag: `lio run` maps it in 2D with slam2d.method {las['method']} "
        "(graphslam: scan matching + pose graph with loops; gmapping: particle filter)"
    ]
    inc = las.get("angle_increment_deg")
    if inc is not None and (inc == 0 or not np.isfinite(inc)):
        advice.append("angle_increment is 0 or not finite: such scans are skipped (fix the driver's angle settings)")
    if las.get("beams") and las.get("nan", 0) > 0.5 * las["beams"]:
        advice.append("more than half of the first scan's ranges are NaN")
    if las["wheel_odom"] is None:
        advice.append("no wheel odometry (nav_msgs/Odometry): graphslam matches scans alone; gmapping needs odometry")
    if info["imu"] is None:
        advice.append("no IMU: rotation between scans from the wheels (or scan matching) alone")
    return advice


def _advice(info: dict, sensor: Sensor) -> list[str]:
    if info.get("laserscan") is not None:
        return _advice_2d(info)
    advice = []
    pc = info["pointcloud"]
    if pc is None:
        advice.append("no PointCloud2 topic: nothing to map")
    else:
        try:
            used, why = deskew_mode(sensor, pc["time_field"] is not None)
            pc["deskew"] = f"{used} ({why})"
            if used != "time":
                advice.append(f"deskew (sensor.deskew {sensor.deskew}): {used}, {why}")
        except LayoutError as exc:
            pc["deskew"] = "none possible"
            advice.append(str(exc))

        if pc["ring_field"] is None:
            advice.append(f"no ring field: rings computed from elevation over N_SCAN = {sensor.n_scan}")
    imu = info["imu"]
    if imu is None:
        advice.append("no IMU topic: LiDAR-only odometry (no deskew from IMU, no gravity alignment)")
    else:
        if not imu["orientation"]:
            advice.append("IMU has no orientation: roll/pitch will be initialised from gravity at standstill")
        if imu["acc_unit"] == "g":
            advice.append("accelerometer norm ≈ 1: IMU reports g, not m/s²")
        elif imu["acc_unit"] == "unknown":
            advice.append(
                f"accelerometer norm {imu['acc_norm']:.2f} is neither ≈ 9.8 nor ≈ 1: "
                "check the IMU units, or the bag starts while moving"
            )
    gps = info["gps"]
    if gps is None:
        advice.append("no GPS topic (NavSatFix or Odometry): GPS factors off")
    elif gps["cov_min"] is not None and gps["cov_min"] > 2.0:
        advice.append(
            f"GPS variance ≥ {gps['cov_min']:.2f} m²: above LIO-SAM's default gpsCovThreshold (2.0), "
            "fixes would be ignored"
        )
    return advice


def carmen_info(path, cfg) -> str:
    """`lio info` of a CARMEN log (lio.io.carmen): its messages, the scans and odometry it gives."""
    from lio.io.carmen import read_log

    got = read_log(path)
    scans = got.scans
    span_s = max(got.end_ns - got.start_ns, 0) * 1e-9
    messages = ", ".join(f"{k} {n}" for k, n in sorted(got.counts.items(), key=lambda kv: -kv[1]))
    lines = [
        f"CARMEN log: {got.path}, {span_s:.1f} s from ipc_timestamp {got.start_ns * 1e-9:.3f} s",
        f"messages: {messages}",
    ]
    if scans:
        line = scans[0][1]
        beams = len(line.ranges)
        last_deg = np.degrees(line.angle_min + (beams - 1) * line.angle_increment)
        rate = (
            (len(scans) - 1) / ((scans[-1][0] - scans[0][0]) * 1e-9)
            if len(scans) > 1 and scans[-1][0] > scans[0][0]
            else None
        )
        every = np.concatenate([s[1].ranges for s in scans])
        no_return = int(np.count_nonzero(every >= line.range_max))
        lines.append(
            f"laser ({got.message}, {len(scans)} scans, {rate or 0:.1f} Hz): {beams} beams from "
            f"{np.degrees(line.angle_min):.1f} to {last_deg:.1f} deg every {np.degrees(line.angle_increment):.3f} deg; "
            f"readings of {line.range_max:g} m or more are 'no return' ({no_return} of {len(every)})"
        )
    lines.append(f"odometry: {got.odom_source or 'none'} ({len(got.odom)} poses)")
    if got.base_T_laser is not None:
        x, y, yaw = got.base_T_laser
        lines.append(
            f"laser on the robot (its pose against the odometry): x {x:.3f} m, y {y:.3f} m, yaw {np.degrees(yaw):.2f} deg"
        )
    lines += [f"note: {w}" for w in got.warnings]
    if got.skipped:
        lines.append("skipped: " + ", ".join(f"{k} {n}" for k, n in sorted(got.skipped.items())))
    lines.append(
        f"`lio run` maps it with the 2D pipeline ({cfg.slam2d.method}); scan stamps are ipc_timestamp, as relation "
        "files use (`lio eval --relations FILE RUN`)"
    )
    return "\n".join(lines)


def format_info(info: dict) -> str:
    """Human-readable report of bag_info."""

    def num(v, fmt):
        return "?" if v is None else format(v, fmt)

    lines = [f"bag: {info['path']} ({info['storage']}), {info['duration_s']:.2f} s from t = {info['start_s']:.3f} s"]
    lines += [f"note: {n}" for n in info["notes"]]
    lines.append("topics:")
    for r in info["topics"]:
        lines.append(
            f"  {r['name']}  {r['type']}  {r['count']} msgs  {num(r['rate_hz'], '.1f')} Hz  "
            f"span ≈ {num(r['span_s'], '.1f')} s"
        )
    las = info.get("laserscan")
    if las is not None and "beams" in las:
        lines.append(
            f"laser scan ({las['topic']}, frame {las['frame_id'] or '?'}, {num(las['rate_hz'], '.1f')} Hz): "
            f"{las['beams']} beams from {las['angle_min_deg']:.1f} to {las['angle_max_deg']:.1f} deg "
            f"every {las['angle_increment_deg']:.3f} deg, range {las['range_min_m']:g}..{las['range_max_m']:g} m; "
            f"first scan: {las['nan']} NaN, {las['inf']} inf, {las['zero']} zero ranges"
        )
        lines.append(f"  wheel odometry: {las['wheel_odom'] or 'absent'}; 2D method from the config: {las['method']}")
    pc = info["pointcloud"]
    if pc is not None:
        lines.append(
            f"point layout ({pc['topic']}, {pc['points']} points, height {pc['height']}, "
            f"point_step {pc['point_step']}): {pc['fields']}"
        )
        lines.append(f"  ring: {pc['ring_field'] or 'absent'}; time: {pc['time_field'] or 'absent'}")
        if pc.get("deskew"):
            lines.append(f"  deskew: {pc['deskew']}")
    imu = info["imu"]
    if imu is not None:
        lines.append(
            f"imu ({imu['topic']}): {num(imu['rate_hz'], '.1f')} Hz, "
            f"{'9-axis (orientation)' if imu['orientation'] else '6-axis (no orientation)'}, "
            f"|acc| over the first {IMU_WINDOW_S:.0f} s = {imu['acc_norm']:.3f} ({imu['acc_unit']})"
        )
        if imu.get("acc_mean_imu") is not None:
            # Where gravity shows up tells how the IMU is mounted (LIO-SAM wants +z up after extrinsicRot).
            ax, ay, az = imu["acc_mean_imu"]
            lines.append(
                f"  mean acc in the IMU frame: ({ax:.2f}, {ay:.2f}, {az:.2f}), "
                f"gravity reaction along {_dominant_axis(imu['acc_mean_imu'])} of the IMU"
            )
    gps = info["gps"]
    if gps is not None:
        status = ", ".join(f"{k}: {v}" for k, v in gps["status_counts"].items()) or "n/a (Odometry)"
        lines.append(
            f"gps ({gps['topic']}, {gps['type']}): {gps['sampled']} sampled, status counts {status}, "
            f"variance {num(gps['cov_min'], '.3g')}..{num(gps['cov_max'], '.3g')} m²"
        )
    elif las is None:
        lines.append("gps: absent")
    lines += [f"advice: {a}" for a in info["advice"]]
    return "\n".join(lines)
