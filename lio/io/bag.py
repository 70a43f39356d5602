"""Read ROS1 .bag files and ROS2 bag folders (sqlite3 or mcap) without ROS.

Messages stream from rosbags' AnyReader one at a time, in the bag's (record time) order, so
memory stays bounded whatever the bag size. A bag whose recording was cut off (ROS1 file
without its index, ROS2 db3 missing its tail) is read up to where it breaks: rosbags refuses
both, so they go through small recovery readers here that scan what is on disk in order.

IMU messages, a few hundred a second, are read in place from their bytes (``_raw_imu``)
instead of through rosbags' per-field objects, once the first message of the topic has
decoded to the same values both ways; any other layout goes through rosbags.
"""

from __future__ import annotations

import heapq
import logging
import math
import struct
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import NamedTuple

import apsw
import numpy as np
import yaml
from rosbags.highlevel import AnyReader
from rosbags.highlevel.anyreader import AnyReaderError
from rosbags.rosbag1 import Reader as Ros1Reader
from rosbags.rosbag1 import ReaderError as Ros1ReaderError
from rosbags.rosbag1.reader import Header as Ros1Header
from rosbags.rosbag1.reader import RecordType as Ros1RecordType
from rosbags.rosbag1.reader import decompressors as ros1_decompressors
from rosbags.rosbag2 import ReaderError as Ros2ReaderError
from rosbags.typesys import Stores, get_typestore

from lio.config import LIOSAM_GPS_OFF_TOPIC, Sensor, Topics
from lio.errors import BagError, LaserScanBag, TopicError
from lio.io.bag_recovery import EXPECTED, ROS1_MAGIC, Db3Salvage, Ros1Scan
from lio.io.pointcloud import DecodeStats, decode_pointcloud2
from lio.io.records import BagStats, GpsFix, GpsOdom, ImuSample, Scan

log = logging.getLogger("lio")

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
IMU = "sensor_msgs/msg/Imu"
NAVSATFIX = "sensor_msgs/msg/NavSatFix"
# LIO-SAM's gpsTopic when GPS is on: robot_localization's navsat_transform output.
LIOSAM_NAVSAT_ODOMETRY_TOPIC = "odometry/gps"
ODOMETRY = "nav_msgs/msg/Odometry"
GPS_TYPES = (NAVSATFIX, ODOMETRY)
LASERSCAN = "sensor_msgs/msg/LaserScan"

HEAD_BYTES = 16  # of a message, for its header stamp (bytes 4-12 in ROS1 and in CDR)

# Errors of the storage layer while streaming: the bag is damaged from there on.
_READ_ERRORS = (
    AnyReaderError, Ros1ReaderError, Ros2ReaderError, apsw.Error, OSError, EOFError, struct.error, ValueError,
    RuntimeError, KeyError,
)  # fmt: skip


def header_stamp_ns(header) -> int:
    return int(header.stamp.sec) * 10**9 + int(header.stamp.nanosec)


def ros_stamp_ns(header, record_ns: int) -> int:
    """Header stamp has precedence; a zero stamp (never set by the driver) falls back to record time."""
    stamp = header_stamp_ns(header)
    return stamp if stamp != 0 else int(record_ns)


def match_topic(name: str, available) -> str | None:
    """The bag's spelling of ``name``, matching with or without the leading '/'."""
    want = name.strip().lstrip("/")
    return next((t for t in available if t.lstrip("/") == want), None)


def laser_topic(topics: dict, wanted: str) -> str | None:
    """The LaserScan topic of a 2D bag, or None for a 3D one: ``wanted`` (the configured LiDAR
    topic) when it is a LaserScan, else the bag's only LaserScan topic when it has no PointCloud2."""
    name = match_topic(wanted, topics)
    if name is not None:
        return name if topics[name][0] == LASERSCAN else None
    scans = sorted(t for t, (typ, _) in topics.items() if typ == LASERSCAN)
    clouds = [t for t, (typ, _) in topics.items() if typ == POINTCLOUD2]
    return scans[0] if len(scans) == 1 and not clouds else None


# --- sources: one per way of reading a bag ------------------------------------------------


class _AnySource:
    """rosbags' AnyReader: ROS1 with index, ROS2 sqlite3/mcap."""

    def __init__(self, path: Path, storage: str):
        self.storage = storage
        self.notes: list[str] = []
        self.read_error: str | None = None
        # A ROS1 bag carries every message definition; a ROS2 bag from before Iron may not, and
        # is then read with Humble's (loading that typestore costs start-up time).
        default = None if storage == "ros1" else get_typestore(Stores.ROS2_HUMBLE)
        self._reader = AnyReader([path], default_typestore=default)
        self._reader.open()
        self.topics = {name: (info.msgtype, int(info.msgcount)) for name, info in self._reader.topics.items()}
        self.start_ns = int(self._reader.start_time) if self.topics else 0
        self.end_ns = int(self._reader.end_time) if self.topics else 0

    def raw(self, names, start_ns=None, stop_ns=None) -> Iterator[tuple[str, str, int, bytes]]:
        conns = [c for c in self._reader.connections if c.topic in set(names)]
        if not conns:
            return
        it = self._reader.messages(connections=conns, start=start_ns, stop=stop_ns)
        while True:
            try:
                conn, t_ns, data = next(it)
            except StopIteration:
                return
            except _READ_ERRORS as err:
                self.read_error = f"{type(err).__name__}: {err}"
                return
            yield conn.topic, conn.msgtype, int(t_ns), data

    def heads(self, names, start_ns=None, stop_ns=None, nbytes: int = HEAD_BYTES):
        """As ``raw``, with at least each message's first ``nbytes``. From a ROS1 bag whose chunks
        are all stored uncompressed, only those bytes, read where the index puts them without
        reading the rest of the chunk: a stamp check over ten 128-beam scans then reads bytes
        instead of 116 MB. Other bags, and the rest of a bag from a record that is not where
        the index says, come whole through ``raw``."""
        ros1 = _uncompressed_ros1(self._reader)
        try:
            f = open(ros1.path, "rb") if ros1 is not None else None  # noqa: SIM115 - closed below
        except OSError:
            f = None
        if f is None:
            yield from self.raw(names, start_ns, stop_ns)
            return
        conns = [c for c in ros1.connections if c.topic in set(names)]
        by_id = {c.id: c for c in conns}
        last_ns, at_last = None, 0  # raw from last_ns would yield at_last messages again
        try:
            with f:
                for entry in heapq.merge(*(ros1.indexes[c.id] for c in conns)):
                    if start_ns is not None and entry.time < start_ns:
                        continue
                    if stop_ns is not None and entry.time >= stop_ns:
                        return
                    try:
                        conn_id, head = _ros1_message_head(
                            f, ros1.chunks[entry.chunk_pos].datapos + entry.offset, entry.time, nbytes
                        )
                        if conn_id not in by_id:
                            raise ValueError(f"connection {conn_id} where the index has {names}")
                    except (ValueError, struct.error, Ros1ReaderError):
                        break
                    at_last = at_last + 1 if entry.time == last_ns else 1
                    last_ns = entry.time
                    yield by_id[conn_id].topic, by_id[conn_id].msgtype, int(entry.time), head
                else:
                    return
        except _READ_ERRORS as err:
            self.read_error = f"{type(err).__name__}: {err}"
            return
        # rosbags' reader from there, in the same order (both merge the same indexes)
        rest = self.raw(names, entry.time, stop_ns)
        for _ in range(at_last if last_ns == entry.time else 0):
            next(rest, None)
        yield from rest

    def deserialize(self, data: bytes, msgtype: str):
        return self._reader.deserialize(data, msgtype)

    def close(self) -> None:
        self._reader.close()


PEEK_MAX_STAMP_OFFSET_NS = 60 * 10**9
_ROS1_HEADER_MAX = 4096  # a message data record's header is three short fields (op, conn, time)


def _uncompressed_ros1(reader):
    """The rosbags ROS1 reader behind ``reader`` when it is one bag whose chunks are all stored
    uncompressed; else None."""
    readers = getattr(reader, "readers", [])
    if len(readers) != 1 or not isinstance(readers[0], Ros1Reader):
        return None
    none = ros1_decompressors["none"]
    return readers[0] if all(c.decompressor is none for c in readers[0].chunks.values()) else None


def _ros1_message_head(f, pos: int, time_ns: int, nbytes: int) -> tuple[int, bytes]:
    """(connection id, first ``nbytes`` of the data) of the message data record at file offset
    ``pos`` (inside an uncompressed chunk, where the index points it, with the index's record
    time ``time_ns``), its header parsed by rosbags; ValueError or rosbags' ReaderError when
    another record is there."""
    f.seek(pos)
    if struct.unpack("<I", f.read(4))[0] > _ROS1_HEADER_MAX:  # garbage: do not read it all
        raise ValueError(f"bag record at byte {pos} is not message data")
    f.seek(pos)
    header = Ros1Header.read(f, Ros1RecordType.MSGDATA)
    data_len = struct.unpack("<I", f.read(4))[0]
    if header.get_time("time") != time_ns:
        raise ValueError(f"bag record at byte {pos} is not the message the index names")
    return header.get_uint32("conn"), f.read(min(nbytes, data_len))


def _peek_stamp_ns(data: bytes, record_ns: int, cdr: bool) -> int | None:
    """Header stamp of a serialised message without decoding it, or None when unsure. ROS1
    (seq, secs, nsecs) and little-endian CDR (4-byte encapsulation, sec, nanosec) both put the
    stamp at bytes 4-12."""
    if len(data) < 12 or (cdr and data[1] != 1):
        return None
    sec, nsec = struct.unpack_from("<II", data, 4)
    stamp_ns = sec * 1_000_000_000 + nsec
    # A header without seq (ROS2 definitions written to a ROS1 bag) puts other bytes here: trust
    # the peek only when it lands near the record time, else the caller decodes the message.
    if nsec >= 1_000_000_000 or abs(stamp_ns - record_ns) > PEEK_MAX_STAMP_OFFSET_NS:
        return None
    return stamp_ns


def open_source(path: str | Path):
    """Open a bag for streaming; raises BagError with one line saying what was expected."""
    p = Path(path)
    if not p.exists():
        raise BagError(f"{p}: path does not exist; {EXPECTED}")
    if p.is_file() and p.suffix in (".db3", ".mcap"):
        if not (p.parent / "metadata.yaml").is_file():
            raise BagError(
                f"{p}: a ROS2 {p.suffix} storage file without the bag folder's metadata.yaml; recreate it "
                f"with 'ros2 bag reindex {p.parent}' and pass the folder; {EXPECTED}"
            )
        p = p.parent
    if not p.is_file() and not p.is_dir():
        raise BagError(f"{p}: not a regular file or a folder (a FIFO or device?); {EXPECTED}")
    if p.is_file():
        with p.open("rb") as f:
            magic = f.read(len(ROS1_MAGIC))
        if magic != ROS1_MAGIC:
            from lio.io.carmen import is_carmen_log

            if is_carmen_log(p):
                raise LaserScanBag(
                    f"{p}: a CARMEN laser log (2D); `lio run` maps it with the 2D pipeline (slam2d)", "FLASER"
                )
            raise BagError(f"{p}: not a ROS1 bag (no '#ROSBAG V2.0' header); {EXPECTED}")
        if p.suffix != ".bag":  # AnyReader tells ROS1 from ROS2 by the '.bag' suffix
            return Ros1Scan(p, "file name does not end in .bag (e.g. a .bag.active left by a crash)")
        try:
            return _AnySource(p, "ros1")
        except AnyReaderError as err:
            return Ros1Scan(p, f"rosbags cannot use its index ({err})")
    meta_path = p / "metadata.yaml"
    if not meta_path.is_file():
        raise BagError(
            f"{p}: folder without metadata.yaml (run 'ros2 bag reindex' on it if it is a ROS2 bag); {EXPECTED}"
        )
    try:
        meta = yaml.safe_load(meta_path.read_text(encoding="utf-8"))["rosbag2_bagfile_information"]
        storage = str(meta["storage_identifier"])
    except UnicodeDecodeError:
        raise BagError(f"{meta_path}: not a text file, so not a rosbag2 metadata file; {EXPECTED}") from None
    except RecursionError:
        raise BagError(f"{meta_path}: nested too deeply to be a rosbag2 metadata file; {EXPECTED}") from None
    except (yaml.YAMLError, KeyError, TypeError) as err:
        why = " ".join(str(err).split())[:160]  # the parser's message spans lines, with a caret
        raise BagError(f"{meta_path}: not a rosbag2 metadata file ({type(err).__name__}: {why}); {EXPECTED}") from None
    if storage not in ("sqlite3", "mcap"):
        raise BagError(f"{p}: storage '{storage}' is not supported; {EXPECTED}")
    try:
        return _AnySource(p, f"ros2-{storage}")
    except (AnyReaderError, FileNotFoundError) as err:
        files = [p / name for name in meta.get("relative_file_paths", [])]
        if storage == "sqlite3" and len(files) == 1 and files[0].is_file():
            return Db3Salvage(p, files[0], meta, f"rosbags cannot open it ({err})")
        hint = "; try 'mcap recover' on the file" if storage == "mcap" else ""
        raise BagError(f"{p}: ROS2 bag not readable ({err}){hint}; {EXPECTED}") from None


def bag_kind(path, topics: Topics, sensor: Sensor) -> str:
    """ "3d" (PointCloud2) or "2d" (LaserScan) for a bag whose topics resolve with the config,
    after opening it (its index or metadata only); BagError or TopicError otherwise."""
    from lio.errors import LaserScanBag

    try:
        with BagReader(path, topics, sensor):
            return "3d"
    except LaserScanBag:
        return "2d"


# --- the reader the pipeline uses -----------------------------------------------------------


class BagReader:
    """Stream Scan / ImuSample / GpsFix / GpsOdom from a bag, in bag order, bounded memory.

    ``stats`` counts what was read and skipped (by reason) and holds the warnings given.
    """

    def __init__(self, path: str | Path, topics: Topics, sensor: Sensor, source=None):
        """``source``: ``open_source(path)``'s answer when it was opened already (the bag helper)."""
        self.path = Path(path)
        self.sensor = sensor
        self.stats = BagStats()
        self.decode = DecodeStats()  # per-point findings of this reader's scans
        self.imu_clock_offset_ns = 0  # subtracted from IMU stamps (see measure_clock_offset)
        self._fast_imu: dict[str, bool] = {}  # per IMU topic: read in place (_raw_imu), once checked
        self._source = source if source is not None else open_source(self.path)
        try:
            for note in self._source.notes:
                self._warn(note)
            self._resolve(topics)
        except BaseException:
            self.close()
            raise

    def _warn(self, message: str) -> None:
        self.stats.warnings.append(message)
        log.warning(message)

    def _of_type(self, types) -> list[str]:
        return sorted(t for t, (typ, _) in self.topics.items() if typ in types)

    def _resolve(self, topics: Topics) -> None:
        scan = laser_topic(self.topics, topics.pointcloud)
        if scan is not None:
            raise LaserScanBag(
                f"{self.path}: the LiDAR topic '{scan}' is a sensor_msgs/LaserScan; `lio run` maps it with the 2D "
                "pipeline (slam2d), and this command maps 3D PointCloud2 bags only",
                scan,
            )
        pc = match_topic(topics.pointcloud, self.topics)
        if pc is None:
            clouds, scans = self._of_type((POINTCLOUD2,)), self._of_type((LASERSCAN,))
            held = "" if clouds or scans else f"; the bag holds only {self._listing()}"
            raise TopicError(
                f"LiDAR topic '{topics.pointcloud}' is not in {self.path}; PointCloud2 topics in the bag: "
                f"{clouds or 'none'}, LaserScan topics: {scans or 'none'}{held} "
                "(set topics.pointcloud / pointCloudTopic)"
            )
        self._check_type(pc, (POINTCLOUD2,), "topics.pointcloud")
        imu = match_topic(topics.imu, self.topics)
        if imu is None:
            self._warn(
                f"IMU topic '{topics.imu}' is not in the bag (Imu topics: {self._of_type((IMU,)) or 'none'}); "
                "running without IMU"
            )
        else:
            self._check_type(imu, (IMU,), "topics.imu")
        gps = match_topic(topics.gps, self.topics)
        fixes = self._of_type((NAVSATFIX,))
        if gps is None and topics.gps.strip("/") == LIOSAM_NAVSAT_ODOMETRY_TOPIC and len(fixes) == 1:
            # LIO-SAM's odometry/gps is robot_localization's navsat_transform output, made from
            # the bag's NavSatFix while LIO-SAM runs; we convert that NavSatFix ourselves.
            gps = fixes[0]
            self._warn(
                f"GPS topic '{topics.gps}' (robot_localization's output in LIO-SAM) is not in the bag: "
                f"using its NavSatFix topic '{gps}' directly"
            )
        if gps is None:
            if topics.gps.strip("/") == LIOSAM_GPS_OFF_TOPIC:
                self._warn(
                    f"GPS topic '{topics.gps}' (LIO-SAM's default, which switches GPS off) is not in the bag: "
                    "GPS not used"
                )
            else:
                self._warn(
                    f"GPS topic '{topics.gps}' is not in the bag (NavSatFix/Odometry topics: "
                    f"{self._of_type(GPS_TYPES) or 'none'}); running without GPS"
                )
        else:
            self._check_type(gps, GPS_TYPES, "topics.gps")
        self._kind = {pc: "scan"}
        if imu is not None:
            self._kind[imu] = "imu"
        if gps is not None:
            self._kind[gps] = "gps"

    def _listing(self, most: int = 6) -> str:
        items = [f"{t} ({typ.split('/')[-1]}, {n} msgs)" for t, (typ, n) in sorted(self.topics.items())]
        return ", ".join(items[:most]) + (", ..." if len(items) > most else "") if items else "no topics"

    def _check_type(self, topic: str, types, key: str) -> None:
        have = self.topics[topic][0]
        if have not in types:
            raise TopicError(f"topic '{topic}' ({key}) has type {have}, expected {' or '.join(types)}")

    @property
    def topics(self) -> dict[str, tuple[str, int]]:
        """Every topic in the bag: name -> (message type, message count)."""
        return self._source.topics

    def topic_count(self, kind: str) -> int:
        """Messages the bag's index lists for the topic read as ``kind`` (scan, imu, gps)."""
        return sum(self.topics[t][1] for t, k in self._kind.items() if k == kind)

    @property
    def has_imu(self) -> bool:
        return "imu" in self._kind.values()

    @property
    def has_gps(self) -> bool:
        return "gps" in self._kind.values()

    @property
    def gps_type(self) -> str | None:
        """The GPS topic's message type (NavSatFix or Odometry), None without GPS."""
        topics = [t for t, k in self._kind.items() if k == "gps"]
        return self.topics[topics[0]][0] if topics else None

    @property
    def start_s(self) -> float:
        return self._source.start_ns * 1e-9

    @property
    def duration_s(self) -> float:
        return max(self._source.end_ns - self._source.start_ns, 0) * 1e-9

    def messages(
        self,
        start_s: float | None = None,
        duration_s: float | None = None,
        scan_gate: Callable[[int], bool] | None = None,
    ) -> Iterator[Scan | ImuSample | GpsFix | GpsOdom]:
        """Records in bag order. ``start_s`` is an offset from the bag start, ``duration_s`` a length (s).

        ``scan_gate(stamp_ns)``, when given, is asked about each PointCloud2 before it is
        decoded (its header stamp is read from the raw bytes); False skips the scan unread.
        """
        start_ns = self._source.start_ns + int(round(start_s * 1e9)) if start_s is not None else None
        stop_ns = None
        if duration_s is not None:
            first_ns = start_ns if start_ns is not None else self._source.start_ns
            if duration_s * 1e9 <= self._source.end_ns - first_ns:  # else: to the end of the bag
                stop_ns = first_ns + int(round(duration_s * 1e9))
        last_imu_ns: dict[str, int] = {}
        last_record_ns = None
        for topic, msgtype, record_ns, data in self._source.raw(list(self._kind), start_ns, stop_ns):
            last_record_ns = record_ns
            kind = self._kind[topic]
            gated = False
            if scan_gate is not None and kind == "scan":
                stamp_ns = _peek_stamp_ns(data, record_ns, cdr=self._source.storage != "ros1")
                if stamp_ns is not None:
                    if not scan_gate(stamp_ns):
                        continue
                    gated = True
            msg = self._imu_in_place(topic, data, msgtype) if kind == "imu" else None
            if msg is None:
                try:
                    msg = self._source.deserialize(data, msgtype)
                except Exception as err:  # noqa: BLE001 - rosbags raises several types for one corrupt message
                    self._skip("undecodable", f"message on {topic} at {record_ns * 1e-9:.3f} s not decodable ({err})")
                    continue
                if (
                    scan_gate is not None
                    and kind == "scan"
                    and not gated
                    and not scan_gate(ros_stamp_ns(msg.header, record_ns))
                ):
                    continue
                if kind == "imu":
                    msg = RawImu.of(msg)
            record = getattr(self, f"_{kind}")(msg, record_ns, topic, last_imu_ns)
            if record is not None:
                self.stats.messages[kind] = self.stats.messages.get(kind, 0) + 1
                yield record
        if self._source.read_error is not None:
            at_s = (last_record_ns if last_record_ns is not None else self._source.start_ns) * 1e-9
            self.stats.truncated_at_s = at_s
            offset_s = at_s - self.start_s
            self._warn(
                f"{self.path}: reading stopped {offset_s:.3f} s into the bag (t = {at_s:.3f} s), the rest "
                f"is not readable ({self._source.read_error})"
            )
            self._source.read_error = None

    def gps_records(self, start_s: float | None = None, duration_s: float | None = None) -> Iterator[GpsFix | GpsOdom]:
        """The GPS topic's records alone, in bag order (undecodable and NaN messages left out),
        for the checks before a run; the run's own counts are not touched."""
        topics = [t for t, k in self._kind.items() if k == "gps"]
        start_ns = self._source.start_ns + int(round((start_s or 0.0) * 1e9))
        stop_ns = None if duration_s is None else start_ns + int(round(duration_s * 1e9))
        for _topic, msgtype, record_ns, data in self._source.raw(topics, start_ns, stop_ns):
            try:
                msg = self._source.deserialize(data, msgtype)
            except Exception:  # noqa: BLE001 - rosbags raises several types for one corrupt message
                continue
            record = gps_record(msg, ros_stamp_ns(msg.header, record_ns))
            if record is not None:
                yield record
        self._source.read_error = None  # the run reports an unreadable part itself

    def _repaired(self, reason: str, message: str) -> None:
        self.stats.repaired[reason] = self.stats.repaired.get(reason, 0) + 1
        if self.stats.repaired[reason] == 1:
            self._warn(message)

    def raw_stamps(
        self, kinds: tuple[str, ...], start_s: float | None, window_s: float
    ) -> Iterator[tuple[str, int, int]]:
        """(kind, record_ns, header stamp ns) of the messages of ``kinds`` in ``window_s`` from
        ``start_s`` (offset, s), read from the raw bytes without decoding."""
        topics = [t for t, k in self._kind.items() if k in kinds]
        start_ns = self._source.start_ns + (int(round(start_s * 1e9)) if start_s else 0)
        cdr = self._source.storage != "ros1"
        try:
            read = getattr(self._source, "heads", self._source.raw)  # the first bytes are enough
            for topic, _, record_ns, data in read(topics, start_ns, start_ns + int(window_s * 1e9)):
                stamp = _peek_stamp_ns(data, record_ns, cdr)
                if stamp is None and len(data) >= 12 and (not cdr or data[1] == 1):
                    sec, nsec = struct.unpack_from("<II", data, 4)  # far from the record time: still a stamp
                    stamp = sec * 1_000_000_000 + nsec if nsec < 1_000_000_000 and sec else None
                if stamp:
                    yield self._kind[topic], record_ns, stamp
        finally:  # also when the caller stops early
            self._source.read_error = None

    def use_imu_clock_offset(self, offset_ns: int, message: str) -> None:
        """From now on IMU stamps are moved by ``-offset_ns`` onto the LiDAR clock."""
        self.imu_clock_offset_ns = int(offset_ns)
        self._warn(message)

    @property
    def warnings(self) -> list[str]:
        """Everything the reader and the decoder warned about, once each."""
        return [*self.stats.warnings, *self.decode.warnings]

    def report(self) -> dict:
        """The bag_stats section of report.json."""
        s = self.stats
        return {
            "messages": dict(s.messages),
            "skipped": dict(s.skipped),
            "repaired": dict(s.repaired),
            "points": dict(self.decode.counts),
            "truncated_at_s": s.truncated_at_s,
        }

    def first_scan(self, start_s: float | None = None) -> Scan | None:
        """The first decodable PointCloud2 from ``start_s`` (offset, s), for checks before a run;
        None when there is none. Nothing is counted or warned: the run reads it again."""
        topic = next(t for t, k in self._kind.items() if k == "scan")
        start_ns = self._source.start_ns + int(round(start_s * 1e9)) if start_s else None
        for _, msgtype, record_ns, data in self._source.raw([topic], start_ns, None):
            try:
                msg = self._source.deserialize(data, msgtype)
            except Exception:  # noqa: BLE001 - the run counts and reports undecodable messages
                continue
            stamp_ns = header_stamp_ns(msg.header)
            scan = decode_pointcloud2(msg, self.sensor, stamp_ns or int(record_ns), DecodeStats(quiet=True))
            self._source.read_error = None
            return scan
        self._source.read_error = None
        return None

    def xyz_at(self, offsets_s) -> list[np.ndarray]:
        """The finite points (N,3 float64, sensor frame) of the first decodable PointCloud2 at
        or after each offset (s from the bag's start), for checks before a run; nothing else
        is decoded, counted or warned (the run reads them again)."""
        from lio.io.pointcloud import read_points

        topic = next(t for t, k in self._kind.items() if k == "scan")
        out = []
        for offset_s in offsets_s:
            start_ns = self._source.start_ns + int(round(offset_s * 1e9))
            for _, msgtype, _, data in self._source.raw([topic], start_ns, None):
                try:
                    points, _ = read_points(self._source.deserialize(data, msgtype))
                except Exception:  # noqa: BLE001 - the run counts and reports undecodable messages
                    continue
                # Column by column: a reduction along rows of three is slow in numpy.
                x, y, z = (np.asarray(points[axis], dtype=np.float64) for axis in "xyz")
                keep = np.isfinite(x) & np.isfinite(y) & np.isfinite(z) & ((x != 0.0) | (y != 0.0) | (z != 0.0))
                out.append(np.column_stack([x[keep], y[keep], z[keep]]))
                break
        self._source.read_error = None
        return out

    def _skip(self, reason: str, message: str | None = None) -> None:
        self.stats.skipped[reason] = self.stats.skipped.get(reason, 0) + 1
        if message and self.stats.skipped[reason] == 1:
            self._warn(message)

    def _zero_stamp(self, kind: str, topic: str, what: str) -> None:
        self._repaired(
            f"{kind}_zero_stamp",
            f"{topic}: header stamps are zero (the driver never set them): using the "
            f"bag's record time instead, {what}; accuracy suffers from the recording "
            "latency, fix the driver's stamps if you can",
        )

    def _scan(self, msg, record_ns, topic, _):
        stamp_ns = header_stamp_ns(msg.header)
        from_record = stamp_ns == 0
        if from_record:
            self._zero_stamp("scan", topic, "taken as the time of each sweep's last point")
            stamp_ns = int(record_ns)
        scan = decode_pointcloud2(msg, self.sensor, stamp_ns, self.decode, stamp_from_record=from_record)
        if len(scan) == 0:
            self._skip("scan_empty", f"PointCloud2 on {topic} at {record_ns * 1e-9:.3f} s has no finite points")
            return None
        return scan

    def _imu_in_place(self, topic: str, data, msgtype: str) -> RawImu | None:
        """The IMU message read from its bytes (``_raw_imu``), or None for rosbags to decode it.
        The topic's first message decides: it is read in place from then on only if rosbags
        decodes it to the same values."""
        fast = self._fast_imu.get(topic)
        if fast is False:
            return None
        raw = _raw_imu(data, cdr=self._source.storage != "ros1")
        if fast is None:
            self._fast_imu[topic] = raw is not None and self._same_as_rosbags(raw, data, msgtype)
            return raw if self._fast_imu[topic] else None
        return raw

    def _same_as_rosbags(self, raw: RawImu, data, msgtype: str) -> bool:
        try:
            msg = RawImu.of(self._source.deserialize(data, msgtype))
        except Exception:  # noqa: BLE001 - undecodable: the usual path reports it
            return False
        return raw.stamp_ns == msg.stamp_ns and np.array_equal(raw.values, msg.values, equal_nan=True)

    def _imu(self, msg: RawImu, record_ns, topic, last_imu_ns):
        stamp_ns = msg.stamp_ns
        if stamp_ns == 0:
            self._zero_stamp("imu", topic, "taken as each sample's time")
            stamp_ns = int(record_ns)
        else:
            stamp_ns -= self.imu_clock_offset_ns
        last = last_imu_ns.get(topic)
        if last is not None and stamp_ns <= last:
            self._skip("imu_duplicate" if stamp_ns == last else "imu_backwards")
            return None
        sample = imu_sample(msg, stamp_ns)
        if sample is None:
            self._skip("imu_nan")
            return None
        last_imu_ns[topic] = stamp_ns
        return sample

    def _gps(self, msg, record_ns, topic, _):
        record = gps_record(msg, ros_stamp_ns(msg.header, record_ns))
        if record is None:
            self._skip("gps_nan")
        return record

    def close(self) -> None:
        if getattr(self, "_source", None) is not None:
            self._source.close()
            self._source = None

    def __enter__(self) -> BagReader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# sensor_msgs/Imu after its header: 37 float64, each field at its offset in ``RawImu.values``.
_IMU_FLOATS = 37
_ORIENTATION, _ORIENTATION_COV0, _GYR, _ACC = slice(0, 4), 4, slice(13, 16), slice(25, 28)


class RawImu(NamedTuple):
    """What the run takes from a sensor_msgs/Imu: its header stamp and the 37 float64 of its
    body (orientation xyzw, orientation_covariance, angular_velocity and its covariance,
    linear_acceleration and its covariance), in message order."""

    stamp_ns: int
    values: np.ndarray  # (37,) float64

    @classmethod
    def of(cls, msg) -> RawImu:
        """From a message rosbags decoded."""
        q, w, a = msg.orientation, msg.angular_velocity, msg.linear_acceleration
        values = np.concatenate(
            [
                [q.x, q.y, q.z, q.w],
                np.asarray(msg.orientation_covariance, dtype=np.float64).reshape(9),
                [w.x, w.y, w.z],
                np.asarray(msg.angular_velocity_covariance, dtype=np.float64).reshape(9),
                [a.x, a.y, a.z],
                np.asarray(msg.linear_acceleration_covariance, dtype=np.float64).reshape(9),
            ]
        ).astype(np.float64)
        return cls(header_stamp_ns(msg.header), values)


def _raw_imu(data, cdr: bool) -> RawImu | None:
    """A serialised sensor_msgs/Imu read in place, without rosbags: a Python object per field
    made decoding cost ~70 us per message, more than the rest of an IMU sample's way through
    the run. ROS1: seq, secs, nsecs, frame_id, then the floats; CDR: a 4-byte encapsulation
    header, sec, nanosec, frame_id, then the floats aligned to 8 bytes. None when the bytes
    do not have exactly that layout (rosbags then decodes them)."""
    if len(data) < 16:
        return None
    if cdr:
        if data[0] != 0 or data[1] not in (0, 1):  # plain CDR, big or little endian
            return None
        order = "<" if data[1] == 1 else ">"
        sec, nsec, length = struct.unpack_from(order + "iII", data, 4)
        start = 4 + ((12 + length + 7) & ~7)  # alignment counts from after the encapsulation header
    else:
        order = "<"
        _seq, sec, nsec, length = struct.unpack_from("<IIII", data, 0)
        start = 16 + length
    if nsec >= 1_000_000_000 or len(data) != start + 8 * _IMU_FLOATS:
        return None
    values = np.frombuffer(data, dtype=order + "f8", count=_IMU_FLOATS, offset=start).astype(np.float64)
    return RawImu(sec * 1_000_000_000 + nsec, values)


def imu_sample(msg: RawImu, stamp_ns: int) -> ImuSample | None:
    """sensor_msgs/Imu (``RawImu``) as an ImuSample; None when acceleration or rate is not finite."""
    v = msg.values
    floats = v.tolist()  # the tests on Python floats: a numpy call per test cost more than the decoding
    if not all(map(math.isfinite, floats[_ACC] + floats[_GYR])):
        return None
    q = floats[_ORIENTATION]
    # ROS: orientation_covariance[0] == -1 means "no orientation estimate" (6-axis IMU).
    no_orientation = floats[_ORIENTATION_COV0] == -1 or not any(q) or not all(map(math.isfinite, q))
    quat = None
    if not no_orientation:
        quat = v[_ORIENTATION].copy()
        quat = quat / np.linalg.norm(quat)
    return ImuSample(stamp_ns, v[_ACC].copy(), v[_GYR].copy(), quat)


def gps_record(msg, stamp_ns: int) -> GpsFix | GpsOdom | None:
    """NavSatFix as a GpsFix, Odometry as a GpsOdom; None when the position is not finite."""
    if hasattr(msg, "latitude"):
        if not (np.isfinite(msg.latitude) and np.isfinite(msg.longitude)):
            return None
        cov = np.asarray(msg.position_covariance, dtype=np.float64).reshape(3, 3)
        return GpsFix(
            stamp_ns,
            float(msg.latitude),
            float(msg.longitude),
            float(msg.altitude),
            int(msg.status.status),
            cov,
            int(msg.position_covariance_type),
        )
    p = msg.pose.pose.position
    position = np.array([p.x, p.y, p.z], dtype=np.float64)
    if not np.isfinite(position).all():
        return None
    return GpsOdom(stamp_ns, position, np.asarray(msg.pose.covariance, dtype=np.float64).reshape(6, 6)[:3, :3].copy())
