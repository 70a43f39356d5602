"""Large messages from a helper process to the run through shared memory.

A scan's arrays are megabytes. Through the socket pair, the run spent its own CPU reading and
unpickling every message, and the socket's small buffer let the helper run at most one
message ahead. Here the helper pickles a message with
protocol 5: the arrays' bytes go out of band into a ring buffer in a memfd both processes map,
and only the pickle's small head and the arrays' places cross the socket. The run copies the
bytes out once (memcpy) and acknowledges them; the helper reuses that space after the
acknowledgement, so it can run ahead by as many messages as the ring holds.

Linux only (``os.memfd_create``). Where it is missing, or for a message too big for the ring,
the message goes through the socket as before; the records are the same either way.
"""

from __future__ import annotations

import mmap
import os
import pickle

RING_BYTES = 32 << 20  # the memfd's size; a run uses as much of it as its sensor needs
MIN_RING_BYTES = 8 << 20
LOOKAHEAD_SCANS = 8  # messages the helper may run ahead of the run, by the sensor's size
MESSAGE_BYTES_PER_CELL = 72  # a scan and its range image and features, per range-image cell
_ALIGN = 64
IN_BAND_BYTES = 4096  # smaller arrays travel in the pickle's head, not one by one in the ring
_RING = "ring"  # the socket message of a message in the ring
ACK = "ack"


def _aligned(n: int) -> int:
    return (n + _ALIGN - 1) // _ALIGN * _ALIGN


class SharedRing:
    """One end of the ring: ``create`` in the run, ``attach`` in the helper to the same fd."""

    def __init__(self, fd: int, size: int) -> None:
        self.fd, self.size = fd, size
        self._mm = mmap.mmap(fd, size)
        self._view = memoryview(self._mm)
        self._written = 0  # helper: bytes handed out in all (offsets are this modulo the size)
        self._acked = 0  # helper: bytes the run has copied out

    @classmethod
    def create(cls, size: int = RING_BYTES) -> SharedRing | None:
        """A new ring, or None where memfd is not available."""
        if not hasattr(os, "memfd_create"):
            return None
        try:
            fd = os.memfd_create("lio-bag-ring")  # close-on-exec: the helper gets it by pass_fds
            os.ftruncate(fd, size)
            return cls(fd, size)
        except OSError:
            return None

    @classmethod
    def attach(cls, fd: int, size: int) -> SharedRing:
        return cls(fd, size)

    def use(self, size: int) -> None:
        """Hand out only the first ``size`` bytes (at most the mapped size, and only before
        the first message). The pages past them are never touched, so they take no memory:
        a VLP-16 run needs about half of the 32 MiB an HDL-64E run does."""
        if self._written:
            raise RuntimeError("the ring's size is set before its first message")
        self.size = max(_ALIGN, min(len(self._mm), size // _ALIGN * _ALIGN))

    def close(self) -> None:
        self._view.release()
        self._mm.close()
        os.close(self.fd)

    # -- helper side -----------------------------------------------------------------------
    def send(self, conn, message) -> None:
        """Send ``message`` on ``conn``: its arrays through the ring when they fit."""
        buffers: list[pickle.PickleBuffer] = []

        def out_of_band(buffer: pickle.PickleBuffer) -> bool:
            if buffer.raw().nbytes < IN_BAND_BYTES:  # an IMU sample's vectors: in the head
                return True
            buffers.append(buffer)
            return False

        head = pickle.dumps(message, protocol=5, buffer_callback=out_of_band)
        raws = [b.raw() for b in buffers]
        need = sum(_aligned(r.nbytes) for r in raws)
        if not raws or need > self.size // 2:
            conn.send(message)
            return
        start = self._written
        if start % self.size + need > self.size:  # no wrap inside a message
            start += self.size - start % self.size
        end = start + need
        self._drain(conn, wait=False)
        while end - self._acked > self.size:
            self._drain(conn, wait=True)
        spans, offset = [], start % self.size
        for raw in raws:
            self._view[offset : offset + raw.nbytes] = raw
            spans.append((offset, raw.nbytes))
            offset += _aligned(raw.nbytes)
        self._written = end
        conn.send((_RING, head, spans, end))

    def _drain(self, conn, wait: bool) -> None:
        """Take the run's acknowledgements (all that arrived, or wait for one)."""
        while wait or conn.poll(0):
            reply = conn.recv()
            if reply is None:  # the run said goodbye while the helper waited
                raise EOFError("the run closed the connection")
            self._acked = max(self._acked, reply[1])
            wait = False

    # -- run side --------------------------------------------------------------------------
    def receive(self, conn, message):
        """The message ``conn.recv()`` returned, with its arrays copied out of the ring."""
        if not (isinstance(message, tuple) and len(message) == 4 and message[0] == _RING):
            return message
        _, head, spans, end = message
        # bytearray(view) allocates and copies in one step: a zeroed bytearray filled by slice
        # assignment took 10x longer (4-5 ms instead of 0.4 ms for a 12 MB Ouster scan).
        buffers = [bytearray(self._view[offset : offset + nbytes]) for offset, nbytes in spans]
        conn.send((ACK, end))
        return pickle.loads(head, buffers=buffers)


def ring_bytes(n_scan: int, horizon_scan: int) -> int:
    """The part of the ring a run uses: LOOKAHEAD_SCANS messages of this sensor's size, within
    [MIN_RING_BYTES, RING_BYTES]. A message above half of it goes through the socket, so a
    scan of up to 4 times the range image's cells still takes the ring (VLP-16: 15.8 MiB,
    about 9 scans of 1.8 MB; HDL-64E: all 32 MiB, 4 scans)."""
    wanted = LOOKAHEAD_SCANS * MESSAGE_BYTES_PER_CELL * max(int(n_scan), 1) * max(int(horizon_scan), 1)
    return int(min(RING_BYTES, max(MIN_RING_BYTES, wanted)))
