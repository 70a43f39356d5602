"""Python's cyclic garbage collector paused while a process loads its modules.

Importing numpy, scipy, gtsam, pydantic and rosbags (and numba, in 2D runs) allocates about a million objects
that live as long as the process. The collector, triggered every 700 allocations, traverses
them again and again, a tenth of the import time (CHANGELOG.md). Paused while loading, then ``gc.freeze()``: what was loaded moves to the permanent
generation, so the collections of the run no longer traverse it either. Nothing computed
depends on when the collector runs.
"""

from __future__ import annotations

import gc
from collections.abc import Iterator
from contextlib import contextmanager


def pause() -> None:
    """Stop collecting until ``resume``."""
    gc.disable()


def resume() -> None:
    """Freeze what is loaded and collect again."""
    gc.freeze()
    gc.enable()


@contextmanager
def paused() -> Iterator[None]:
    """The collector paused for the block (left as it was when it was off before)."""
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        gc.freeze()
        if was_enabled:
            gc.enable()
