"""The stage timers: a clock opened inside another counts for its own stage only."""

import pytest

from lio.runtime import run_control
from lio.runtime.run_control import Timers


class _FakeClock:
    """perf_counter that moves only when told."""

    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now

    def spend(self, seconds: float) -> None:
        self.now += seconds


@pytest.fixture
def clock(monkeypatch):
    fake = _FakeClock()
    monkeypatch.setattr(run_control.time, "perf_counter", fake)
    return fake


def test_nested_clock_counts_for_its_own_stage_only(clock):
    timers = Timers()
    with timers.clock("outer"):
        clock.spend(2.0)
        with timers.clock("inner"):
            clock.spend(3.0)
            with timers.clock("innermost"):
                clock.spend(1.0)
            clock.spend(0.5)
        clock.spend(0.25)
    timers.end_scan()
    assert timers.total_s == pytest.approx({"outer": 2.25, "inner": 3.5, "innermost": 1.0})
    assert timers.per_scan_ms["outer"] == pytest.approx([2250.0])


def test_added_time_is_not_taken_from_an_open_clock(clock):
    # Time measured elsewhere (a helper's projection) is its own stage's, not the clock's.
    timers = Timers()
    with timers.clock("stage"):
        clock.spend(1.0)
        timers.add("elsewhere", 0.5)
    assert timers.total_s == pytest.approx({"stage": 1.0, "elsewhere": 0.5})


def test_clocks_one_after_another_add_up(clock):
    timers = Timers()
    for seconds in (1.0, 2.0, 4.0):
        with timers.clock("stage"):
            clock.spend(seconds)
        timers.end_scan()
    assert timers.total_s["stage"] == pytest.approx(7.0)
    assert timers.per_scan_ms["stage"] == pytest.approx([1000.0, 2000.0, 4000.0])
