"""The relations metric of Kümmerle et al. (2009), "On measuring the accuracy of SLAM algorithms".

A relations file holds, per line, ``t1 t2 x y z roll pitch yaw``: the true pose at time ``t2``
in the frame of the pose at ``t1`` (manually verified, for the classic 2D logs). For each
relation the estimate gives its own relative pose δ = X(t1)⁻¹ X(t2), and the error is
δ* ⊖ δ = δ*⁻¹ δ: its translation's length (m) and its angle (deg). The figures are the mean
and standard deviation of those errors and of their squares, over the relations used, as the
paper's tables give them. No library computes this pairwise metric (evo's RPE pairs poses by
index or distance), so it is here, in SE(2) for these planar logs.

A relation whose ``t1`` or ``t2`` has no estimated pose within ``max_diff_s`` is not used, and
is counted and reported as such.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from lio.errors import LioError

MAX_DIFF_S = 0.001  # relation stamps are the logs' ipc_timestamp, written with microseconds


def read_relations(path: str | os.PathLike) -> np.ndarray:
    """(M, 8) t1 t2 x y z roll pitch yaw; LioError naming the line when the file is not that."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise LioError(f"{path}: not a readable relations file ({type(exc).__name__})") from None
    rows = []
    for number, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        try:
            values = [float(v) for v in line.split()]
        except ValueError:
            values = []
        if len(values) != 8 or not all(math.isfinite(v) for v in values):
            raise LioError(
                f"{path}:{number}: a relation is 8 numbers 't1 t2 x y z roll pitch yaw' (Kümmerle et al. 2009), "
                f"got {line[:60]!r}"
            )
        rows.append(values)
    if not rows:
        raise LioError(f"{path}: no relation in the file")
    rows = np.asarray(rows)
    if np.allclose(np.linalg.norm(rows[:, 4:], axis=1), 1.0, atol=1e-6):
        raise LioError(
            f"{path}: the last four numbers of every line form a unit quaternion: this is a TUM trajectory "
            "('t x y z qx qy qz qw'), not relations ('t1 t2 x y z roll pitch yaw', Kümmerle et al. 2009)"
        )
    return rows


def _planar(poses: np.ndarray) -> np.ndarray:
    """(N,4,4) poses -> (N,3) x, y, yaw."""
    return np.column_stack([poses[:, 0, 3], poses[:, 1, 3], np.arctan2(poses[:, 1, 0], poses[:, 0, 0])])


def _between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a⁻¹ b for (N,3) planar poses."""
    c, s = np.cos(a[:, 2]), np.sin(a[:, 2])
    dx, dy = b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]
    yaw = np.arctan2(np.sin(b[:, 2] - a[:, 2]), np.cos(b[:, 2] - a[:, 2]))
    return np.column_stack([c * dx + s * dy, -s * dx + c * dy, yaw])


def relation_error_vectors(
    relations: np.ndarray, stamps_ns: np.ndarray, poses: np.ndarray, max_diff_s: float = MAX_DIFF_S
) -> tuple[np.ndarray, np.ndarray]:
    """Which relations an estimate (T (N,4,4) at ``stamps_ns``, increasing) covers, (M,) bool,
    and the error δ*⁻¹ δ of each covered one, (K, 3) x, y (m, in the frame of the pose at t2)
    and yaw (rad)."""
    stamps_s = np.asarray(stamps_ns, dtype=np.int64) * 1e-9
    if len(stamps_s) == 0:
        raise LioError("the estimate has no pose")
    planar = _planar(np.asarray(poses, dtype=float))

    def nearest(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        i = np.searchsorted(stamps_s, t)
        lo, hi = np.clip(i - 1, 0, len(stamps_s) - 1), np.clip(i, 0, len(stamps_s) - 1)
        j = np.where(np.abs(stamps_s[lo] - t) <= np.abs(stamps_s[hi] - t), lo, hi)
        return j, np.abs(stamps_s[j] - t) <= max_diff_s

    i1, ok1 = nearest(relations[:, 0])
    i2, ok2 = nearest(relations[:, 1])
    used = ok1 & ok2
    truth = relations[used][:, [2, 3, 7]]
    estimate = _between(planar[i1[used]], planar[i2[used]])
    return used, _between(truth, estimate)


def relation_errors(
    relations: np.ndarray, stamps_ns: np.ndarray, poses: np.ndarray, max_diff_s: float = MAX_DIFF_S
) -> dict:
    """The metric's figures for an estimate (T (N,4,4) at ``stamps_ns``, increasing)."""
    used, err = relation_error_vectors(relations, stamps_ns, poses, max_diff_s)
    trans_m = np.hypot(err[:, 0], err[:, 1])
    rot_deg = np.degrees(np.abs(err[:, 2]))

    def stats(v: np.ndarray) -> dict:
        if len(v) == 0:
            return {"mean": None, "std": None, "max": None}
        return {"mean": float(v.mean()), "std": float(v.std()), "max": float(v.max())}

    return {
        "relations": int(len(relations)),
        "used": int(used.sum()),
        "not_estimated": int((~used).sum()),
        "max_diff_s": max_diff_s,
        "translation_m": stats(trans_m),
        "translation_squared_m2": stats(trans_m**2),
        "rotation_deg": stats(rot_deg),
        "rotation_squared_deg2": stats(rot_deg**2),
    }


def format_relations(m: dict) -> str:
    """The figures as the paper's table prints them: mean ± std of each error."""

    def row(label: str, s: dict, unit: str, digits: int) -> str:
        if s["mean"] is None:
            return f"{label:<32} -"
        return f"{label:<32} {s['mean']:.{digits}f} ± {s['std']:.{digits}f} {unit}  (max {s['max']:.{digits}f})"

    missing = m["not_estimated"]
    head = f"relations used: {m['used']} of {m['relations']}"
    if missing:
        head += f" ({missing} not estimated: no pose within {m['max_diff_s'] * 1e3:g} ms of t1 or t2)"
    return "\n".join(
        [
            head,
            row("absolute translational error", m["translation_m"], "m", 3),
            row("squared translational error", m["translation_squared_m2"], "m²", 3),
            row("absolute rotational error", m["rotation_deg"], "deg", 2),
            row("squared rotational error", m["rotation_squared_deg2"], "deg²", 2),
        ]
    )
