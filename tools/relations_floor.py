"""How low can the relations metric go? Prints figures; asserts nothing.

    python -m tools.relations_floor RELATIONS [RUN ...]

A relations file (Kümmerle et al. 2009) is itself a measurement, with its own noise, and no
estimate can score much below it. Two ways to see that noise:

- **Triangles of the file.** Where the file relates a→b, b→c and a→c, the three should
  compose to the identity. What is left over is the relations' own error, three of them
  summed; with independent errors of one size, each relation carries about 1/√3 of it. That
  figure is the score an estimate equal to the truth would get on such relations.
- **Two sensors against the relations** (per RUN folder: ``poses.tum``, and the wheel
  odometry in ``odometry.tum``). On relations shorter than 1 s the wheels and the scans measure
  the same motion independently. When their errors against a relation are strongly
  correlated, and both shrink as the relation's own length grows (a regression slope of the
  error on the relation's length below zero: relation lengths spread more than the motion
  does), it is the relation that is off.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

from lio.output.evaluation import load_tum
from lio.output.relations import read_relations, relation_error_vectors

SHORT_S = 1.0  # relations this short have the wheels nearly as good as the scans


def _pose2(x: float, y: float, yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, x], [s, c, y], [0.0, 0.0, 1.0]])


def triangles(relations: np.ndarray) -> np.ndarray:
    """(K, 2) closure errors (m, deg) of every a→b, b→c, a→c the file holds (repeats once)."""
    by_pair = {}
    for t1, t2, x, y, _z, _roll, _pitch, yaw in relations:
        by_pair.setdefault((round(t1, 6), round(t2, 6)), _pose2(x, y, yaw))
    ends: dict[float, list[float]] = {}
    for a, b in by_pair:
        ends.setdefault(a, []).append(b)
    out = []
    for (a, b), T_ab in by_pair.items():
        for c in ends.get(b, []):
            T_ac = by_pair.get((a, c))
            if T_ac is not None:
                M = np.linalg.inv(T_ac) @ T_ab @ by_pair[(b, c)]
                out.append((math.hypot(M[0, 2], M[1, 2]), abs(math.degrees(math.atan2(M[1, 0], M[0, 0])))))
    return np.asarray(out, dtype=float).reshape(-1, 2)


def _errors(relations: np.ndarray, tum: Path) -> tuple[np.ndarray, np.ndarray]:
    traj = load_tum(tum)
    stamps_ns = np.round(traj.timestamps * 1e9).astype(np.int64)
    return relation_error_vectors(relations, stamps_ns, np.asarray(traj.poses_se3))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("relations", type=Path)
    ap.add_argument("runs", type=Path, nargs="*", help="run folders with poses.tum and odometry.tum")
    args = ap.parse_args(argv)
    relations = read_relations(args.relations)
    tri = triangles(relations)
    print(f"{args.relations.name}: {len(relations)} relations, {len(tri)} triangles")
    if len(tri):
        t_m, r_deg = tri.mean(axis=0)
        print(f"  triangle closure: {t_m:.4f} m, {r_deg:.3f} deg (mean)")
        print(f"  one relation's own error, about: {t_m / math.sqrt(3):.4f} m, {r_deg / math.sqrt(3):.3f} deg")
    for run in args.runs:
        if not (run / "poses.tum").is_file() or not (run / "odometry.tum").is_file():
            print(f"{run}: needs poses.tum and odometry.tum (a 2D run with wheel odometry)")
            continue
        used, est = _errors(relations, run / "poses.tum")
        used_w, wheels = _errors(relations, run / "odometry.tum")
        both = used & used_w
        truth = relations[both]
        short = (truth[:, 1] - truth[:, 0]) < SHORT_S
        e, w = est[both[used]][short], wheels[both[used_w]][short]
        along = truth[short, 2]
        print(f"{run}: {int(short.sum())} relations under {SHORT_S:g} s")
        print(
            f"  mean error: scans {np.hypot(e[:, 0], e[:, 1]).mean():.4f} m, "
            f"wheels {np.hypot(w[:, 0], w[:, 1]).mean():.4f} m"
        )
        print(
            f"  correlation of scans' and wheels' errors: along {np.corrcoef(e[:, 0], w[:, 0])[0, 1]:.2f}, "
            f"across {np.corrcoef(e[:, 1], w[:, 1])[0, 1]:.2f}"
        )
        print(
            f"  error along against the relation's length along: slope scans {np.polyfit(along, e[:, 0], 1)[0]:+.3f}, "
            f"wheels {np.polyfit(along, w[:, 0], 1)[0]:+.3f}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
