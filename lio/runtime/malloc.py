"""The C allocator's thresholds for this program's arrays (glibc only).

By default glibc serves an allocation over 128 KiB (rising with use) with a fresh ``mmap`` and
gives it back on free, and returns the heap's free top to the system beyond 128 KiB. A run
allocates and frees arrays of megabytes for every scan (range images, voxel grids, the local
map's rebuilds), so each one came back as new pages to be faulted in and zeroed by the
kernel, a cost measured on the VLP-16 drive (CHANGELOG.md).
With the thresholds raised, freed arrays are reused from the heap. The results do not change;
the process keeps up to ``TRIM_THRESHOLD_B`` of freed heap.
"""

from __future__ import annotations

import ctypes
import sys

M_TRIM_THRESHOLD = -1  # mallopt parameters, from glibc's malloc.h
M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD_B = 256 << 20  # larger allocations (whole-map assembly) still get their own mapping
TRIM_THRESHOLD_B = 64 << 20


def tune() -> bool:
    """Raise the thresholds in this process; False where there is no glibc ``mallopt``."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")  # not ctypes.util.find_library: it runs ldconfig (30 ms)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    return bool(mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_B)) and bool(mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD_B))
