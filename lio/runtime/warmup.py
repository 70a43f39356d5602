"""Compile the 2D numba kernels once, when the project is set up, so that no run pays for it.

The 2D kernels (``lio.slam2d``: grid rays, GMapping's scan matcher) are compiled with
``cache=True`` on first use, for the argument types of that use, and the machine code is kept
beside the modules. ``./setup.sh`` runs this module: it maps a few seconds of a simulated
TurtleBot3 bag with both 2D methods, writing no results. The 3D path needs nothing of this:
its kernels are the compiled core, built by ``pip install``. A failure here only means the
first 2D run compiles instead.

    python -m lio.runtime.warmup
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path


def warm_up() -> float:
    """Map a short TurtleBot3 bag with both 2D methods; returns the seconds taken."""
    import logging

    logging.getLogger("lio").setLevel(logging.ERROR)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="lio-warmup-") as tmp:
        _warm_up_2d(Path(tmp) / "turtlebot")
    return time.perf_counter() - t0


def _warm_up_2d(folder: Path) -> None:
    """The 2D kernels (grid rays, GMapping's scan matcher): a few seconds of the TurtleBot3 world."""
    from lio.config import load_config
    from lio.sim.turtlebot import simulate_2d
    from lio.slam2d.run2d import run_2d

    sim = simulate_2d(folder, "turtlebot-world", seed=0, duration_s=4.0)
    cfg, _ = load_config(sim.config_yaml)
    for method in ("graphslam", "gmapping"):
        run_2d(sim.bag_path, None, cfg, method=method)


def main() -> int:
    try:
        seconds = warm_up()
    except Exception as exc:  # noqa: BLE001 - an optimisation only: say so and go on
        print(f"lio warm-up: skipped ({type(exc).__name__}: {exc}); the first run compiles its kernels instead")
        return 0
    print(f"lio warm-up: compiled kernels in {seconds:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
