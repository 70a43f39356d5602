"""The shared-memory ring that carries the bag helper's records (lio.runtime.shared_ring)."""

from __future__ import annotations

import socket
import threading
from multiprocessing.connection import Connection

import numpy as np
import pytest

from lio.runtime.shared_ring import SharedRing

pytestmark = pytest.mark.skipif(SharedRing.create(4096) is None, reason="no memfd on this system")


def _pair():
    a, b = socket.socketpair()
    return Connection(a.detach()), Connection(b.detach())


def test_messages_arrive_equal_through_a_ring_that_wraps_and_fills():
    run_ring = SharedRing.create(1 << 20)
    helper_ring = SharedRing.attach(run_ring.fd, run_ring.size)  # same memory, as in the helper
    run_conn, helper_conn = _pair()
    rng = np.random.default_rng(0)
    # 40 messages of ~0.3 MB through a 1 MB ring: it wraps, and the sender waits for the run.
    sent = [
        ("records", [rng.normal(size=(rng.integers(1000, 12000), 3)).astype(np.float32), np.arange(k)], {"k": k})
        for k in range(40)
    ]
    sender = threading.Thread(target=lambda: [helper_ring.send(helper_conn, m) for m in sent])
    sender.start()
    got = [run_ring.receive(run_conn, run_conn.recv()) for _ in sent]
    sender.join(timeout=30)
    assert not sender.is_alive()
    for (kind, arrays, meta), (kind2, arrays2, meta2) in zip(sent, got):
        assert (kind2, meta2) == (kind, meta)
        for a, b in zip(arrays, arrays2):
            np.testing.assert_array_equal(a, b)
            assert b.dtype == a.dtype and b.flags.writeable
    # Every byte the ring handed out was acknowledged: the helper could reuse it all.
    while helper_conn.poll(0):
        helper_ring._drain(helper_conn, wait=False)
    assert helper_ring._acked == helper_ring._written > run_ring.size
    for c in (run_conn, helper_conn):
        c.close()


def test_messages_too_big_for_the_ring_or_without_big_arrays_take_the_socket():
    run_ring = SharedRing.create(64 << 10)
    helper_ring = SharedRing.attach(run_ring.fd, run_ring.size)
    run_conn, helper_conn = _pair()
    big = np.arange(20_000, dtype=np.float64)  # 160 kB > half the ring
    small = np.arange(6, dtype=np.float64)  # an IMU sample's vectors: in the pickle itself
    for message in (("records", big), ("end", None), ("records", small)):
        helper_ring.send(helper_conn, message)
        raw = run_conn.recv()
        assert raw[0] != "ring"  # the whole message came through the socket
        out = run_ring.receive(run_conn, raw)
        assert out[0] == message[0]
        if message[1] is not None:
            np.testing.assert_array_equal(out[1], message[1])
    assert not helper_conn.poll(0)  # nothing to acknowledge


def test_a_ring_sized_for_the_sensor_stays_within_its_part():
    """``use(size)``: messages wrap within the first ``size`` bytes (the rest of the memfd is
    never touched), and one above half of it takes the socket."""
    from lio.runtime.shared_ring import MIN_RING_BYTES, RING_BYTES, ring_bytes

    assert MIN_RING_BYTES <= ring_bytes(16, 1800) < RING_BYTES // 2 + (1 << 20)  # VLP-16: about half
    assert ring_bytes(64, 2083) == RING_BYTES and ring_bytes(1, 1) == MIN_RING_BYTES
    run_ring = SharedRing.create(1 << 20)
    helper_ring = SharedRing.attach(run_ring.fd, run_ring.size)
    helper_ring.use(256 << 10)
    run_conn, helper_conn = _pair()
    rng = np.random.default_rng(1)
    sent = [("records", rng.normal(size=(rng.integers(2000, 8000), 3)).astype(np.float32)) for _ in range(30)]
    sent.append(("records", np.zeros(20_000)))  # 160 kB: above half of 256 kB
    sender = threading.Thread(target=lambda: [helper_ring.send(helper_conn, m) for m in sent])
    sender.start()
    ends = []
    for message in sent:
        raw = run_conn.recv()
        if raw[0] == "ring":
            ends.append(max(offset + n for offset, n in raw[2]))
        out = run_ring.receive(run_conn, raw)
        np.testing.assert_array_equal(out[1], message[1])
    sender.join(timeout=30)
    assert not sender.is_alive()
    assert len(ends) == 30 and max(ends) <= 256 << 10  # the last one came through the socket
    assert helper_ring._written > 256 << 10  # it wrapped
    with pytest.raises(RuntimeError):
        helper_ring.use(512 << 10)  # not once messages went out
    for c in (run_conn, helper_conn):
        c.close()
