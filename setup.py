"""The compiled core: the Cython kernels of the 3D path, built with the package.

Everything else about the package is in pyproject.toml. The kernels are compiled without
fused multiply-add (``-ffp-contract=off``), so that every sum and product rounds as the
Python-level arithmetic they are written in, on any x86-64 or ARM machine.
"""

import os
import platform

from Cython.Build import cythonize
from setuptools import Extension, setup

_FLAGS = ["-O3", "-ffp-contract=off", "-fno-math-errno"]
if platform.machine().lower() in ("x86_64", "amd64"):
    # SSE4.1's rounding instruction makes floor() one instruction instead of a call (the voxel
    # keys: a local map's insert 18 -> 15 ms for 131k points). Every x86-64 CPU since 2008 has
    # it; -march=native would build for this machine only and gained nothing measurable.
    _FLAGS.append("-msse4.2")
# The local-map queries run on several threads (OpenMP, libgomp: lio.runtime.threads).
_THREADED = {"lio.mapping._voxel_map"}
_KERNELS = {
    "lio.features._deskew": "features/_deskew.pyx",
    "lio.features._extraction": "features/_extraction.pyx",
    "lio.features._projection": "features/_projection.pyx",
    "lio.features._voxel": "features/_voxel.pyx",
    "lio.io._pointcloud": "lio/io/_pointcloud.pyx",
    "lio.mapping._registration": "lio/mapping/_registration.pyx",
    "lio.mapping._voxel_map": "lio/mapping/_voxel_map.pyx",
    "lio.output._plot_data": "lio/output/_plot_data.pyx",
}


def _extension(name: str, source: str) -> Extension:
    openmp = ["-fopenmp"] if name in _THREADED else []
    return Extension(name, [source], extra_compile_args=_FLAGS + openmp, extra_link_args=openmp)


setup(
    ext_modules=cythonize(
        [_extension(name, source) for name, source in _KERNELS.items()],
        compiler_directives={"language_level": 3},
        quiet=True,
    ),
    options={"build_ext": {"parallel": os.cpu_count() or 1}},  # the modules compile side by side
)
