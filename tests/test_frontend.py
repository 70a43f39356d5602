"""The parallel parts of a run: the front-end worker thread and the plot helper process.

Both must change nothing but the wall time: the same messages in the same order, an error raised
where it happened, no thread or process left behind, and the same figure bytes.
"""

from __future__ import annotations

import threading

import numpy as np
import pytest

from lio import frontend
from lio.frontend import PreparedScan, ReadAhead
from lio.plot_worker import PlotJob, PlotWorker, draw_here
from lio.records import Scan


def _scan(i: int) -> Scan:
    xyz = np.full((4, 3), float(i), np.float32)
    return Scan(i, "lidar", xyz, np.zeros(4, np.float32), np.zeros(4, np.uint16), np.zeros(4, np.float32))


def _messages(n: int, fail_at: int | None = None):
    """n messages, every third one a Scan and the others IMU-like tuples."""
    for i in range(n):
        if i == fail_at:
            raise ValueError(f"corrupt chunk at message {i}")
        yield _scan(i) if i % 3 == 0 else ("imu", i)


def _prepare(scan: Scan) -> PreparedScan:
    return PreparedScan(cloud=("cloud", scan.stamp_ns), chosen=("chosen", scan.stamp_ns))


def _key(msg):
    return ("scan", msg.stamp_ns, msg.prepared.cloud) if isinstance(msg, Scan) else msg


@pytest.mark.parametrize("threaded", [False, True])
def test_read_ahead_keeps_the_order_and_prepares_every_scan(threaded, monkeypatch):
    monkeypatch.setattr(frontend, "BATCH_MESSAGES", 5)  # batches end on a scan and on the size
    with ReadAhead(_messages(1000), _prepare, threaded) as ahead:
        got = [_key(m) for m in ahead]
    expected = [("scan", i, ("cloud", i)) if i % 3 == 0 else ("imu", i) for i in range(1000)]
    assert got == expected


def test_an_error_in_the_worker_is_raised_after_the_messages_before_it():
    seen = []
    with (
        pytest.raises(ValueError, match="message 500"),
        ReadAhead(_messages(1000, fail_at=500), _prepare, True) as ahead,
    ):
        for msg in ahead:
            seen.append(_key(msg))
    assert len(seen) == 500 and seen[-1] == ("imu", 499)


def test_leaving_early_stops_the_worker_and_closes_the_source():
    closed = threading.Event()

    def source():
        try:
            yield from _messages(100_000)
        finally:
            closed.set()

    before = {t.name for t in threading.enumerate()}
    with ReadAhead(source(), _prepare, True) as ahead:
        for i, _ in enumerate(ahead):
            if i == 10:
                break
    assert closed.is_set()
    assert not [t for t in threading.enumerate() if t.name == "lio-front-end" and t.name not in before]


def test_the_worker_times_reading_and_preparing():
    with ReadAhead(_messages(30), _prepare, True) as ahead:
        scans = [m for m in ahead if isinstance(m, Scan)]
    assert all(s.prepared.read_s >= 0.0 and s.prepared.projection_s >= 0.0 for s in scans)


# --- plots in a helper process ----------------------------------------------------------------------------------


def _jobs(tmp_path, sub: str) -> list[PlotJob]:
    (tmp_path / sub).mkdir()
    rng = np.random.default_rng(3)
    xyz = rng.uniform(-20, 20, (5000, 3))
    t = np.linspace(0.0, 10.0, 50)
    pos = np.column_stack([np.cos(t), np.sin(t), 0 * t]) * 10
    return [
        PlotJob("map.png", str(tmp_path / sub / "map.png"), "plot_map", (xyz,), {"title_suffix": "x"}),
        PlotJob("trajectory.png", str(tmp_path / sub / "trajectory.png"), "plot_trajectory", (pos, t)),
        PlotJob("broken.png", str(tmp_path / sub / "broken.png"), "plot_trajectory", (pos, "not times")),
    ]


def test_the_helper_draws_the_same_bytes_as_the_run(tmp_path):
    here = {job.name: draw_here(job) for job in _jobs(tmp_path, "here")}
    with PlotWorker() as worker:
        worker.submit(_jobs(tmp_path, "helper"))
        helper = worker.collect()
    assert here.keys() == helper.keys()
    assert here["map.png"] is None and helper["map.png"] is None
    assert helper["broken.png"] is not None and here["broken.png"] is not None  # an error, not a crash
    for name in ("map.png", "trajectory.png"):
        assert (tmp_path / "here" / name).read_bytes() == (tmp_path / "helper" / name).read_bytes()


def test_without_a_helper_every_figure_is_drawn_in_the_run(tmp_path):
    worker = PlotWorker.in_process()
    worker.submit(_jobs(tmp_path, "in"))
    done = worker.collect()
    assert done["map.png"] is None and done["trajectory.png"] is None
    assert (tmp_path / "in" / "map.png").stat().st_size > 10_000


def test_a_helper_that_dies_leaves_the_figures_to_the_run(tmp_path):
    worker = PlotWorker()
    worker._proc.kill()  # the helper is gone before it was handed anything
    worker._proc.join()
    worker.submit(_jobs(tmp_path, "dead"))
    done = worker.collect()
    assert done["map.png"] is None and (tmp_path / "dead" / "map.png").is_file()


def test_skip_stops_drawing(tmp_path):
    worker = PlotWorker.in_process()
    worker.submit(_jobs(tmp_path, "skip"))
    assert worker.collect(skip=lambda: True) == {}
    assert not (tmp_path / "skip" / "map.png").exists()
