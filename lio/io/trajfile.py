"""Reading trajectory files (TUM, KITTI), checked line by line, in one place.

Every reader raises ``TrajectoryError`` naming the file, the line and what was expected, so a
malformed file never reaches evo or numpy. TUM lines are ``t x y z qx qy qz qw`` (seconds,
metres, a unit quaternion); ``#`` starts a comment; values may be separated by spaces, tabs
or commas. KITTI lines are the 12 numbers of a 3x4 pose, row-major.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from lio import geometry
from lio.errors import TrajectoryError

MAX_FILE_BYTES = 2 * 1024**3  # a TUM file this large is not a trajectory
MIN_QUATERNION_NORM = 1e-6
MAX_STAMP_NS = 9 * 10**18  # int64 nanoseconds reach 9.2e9 s (year 2262)
# Positions beyond this are no trajectory on Earth (UTM northings are below 1e7 m, ECEF below
# 6.4e6 m); evo's alignment does not come back from such values (its SVD loops on overflow).
MAX_POSITION_M = 1e8
TUM_HINT = "expected a TUM trajectory file: 't x y z qx qy qz qw' per line"


def _lines(path: str | os.PathLike, option: str):
    """(line number, fields) of every non-empty, non-comment line."""
    path = Path(path)
    where = f"{option} {path}" if option else str(path)
    if not path.exists():
        raise TrajectoryError(f"{where} does not exist ({TUM_HINT})")
    if not path.is_file():
        raise TrajectoryError(f"{where} is not a file ({TUM_HINT})")
    try:
        size = path.stat().st_size
        if size > MAX_FILE_BYTES:
            raise TrajectoryError(f"{where} is {size / 1024**3:.1f} GB: not a trajectory file")
        raw = path.read_bytes()
    except OSError as exc:
        raise TrajectoryError(f"{where} cannot be read ({exc.strerror or exc})") from None
    if b"\0" in raw:
        raise TrajectoryError(f"{where} is a binary file, not a text trajectory ({TUM_HINT})")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise TrajectoryError(f"{where} is not UTF-8 text ({TUM_HINT})") from None
    for number, line in enumerate(text.splitlines(), start=1):
        body = line.split("#", 1)[0].replace(",", " ").split()
        if body:
            yield number, body


def _numbers(fields: list[str], where: str, number: int) -> list[float]:
    values = []
    for f in fields:
        try:
            v = float(f)
        except ValueError:
            raise TrajectoryError(f"{where} line {number}: '{f[:30]}' is not a number") from None
        if not math.isfinite(v):
            raise TrajectoryError(f"{where} line {number}: non-finite value {f[:30]}")
        values.append(v)
    return values


def _position(xyz, where: str, number: int) -> None:
    if max(abs(v) for v in xyz) > MAX_POSITION_M:
        raise TrajectoryError(
            f"{where} line {number}: a position of {max(abs(v) for v in xyz):.3g} m is no trajectory (at most "
            f"{MAX_POSITION_M:.0e} m); are the columns 't x y z qx qy qz qw', in metres?"
        )


def parse_stamp_ns(text: str) -> int:
    """Seconds as written in a TUM file -> integer nanoseconds, without float rounding."""
    if any(c in text for c in "eE") or text.lower() in ("nan", "inf", "-inf", "+inf", "infinity"):
        return int(round(float(text) * 1e9))
    sign = -1 if text.startswith("-") else 1
    whole, _, frac = text.lstrip("+-").partition(".")
    frac = (frac + "000000000")[:9]
    return sign * (int(whole or "0") * 1_000_000_000 + int(frac or "0"))


def read_tum(path: str | os.PathLike, option: str = "", min_poses: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """A TUM file as (stamps_ns (N,) int64, poses (N,4,4) T_world_body); see the module docstring.

    Stamps must increase strictly; quaternions must be non-zero (they are normalised).
    """
    where = f"{option} {path}" if option else str(path)
    stamps, rows = [], []
    for number, fields in _lines(path, option):
        if len(fields) != 8:
            kitti = " (12 numbers: this looks like a KITTI pose file, not TUM)" if len(fields) in (12, 13) else ""
            raise TrajectoryError(
                f"{where} line {number}: {len(fields)} values, expected 8 ('t x y z qx qy qz qw'){kitti}"
            )
        values = _numbers(fields, where, number)
        q = np.array(values[4:8])
        if np.linalg.norm(q) < MIN_QUATERNION_NORM:
            raise TrajectoryError(f"{where} line {number}: the quaternion (qx qy qz qw) is zero")
        stamp_ns = parse_stamp_ns(fields[0])
        if abs(stamp_ns) > MAX_STAMP_NS:
            raise TrajectoryError(f"{where} line {number}: time {fields[0][:30]} s is not a ROS time (seconds)")
        if stamps and stamp_ns <= stamps[-1]:
            raise TrajectoryError(
                f"{where} line {number}: time {fields[0]} is not after the previous line's; "
                "sort the file by time and drop duplicates"
            )
        _position(values[1:4], where, number)
        stamps.append(stamp_ns)
        rows.append(values[1:])
    if len(rows) < min_poses:
        raise TrajectoryError(
            f"{where} holds {len(rows)} pose{'s' if len(rows) != 1 else ''}, at least {min_poses} needed ({TUM_HINT})"
        )
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    if rows:
        values = np.asarray(rows, dtype=np.float64)
        poses[:, :3, 3] = values[:, :3]
        poses[:, :3, :3] = [geometry.matrix_from_quat(q) for q in values[:, 3:7]]
    return np.asarray(stamps, dtype=np.int64), poses


def read_kitti(path: str | os.PathLike, option: str = "", min_poses: int = 1) -> np.ndarray:
    """A KITTI pose file as (N,4,4); each line's 3x3 block must be a rotation (within 1e-3)."""
    where = f"{option} {path}" if option else str(path)
    poses = []
    for number, fields in _lines(path, option):
        if len(fields) != 12:
            tum = " (8 values: this looks like a TUM file)" if len(fields) == 8 else ""
            raise TrajectoryError(f"{where} line {number}: {len(fields)} values, expected 12 (a 3x4 pose){tum}")
        T = np.eye(4)
        T[:3, :] = np.asarray(_numbers(fields, where, number)).reshape(3, 4)
        R = T[:3, :3]
        _position(T[:3, 3], where, number)
        if np.abs(R).max() > 1.0 + 1e-3 or np.abs(R @ R.T - np.eye(3)).max() > 1e-3 or np.linalg.det(R) < 0:
            raise TrajectoryError(f"{where} line {number}: the 3x3 block is not a rotation")
        poses.append(T)
    if len(poses) < min_poses:
        raise TrajectoryError(f"{where} holds {len(poses)} poses, at least {min_poses} needed")
    return np.asarray(poses).reshape(-1, 4, 4)


def sniff_kitti(path: str | os.PathLike) -> bool:
    """True when the first data line of a readable text file has 12 values (KITTI), not 8 (TUM)."""
    try:
        for _, fields in _lines(path, ""):
            return len(fields) == 12
    except TrajectoryError:
        return False
    return False


def to_evo(stamps_ns: np.ndarray, poses: np.ndarray):
    """An evo PoseTrajectory3D from stamps (ns) and (N,4,4) poses."""
    from evo.core.trajectory import PoseTrajectory3D
    from scipy.spatial.transform import Rotation  # evo loads scipy anyway

    quat_xyzw = Rotation.from_matrix(poses[:, :3, :3]).as_quat()
    return PoseTrajectory3D(
        positions_xyz=poses[:, :3, 3].copy(),
        orientations_quat_wxyz=quat_xyzw[:, [3, 0, 1, 2]],
        timestamps=np.asarray(stamps_ns, dtype=np.float64) * 1e-9,
    )
