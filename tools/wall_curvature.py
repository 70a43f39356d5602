"""Is a bowed wall in a 2D map the building's, or the mapping's? Prints figures; asserts nothing.

    python -m tools.wall_curvature LOG RUN --wall NAME:X,Y:AXIS:LO,HI [--wall ...]

A map that bends a straight wall does it by placing scans wrongly, over many metres; each scan
still sees the wall straight. So the test is in single scans: every scan taken within 0.8 m of
(X, Y) in RUN's map, heading along the wall, is placed by RUN's ``poses.tum`` and the wall's
points (the map coordinate AXIS, ``x`` or ``y``, within LO..HI, and within 5 m of the laser
along the wall) get a parabola. Its curvature coefficient k (across = k·along² + ...; a
radius of 1/(2|k|)) is printed as the median over those scans. A wall that one scan after
another sees curved is curved; check it against walls the same way that are straight.

Intel, as docs/2D.md measures it (the run: ``lio run intel.clf.bz2 -o RUN``):

    python -m tools.wall_curvature intel.clf.bz2 RUN \\
        --wall left:-6.2,-10:x:-6.0,-4.4 --wall right:12.8,-10:x:10.8,12.2 \\
        --wall bottom:5,-18.3:y:-17.9,-16.6 --wall top:3,0.3:y:-1.2,-0.2
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import yaml

from lio.io.carmen import read_log
from lio.output.evaluation import load_tum

NEAR_M = 0.8
HEADING_TOL_RAD = 0.2
REACH_M = 5.0
MIN_POINTS = 30
STRAIGHT_RMS_M = 0.1  # a scan whose wall points scatter more than this about a line saw more than the wall


def _wall(spec: str) -> tuple[str, np.ndarray, int, tuple[float, float]]:
    try:
        name, near, axis, band = spec.split(":")
        xy = np.array([float(v) for v in near.split(",")])
        lo, hi = (float(v) for v in band.split(","))
        if len(xy) != 2 or axis not in ("x", "y") or not lo < hi:
            raise ValueError
    except ValueError:
        raise SystemExit(f"--wall {spec!r}: expected NAME:X,Y:AXIS:LO,HI with AXIS x or y and LO < HI") from None
    return name, xy, "xy".index(axis), (lo, hi)


def curvatures(scans, T_map_base, base_T_laser, near_xy, axis, band) -> np.ndarray:
    """Curvature coefficient of the wall in every single scan that saw it (see the module);
    ``scans[k]`` is the (stamp_ns, line) of pose ``T_map_base[k]``."""
    along = 1 - axis
    yaw = np.arctan2(T_map_base[:, 1, 0], T_map_base[:, 0, 0])
    xy = T_map_base[:, :2, 3]
    heading = yaw if axis == 1 else yaw - np.pi / 2  # along x: yaw 0 or pi; along y: pi/2 or -pi/2
    parallel = np.abs(np.sin(heading)) < np.sin(HEADING_TOL_RAD)
    out = []
    for k in np.flatnonzero((np.hypot(*(xy - near_xy).T) < NEAR_M) & parallel):
        line = scans[k][1]
        r = np.asarray(line.ranges, dtype=float)
        a = line.angle_min + line.angle_increment * np.arange(len(r))
        ok = (r > line.range_min) & (r < line.range_max)
        lx = base_T_laser[0] + np.cos(base_T_laser[2] + a[ok]) * r[ok]
        ly = base_T_laser[1] + np.sin(base_T_laser[2] + a[ok]) * r[ok]
        c, s = np.cos(yaw[k]), np.sin(yaw[k])
        p = np.column_stack([xy[k, 0] + c * lx - s * ly, xy[k, 1] + s * lx + c * ly])
        m = (p[:, axis] > band[0]) & (p[:, axis] < band[1]) & (np.abs(p[:, along] - xy[k, along]) < REACH_M)
        if m.sum() < MIN_POINTS:
            continue
        u, v = p[m, along] - xy[k, along], p[m, axis]
        if (v - np.polyval(np.polyfit(u, v, 1), u)).std() < STRAIGHT_RMS_M:
            out.append(np.polyfit(u, v, 2)[0])
    return np.asarray(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("log", type=Path, help="the CARMEN log the run mapped")
    ap.add_argument("run", type=Path, help="the run's folder (poses.tum, config.yaml)")
    ap.add_argument("--wall", action="append", required=True, help="NAME:X,Y:AXIS:LO,HI (see the module)")
    args = ap.parse_args(argv)
    walls = [_wall(s) for s in args.wall]
    log = read_log(args.log)
    traj = load_tum(args.run / "poses.tum")
    cfg = yaml.safe_load((args.run / "config.yaml").read_text())
    base_T_laser = np.asarray((cfg.get("slam2d") or {}).get("base_T_laser") or [0.0, 0.0, 0.0], dtype=float)
    stamps_s = np.array([ns for ns, _ in log.scans]) * 1e-9
    # the scan of each pose: the nearest stamp (poses.tum has one pose per scan)
    hi = np.clip(np.searchsorted(stamps_s, traj.timestamps), 1, len(stamps_s) - 1)
    order = np.where(np.abs(stamps_s[hi - 1] - traj.timestamps) < np.abs(stamps_s[hi] - traj.timestamps), hi - 1, hi)
    scans = [log.scans[i] for i in order]
    poses = np.asarray(traj.poses_se3)
    for name, near_xy, axis, band in walls:
        k = curvatures(scans, poses, base_T_laser, near_xy, axis, band)
        if len(k) == 0:
            print(f"{name}: no scan saw it from within {NEAR_M} m of {near_xy.tolist()}")
            continue
        q1, med, q3 = np.percentile(k, [25, 50, 75])
        radius = f"{1 / (2 * abs(med)):.0f} m" if med else "straight"
        print(f"{name}: {len(k)} scans, curvature {med:+.4f} /m (quartiles {q1:+.4f} .. {q3:+.4f}), radius {radius}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
