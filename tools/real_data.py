"""Real LiDAR sequences from public repositories, as bags the benchmark and users can run.

    python -m tools.real_data kitti --source SOVA --out /tmp/lio_real            # 10 Hz, and thinned to 2 Hz
    python -m tools.real_data kitti --source SOVA --out /tmp/lio_real --every 5  # just the 2 Hz one

``SOVA`` is prime-slam/sova, as brought onto this machine by the search tool's ``fetch``
(a git directory, read with ``git show``) or as a checkout. Its ``evaluation/kitti`` holds 101
consecutive scans of a KITTI odometry sequence (Velodyne HDL-64E, x y z only, as KITTI's
odometry benchmark gives them), each with its reference pose in the left camera's frame, and
``calib.txt`` with the LiDAR-to-camera transform ``Tr``. The reference poses are turned into
the LiDAR frame (``T_lidar0_lidark = Tr^-1 T_cam0_camk Tr``), the scans are stamped 0.1 s
apart (KITTI's 10 Hz; the files carry no times) from ``STAMP0_NS``, and each sequence is
written to ``OUT/<name>/``: ``sim.bag`` (ROS1, PointCloud2 on /points_raw, no IMU, no GPS),
``gt_lidar.tum`` and ``config.yaml``, the layout ``lio simulate`` writes, so every benchmark
and command takes it alike.

The data stay out of the project's git: KITTI is CC BY-NC-SA 3.0 (Geiger et al., CVPR 2012);
see the source's README for the citations.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

KITTI_DIR = "evaluation/kitti"
KITTI_SCANS = 101
KITTI_PERIOD_NS = 100_000_000
STAMP0_NS = 1_700_000_000 * 10**9
# KITTI's HDL-64E: 64 rings over +2.0 .. -24.8 degrees, 10 Hz; kitti.yaml's values.
KITTI_CONFIG = """\
# KITTI odometry scans (HDL-64E, x y z only) from prime-slam/sova, written by tools/real_data.py.
# LiDAR only: no IMU or GPS in these files. The scans are KITTI's odometry ones, which
# KITTI's own tools and KISS-ICP treat as motion-compensated: deskew off.
topics:
  pointcloud: /points_raw
sensor:
  n_scan: 64
  horizon_scan: 2083
  downsample_rate: 4  # 64 rings to 16, LIO-SAM's advice for 64 beams (see configs/kitti.yaml)
  vertical_fov_deg: [-24.8, 2.0]
  min_range_m: 2.0
  max_range_m: 120.0
  deskew: "off"
loop:
  enable: false
"""


def refresh_config(folder: Path) -> bool:
    """Rewrite ``folder``'s config.yaml when an older version of this tool wrote a different one
    (the scans do not change, the config can). The old file is kept as config.yaml.old (.old.1,
    ... when that is taken). True when it was rewritten."""
    path = folder / "config.yaml"
    if path.is_file() and path.read_text() == KITTI_CONFIG:
        return False
    if path.is_file():
        kept = folder / "config.yaml.old"
        n = 0
        while kept.exists():
            n += 1
            kept = folder / f"config.yaml.old.{n}"
        path.rename(kept)
        print(f"{path}: not this version's config, rewritten (the old one is {kept.name})", flush=True)
    path.write_text(KITTI_CONFIG)
    return True


@dataclass
class Source:
    """Files of a repository: a git directory (``fetch``'s) or a checkout folder."""

    root: Path

    def _git(self) -> bool:
        return (self.root / "HEAD").is_file() and (self.root / "objects").is_dir()

    def read(self, rel: str) -> bytes:
        if self._git():
            return subprocess.run(
                ["git", f"--git-dir={self.root}", "show", f"HEAD:{rel}"], check=True, capture_output=True
            ).stdout
        return (self.root / rel).read_bytes()


def _kitti_pose(text: str) -> np.ndarray:
    T = np.eye(4)
    T[:3, :] = np.asarray(text.split(), dtype=np.float64).reshape(3, 4)
    return T


def _calib_tr(text: str) -> np.ndarray:
    for line in text.splitlines():
        if line.startswith("Tr:"):
            return _kitti_pose(line[3:])
    raise ValueError("calib.txt has no 'Tr:' line (the LiDAR-to-camera transform)")


def _read_pcd_xyz(data: bytes) -> np.ndarray:
    import io

    from pypcd4 import PointCloud

    pc = PointCloud.from_fileobj(io.BytesIO(data))
    return np.column_stack([pc.pc_data[k] for k in ("x", "y", "z")]).astype(np.float32)


def kitti_sequences(source: Source, every: list[int], out: Path) -> list[Path]:
    """Write the 10 Hz sequence (every 1) and thinned ones (every k-th scan) into ``out``."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from simulator.bagout import BagOut

    Tr = _calib_tr(source.read(f"{KITTI_DIR}/poses/calib.txt").decode())
    Tr_inv = np.linalg.inv(Tr)
    poses = [Tr_inv @ _kitti_pose(source.read(f"{KITTI_DIR}/poses/{k}.txt").decode()) @ Tr for k in range(KITTI_SCANS)]
    written = []
    for step in every:
        name = f"kitti_sova_{10.0 / step:g}hz"
        folder = out / name
        if (folder / "metadata.json").is_file():  # written before, whole: the data do not change
            print(f"{folder}: there already", flush=True)
            refresh_config(folder)
            written.append(folder)
            continue
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "sim.bag").unlink(missing_ok=True)  # a conversion cut short
        bag = BagOut(folder / "sim.bag", "ros1", gps=False, imu=False)
        rows = []
        try:
            for k in range(0, KITTI_SCANS, step):
                xyz = _read_pcd_xyz(source.read(f"{KITTI_DIR}/clouds/{k}.pcd"))
                stamp_ns = STAMP0_NS + k * KITTI_PERIOD_NS
                fields = [("x", 0, 7), ("y", 4, 7), ("z", 8, 7)]  # FLOAT32
                bag.points(stamp_ns, stamp_ns, "velodyne", fields, 12, np.ascontiguousarray(xyz).tobytes())
                rows.append((stamp_ns, poses[k]))
        finally:
            bag.close()
        _write_tum(folder / "gt_lidar.tum", rows)
        (folder / "config.yaml").write_text(KITTI_CONFIG)
        path_m = float(np.sum(np.linalg.norm(np.diff([T[:3, 3] for _, T in rows], axis=0), axis=1)))
        meta = {
            "source": "prime-slam/sova evaluation/kitti (KITTI odometry, CC BY-NC-SA 3.0)",
            "scans": len(rows),
            "every": step,
            "rate_hz": 10.0 / step,
            "length_m": path_m,
            "duration_s": (rows[-1][0] - rows[0][0]) * 1e-9,
        }
        (folder / "metadata.json").write_text(json.dumps(meta, indent=1) + "\n")
        print(f"{folder}: {len(rows)} scans at {10.0 / step:g} Hz, {path_m:.1f} m", flush=True)
        written.append(folder)
    return written


def _write_tum(path: Path, rows) -> None:
    from scipy.spatial.transform import Rotation

    lines = []
    for stamp_ns, T in rows:
        q = Rotation.from_matrix(T[:3, :3]).as_quat()
        sec, nsec = divmod(stamp_ns, 10**9)
        lines.append(f"{sec}.{nsec:09d} " + " ".join(f"{v:.9f}" for v in (*T[:3, 3], *q)))
    path.write_text("\n".join(lines) + "\n")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset", choices=["kitti"])
    ap.add_argument("--source", type=Path, required=True, help="prime-slam/sova: fetch's git directory or a checkout")
    ap.add_argument("--out", type=Path, default=Path("/tmp/lio_real"))
    ap.add_argument("--every", default="1,5", help="write every k-th scan, for each k (1: 10 Hz, 5: 2 Hz)")
    args = ap.parse_args(argv)
    kitti_sequences(Source(args.source), [int(k) for k in args.every.split(",")], args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
