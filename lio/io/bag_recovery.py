"""Recovery readers for bags that rosbags refuses: a ROS1 file without its index (a recording
that died, a ``.bag.active``), and a ROS2 sqlite3 database missing its tail. Each reads what
is on disk in order and stops cleanly at the first incomplete record (lio.io.bag uses them)."""

from __future__ import annotations

import bz2
import struct
from collections.abc import Iterator
from pathlib import Path

import apsw
import lz4.frame
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.msg import normalize_msgtype

from lio.errors import BagError

ROS1_MAGIC = b"#ROSBAG V2.0\n"
EXPECTED = "expected a ROS1 .bag file or a ROS2 bag folder with metadata.yaml and .db3/.mcap storage"


def _parse_header(buf) -> dict[str, bytes]:
    fields, pos = {}, 0
    while pos + 4 <= len(buf):
        (size,) = struct.unpack_from("<I", buf, pos)
        name, _, value = bytes(buf[pos + 4 : pos + 4 + size]).partition(b"=")
        fields[name.decode(errors="replace")] = value
        pos += 4 + size
    return fields


def _records(buf) -> Iterator[tuple[dict[str, bytes], memoryview, int]]:
    """ROS1 records (header, data, end offset) in a byte buffer; stops at the first incomplete one."""
    view, pos = memoryview(buf), 0
    while pos + 4 <= len(view):
        (hlen,) = struct.unpack_from("<I", view, pos)
        if pos + 8 + hlen > len(view):
            return
        header = _parse_header(view[pos + 4 : pos + 4 + hlen])
        (dlen,) = struct.unpack_from("<I", view, pos + 4 + hlen)
        start = pos + 8 + hlen
        if start + dlen > len(view):
            return
        yield header, view[start : start + dlen], start + dlen
        pos = start + dlen


class Ros1Scan:
    """ROS1 bag read chunk by chunk from the start, for bags whose index is missing or cut off.

    A first pass lists connections and counts (one chunk in memory at a time); messages come in
    the order they were written. Reading stops cleanly at the first incomplete record.
    """

    _DECOMPRESS = {"none": lambda data: data, "bz2": bz2.decompress, "lz4": lz4.frame.decompress}

    def __init__(self, path: Path, why: str):
        self.storage = "ros1"
        self.path = path
        self.read_error: str | None = None
        self._conns: dict[int, tuple[str, str, str]] = {}
        counts: dict[int, int] = {}
        first_ns = last_ns = None
        for conn, t_ns, _ in self._scan(None, register=True):
            counts[conn] = counts.get(conn, 0) + 1
            first_ns = t_ns if first_ns is None else min(first_ns, t_ns)
            last_ns = t_ns if last_ns is None else max(last_ns, t_ns)
        self.start_ns = first_ns or 0
        self.end_ns = (last_ns or 0) + 1
        self.cut = self.read_error
        self.read_error = None
        self.topics = {}
        for cid, (topic, msgtype, _) in self._conns.items():
            old = self.topics.get(topic, (msgtype, 0))
            self.topics[topic] = (msgtype, old[1] + counts.get(cid, 0))
        self.notes = [f"{path}: {why}; read sequentially chunk by chunk"]
        if self.cut:
            self.notes.append(
                f"{path}: bag is truncated ({self.cut}); the readable part is "
                f"{(self.end_ns - self.start_ns) * 1e-9:.3f} s long"
            )
        types = {}
        for _topic, msgtype, msgdef in self._conns.values():
            types.update(get_types_from_msg(msgdef, msgtype))
        self._typestore = get_typestore(Stores.EMPTY)
        self._typestore.register(types)

    def _scan(self, wanted: set[int] | None, register: bool = False) -> Iterator[tuple[int, int, memoryview]]:
        with self.path.open("rb") as f:
            f.read(len(ROS1_MAGIC))
            while True:
                head = f.read(4)
                if len(head) < 4:
                    if head:
                        self.read_error = "file ends inside a record"
                    return
                (hlen,) = struct.unpack("<I", head)
                hbytes = f.read(hlen)
                dlen_bytes = f.read(4)
                if len(hbytes) < hlen or len(dlen_bytes) < 4:
                    self.read_error = "file ends inside a record header"
                    return
                header = _parse_header(hbytes)
                (dlen,) = struct.unpack("<I", dlen_bytes)
                op = header.get("op", b"\0")[0]
                if op == 7 and register:  # connection record of the index section
                    self._add_connection(header, f.read(dlen))
                    continue
                if op != 5:  # bag header, chunk info, index data: nothing we need
                    f.seek(dlen, 1)
                    continue
                data = f.read(dlen)
                compression = header.get("compression", b"none").decode()
                try:
                    chunk = self._DECOMPRESS[compression](data) if len(data) == dlen or compression == "none" else b""
                except (OSError, ValueError, RuntimeError, KeyError) as err:
                    self.read_error = f"chunk not readable ({err})"
                    return
                if len(data) < dlen and compression != "none":
                    self.read_error = "file ends inside a compressed chunk"
                    return
                seen = 0
                for rec, payload, seen in _records(chunk):  # noqa: B007 - the last end offset is used below
                    rop = rec.get("op", b"\0")[0]
                    if rop == 7 and register:
                        self._add_connection(rec, payload)
                    elif rop == 2:
                        conn = struct.unpack("<I", rec["conn"])[0]
                        sec, nsec = struct.unpack("<II", rec["time"])
                        if wanted is None or conn in wanted:
                            yield conn, sec * 10**9 + nsec, payload
                if len(data) < dlen or seen < len(chunk):
                    self.read_error = "file ends inside a chunk"
                    return

    def _add_connection(self, header: dict[str, bytes], payload) -> None:
        conn = struct.unpack("<I", header["conn"])[0]
        if conn not in self._conns:
            info = _parse_header(payload)
            topic = header["topic"].decode()
            self._conns[conn] = (
                topic,
                normalize_msgtype(info["type"].decode()),
                info.get("message_definition", b"").decode(),
            )

    def raw(self, names, start_ns=None, stop_ns=None) -> Iterator[tuple[str, str, int, bytes]]:
        wanted = {cid for cid, (topic, _, _) in self._conns.items() if topic in set(names)}
        for conn, t_ns, payload in self._scan(wanted):
            if start_ns is not None and t_ns < start_ns:
                continue
            if stop_ns is not None and t_ns >= stop_ns:
                return
            topic, msgtype, _ = self._conns[conn]
            yield topic, msgtype, t_ns, bytes(payload)

    def deserialize(self, data: bytes, msgtype: str):
        return self._typestore.deserialize_ros1(data, msgtype)

    def close(self) -> None:
        pass


class Db3Salvage:
    """ROS2 sqlite3 bag whose file lost its tail: rosbags (and sqlite) refuse it as malformed
    because page 1 still declares the full page count. A read-only VFS reports the pages that
    are really there; rows then come in insertion (rowid) order until the first missing page."""

    def __init__(self, folder: Path, db3: Path, meta: dict, why: str):
        self.storage = "ros2-sqlite3"
        self.read_error: str | None = None
        with db3.open("rb") as f:
            head = f.read(100)
        page_size = struct.unpack(">H", head[16:18])[0] if len(head) >= 100 else 0
        page_size = 65536 if page_size == 1 else page_size
        if page_size == 0:
            raise BagError(f"{db3}: not an sqlite3 database ({why}); {EXPECTED}")
        pages = db3.stat().st_size // page_size
        self._vfs = _PageCountVfs(f"lio_db3_{id(self)}", pages)
        try:
            self._db = apsw.Connection(
                f"file:{db3}?immutable=1", flags=apsw.SQLITE_OPEN_READONLY | apsw.SQLITE_OPEN_URI, vfs=self._vfs.name
            )
            rows = list(self._db.execute("SELECT id, name, type FROM topics"))
        except apsw.Error as err:
            self._vfs.unregister()
            raise BagError(f"{folder}: database not readable even in recovery mode ({err}); {EXPECTED}") from None
        self._ids = {int(i): (name, typ) for i, name, typ in rows}
        # The metadata's counts describe the whole recording; count what is really readable.
        counts: dict[str, int] = {}
        try:
            for (topic_id,) in self._db.execute("SELECT topic_id FROM messages ORDER BY id"):
                name = self._ids.get(int(topic_id), (None,))[0]
                counts[name] = counts.get(name, 0) + 1
        except apsw.Error:
            pass
        self.topics = {name: (typ, counts.get(name, 0)) for name, typ in self._ids.values()}
        self.start_ns = int(meta.get("starting_time", {}).get("nanoseconds_since_epoch", 0))
        self.end_ns = self.start_ns + int(meta.get("duration", {}).get("nanoseconds", 0))
        self._typestore = get_typestore(Stores.ROS2_HUMBLE)
        self.notes = [f"{folder}: {why}; the database looks truncated, reading the rows that are on disk"]

    def raw(self, names, start_ns=None, stop_ns=None) -> Iterator[tuple[str, str, int, bytes]]:
        ids = [i for i, (name, _) in self._ids.items() if name in set(names)]
        if not ids:
            return
        query = (
            f"SELECT topic_id, timestamp, data FROM messages WHERE topic_id IN ({','.join('?' * len(ids))}) ORDER BY id"
        )
        cursor = iter(self._db.execute(query, ids))
        while True:
            try:
                topic_id, t_ns, data = next(cursor)
            except StopIteration:
                return
            except apsw.Error as err:
                self.read_error = f"database ends here ({err})"
                return
            if start_ns is not None and t_ns < start_ns:
                continue
            if stop_ns is not None and t_ns >= stop_ns:
                continue  # rowid order is not strictly time order: keep scanning
            name, typ = self._ids[topic_id]
            yield name, typ, int(t_ns), data

    def deserialize(self, data: bytes, msgtype: str):
        return self._typestore.deserialize_cdr(data, msgtype)

    def close(self) -> None:
        self._db.close()
        self._vfs.unregister()


class _PageCountVfs(apsw.VFS):
    """Default file access, except that page 1's "database size in pages" says what is on disk."""

    def __init__(self, name: str, pages: int):
        self.pages = pages
        self.name = name
        super().__init__(name, "")

    def xOpen(self, name, flags):
        return _PageCountFile(name, flags, self.pages)


class _PageCountFile(apsw.VFSFile):
    def __init__(self, name, flags, pages: int):
        super().__init__("", name, flags)
        self._pages = pages

    def xRead(self, amount: int, offset: int) -> bytes:
        data = super().xRead(amount, offset)
        if offset <= 28 and offset + len(data) >= 32:
            patched = bytearray(data)
            patched[28 - offset : 32 - offset] = struct.pack(">I", self._pages)
            data = bytes(patched)
        return data
