"""The front end's timed read, and the plot helper process: it must change nothing but the
wall time (the same figure bytes), report a failed figure instead of raising, and leave the
figures to the run when it is gone."""

from __future__ import annotations

import os
import pickle

import numpy as np
import pytest

from lio.frontend import timed
from lio.io.records import Scan
from lio.runtime import helper_process, plot_worker
from lio.runtime.plot_worker import PlotJob, PlotWorker, draw_here


def _scan(i: int) -> Scan:
    xyz = np.full((4, 3), float(i), np.float32)
    return Scan(i, "lidar", xyz, np.zeros(4, np.float32), np.zeros(4, np.uint16), np.zeros(4, np.float32))


def test_timed_reading_keeps_the_order_and_times_each_scan():
    def messages():
        for i in range(100):
            yield _scan(i) if i % 3 == 0 else ("imu", i)

    got = list(timed(messages()))
    assert [m.stamp_ns if isinstance(m, Scan) else m[1] for m in got] == list(range(100))
    assert all(m.read_s >= 0.0 for m in got if isinstance(m, Scan))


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


def test_the_helper_shares_the_figures_with_its_copy(tmp_path):
    """The helper draws half the figures in a forked copy of itself: here the broken one goes
    to the copy, whose error comes back like any other answer."""
    jobs = _jobs(tmp_path, "shared")
    jobs = [jobs[0], jobs[2], jobs[1]]  # map.png, broken.png, trajectory.png
    mine, theirs = plot_worker._share(jobs)
    assert [j.name for j in mine] == ["map.png", "trajectory.png"] and [j.name for j in theirs] == ["broken.png"]
    with PlotWorker() as worker:
        worker.submit(jobs)
        done = worker.collect()
    assert done["map.png"] is None and done["trajectory.png"] is None
    assert done["broken.png"] is not None and not (tmp_path / "shared" / "broken.png").exists()
    here = {job.name: draw_here(job) for job in _jobs(tmp_path, "here")}
    assert here["map.png"] is None
    for name in ("map.png", "trajectory.png"):
        assert (tmp_path / "here" / name).read_bytes() == (tmp_path / "shared" / name).read_bytes()


def test_figures_are_shared_by_cost():
    jobs = [
        PlotJob(name, name, "plot_trajectory") for name in ("trajectory.png", "elevation.png", "map.png", "timing.png")
    ]
    mine, theirs = plot_worker._share(jobs)
    assert [j.name for j in mine] == ["trajectory.png", "timing.png"]  # cost 2
    assert [j.name for j in theirs] == ["elevation.png", "map.png"]  # 1.5


def test_without_a_helper_every_figure_is_drawn_in_the_run(tmp_path):
    worker = PlotWorker.in_process()
    worker.submit(_jobs(tmp_path, "in"))
    done = worker.collect()
    assert done["map.png"] is None and done["trajectory.png"] is None
    assert (tmp_path / "in" / "map.png").stat().st_size > 10_000


def test_a_helper_that_dies_leaves_the_figures_to_the_run(tmp_path):
    worker = PlotWorker()
    worker._proc.kill()  # the helper is gone before it was handed anything
    worker._proc.wait()
    worker.submit(_jobs(tmp_path, "dead"))
    done = worker.collect()
    assert done["map.png"] is None and (tmp_path / "dead" / "map.png").is_file()


def test_the_helper_runs_below_the_run_in_the_scheduler(tmp_path):
    """The plot helper loads matplotlib while the run maps: at a higher niceness, so that the
    run's kernels get the cores first."""
    with PlotWorker() as worker:
        assert worker._ready()  # its imports are done, its niceness set
        helper = os.getpriority(os.PRIO_PROCESS, worker._proc.pid)
        assert helper >= min(os.getpriority(os.PRIO_PROCESS, 0) + plot_worker.PLOT_NICENESS, 19)
        worker.submit(_jobs(tmp_path, "nice"))
        assert worker.collect()["map.png"] is None
    assert os.getpriority(os.PRIO_PROCESS, 0) < helper  # the run's own niceness is left alone


def test_skip_stops_drawing(tmp_path):
    worker = PlotWorker.in_process()
    worker.submit(_jobs(tmp_path, "skip"))
    assert worker.collect(skip=lambda: True) == {}
    assert not (tmp_path / "skip" / "map.png").exists()


def test_a_script_without_a_main_guard_runs_once(tmp_path, drive_bag):
    """The helpers start as ``python -m lio...``: a user's script that calls the API at module
    level is not run again inside them (multiprocessing's spawn would do that)."""
    import subprocess
    import sys

    out = tmp_path / "out"
    script = tmp_path / "map_my_bag.py"
    script.write_text(
        "from lio.config import load_config\n"
        "from lio.pipeline import Pipeline\n"
        "print('script ran', flush=True)\n"
        f"cfg, _ = load_config({str(drive_bag.config_yaml)!r})\n"
        "cfg.loop.enable = True\n"
        f"Pipeline(cfg).run({str(drive_bag.bag_path)!r}, {str(out)!r}, duration_s=4.0)\n"
    )
    proc = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.count("script ran") == 1
    assert (out / "map.png").is_file() and (out / "trajectory.png").is_file()


def test_imu_samples_cross_to_the_run_as_columns_and_come_back_the_same():
    """lio.runtime.bag_worker packs runs of ImuSamples into columns for the message: the same samples,
    in the same order, around the records that are not samples."""
    from lio.io.records import GpsFix, ImuRun, ImuSample
    from lio.runtime.bag_worker import _pack_imu

    rng = np.random.default_rng(2)

    def imu(stamp_ns, nine_axis=True, dtype=np.float64):
        quat = rng.normal(size=4) if nine_axis else None
        return ImuSample(stamp_ns, rng.normal(size=3).astype(dtype), rng.normal(size=3), quat)

    def unpacked(records):
        for r in records:
            if isinstance(r, ImuRun):
                for i, stamp_ns in enumerate(r.stamps_ns):
                    quat = None if r.quat_xyzw is None else r.quat_xyzw[i]
                    yield ImuSample(stamp_ns, r.acc_imu[i], r.gyr_imu[i], quat)
            else:
                yield r

    fix = GpsFix(5, 1.0, 2.0, 3.0, 0, np.eye(3))
    records = [imu(1), imu(2), imu(3, nine_axis=False), imu(4, nine_axis=False), fix, imu(6)]
    records += [imu(7, dtype=np.float32), imu(8), imu(1_700_000_000_123_456_789)]
    packed = _pack_imu(list(records))
    assert [type(r).__name__ for r in packed] == ["ImuRun", "ImuRun", "GpsFix", "ImuRun", "ImuSample", "ImuRun"]
    assert isinstance(packed[0], ImuRun) and packed[0].acc_imu.shape == (2, 3)
    assert pickle.loads(pickle.dumps(packed[0])).stamps_ns == [1, 2]  # importable where the run unpickles it
    back = list(unpacked(packed))
    assert len(back) == len(records)
    for a, b in zip(records, back):
        assert type(a) is type(b)
        if isinstance(a, ImuSample):
            assert type(b.stamp_ns) is int and b.stamp_ns == a.stamp_ns
            assert b.acc_imu.dtype == a.acc_imu.dtype and np.array_equal(a.acc_imu, b.acc_imu)
            assert np.array_equal(a.gyr_imu, b.gyr_imu)
            assert (a.quat_xyzw is None) == (b.quat_xyzw is None)
            if a.quat_xyzw is not None:
                assert np.array_equal(a.quat_xyzw, b.quat_xyzw)
        else:
            assert b is a


def test_a_later_helper_starts_at_launch_or_submit_and_never_after_close(tmp_path, monkeypatch):
    started = []
    real_start = helper_process.start

    def start(module, *args, **kwargs):
        started.append(module)
        return real_start(module, *args, **kwargs)

    monkeypatch.setattr(helper_process, "start", start)
    worker = PlotWorker(later=True)
    assert started == [] and worker._proc is None
    worker.launch()
    worker.launch()  # once
    assert started == ["lio.runtime.plot_worker"] and worker._proc is not None
    worker.close()

    submitted = PlotWorker(later=True)  # never launched: submit starts it, and it draws
    submitted.submit(_jobs(tmp_path, "submit"))
    assert started == ["lio.runtime.plot_worker"] * 2 and submitted._sent
    assert submitted.collect()["map.png"] is None

    closed = PlotWorker(later=True)
    closed.close()
    closed.launch()
    assert len(started) == 2 and closed._proc is None
    in_run = PlotWorker(start=False, later=True)
    in_run.launch()
    assert len(started) == 2


def test_the_run_starts_the_plot_and_loop_helpers_once_the_first_scan_is_mapped(drive_bag, tmp_path, monkeypatch):
    """Until the first scan is mapped their imports would only slow the run's start."""
    from lio import Pipeline, load_config
    from lio.runtime import run_control

    events = []
    real_start, real_first = helper_process.start, run_control.Timers.first_scan_mapped

    def start(module, *args, **kwargs):
        events.append(module)
        return real_start(module, *args, **kwargs)

    def first_scan_mapped(self):
        if not self.first_mapped:
            events.append("first scan mapped")
        real_first(self)

    monkeypatch.setattr(helper_process, "start", start)
    monkeypatch.setattr(run_control.Timers, "first_scan_mapped", first_scan_mapped)
    cfg, _ = load_config(drive_bag.config_yaml)
    cfg.loop.enable, cfg.mapping.threads = True, 2
    Pipeline(cfg).run(drive_bag.bag_path, tmp_path / "out", duration_s=4.0)
    first = events.index("first scan mapped")
    assert sorted(events[first + 1 :]) == ["lio.runtime.loop_worker", "lio.runtime.plot_worker"], events
    assert not {"lio.runtime.loop_worker", "lio.runtime.plot_worker"} & set(events[:first]), events
    assert (tmp_path / "out" / "trajectory.png").is_file()


def test_a_helper_that_cannot_start_leaves_the_work_to_the_run(tmp_path, monkeypatch):
    from lio.runtime.loop_worker import LoopWorker

    def cannot(module, *args, **kwargs):
        raise OSError("no processes left")

    monkeypatch.setattr(helper_process, "start", cannot)
    plots, loops = PlotWorker(), LoopWorker()
    assert plots._proc is None and not loops.alive and not loops.submit([])
    plots.submit(_jobs(tmp_path, "nostart"))
    assert plots.collect()["map.png"] is None and (tmp_path / "nostart" / "map.png").is_file()


@pytest.mark.parametrize(
    ("gps", "unloaded"),
    [(False, ("scipy.spatial", "scipy.linalg", "numba", "pymap3d")), (True, ("scipy.stats", "scipy.linalg", "numba"))],
    ids=["no-gps-no-scipy-spatial", "gps-no-scipy-stats"],
)
def test_a_run_without_loops_leaves_scipy_modules_and_numba_unloaded(drive_bag, tmp_path, gps, unloaded):
    """scipy.spatial costs 0.13 s of imports (its KD-tree, Qhull and distance modules come
    with the rotations): the run's rotations come from gtsam, the keyframe search from a pass
    over the positions and small_gicp's tree; loops (scipy's KD-tree) load it. scipy.stats
    costs 0.35 s: the GPS outlier gate is gtsam's Kalman filter, not filterpy's. scipy.linalg
    (0.065-0.3 s) came with numba's first kernel call (lio.runtime.jit). numba itself (0.3 s
    with its first call) is for the 2D kernels only: the 3D path's are the compiled core.
    pymap3d (12 ms) is for GPS fixes."""
    import json
    import subprocess
    import sys

    from lio.config import load_config

    config, _ = load_config(drive_bag.config_yaml)
    config.loop.enable = False
    if not gps:
        config.topics.gps = "odometry/gpsz"  # LIO-SAM's default, not in the bag: GPS off
    cfg = tmp_path / "config.yaml"
    cfg.write_text(config.to_yaml())
    script = (
        "import sys\n"
        "from lio.commands.cli import main\n"
        f"rc = main(['run', {str(drive_bag.bag_path)!r}, '--config', {str(cfg)!r}, '--out', {str(tmp_path / 'out')!r},"
        " '-q', '--duration', '4', '--no-plots'])\n"
        f"print(rc, *(m in sys.modules for m in {unloaded!r}))\n"
    )
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert out.stdout.split()[-len(unloaded) - 1 :] == ["0"] + ["False"] * len(unloaded), out.stdout + out.stderr
    gps_report = json.loads((tmp_path / "out" / "report.json").read_text()).get("gps") or {}
    assert (gps_report.get("accepted", 0) > 10) == gps  # the gate ran on the fixes
