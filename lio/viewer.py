"""``lio view``: the maps in an Open3D window, or an off-screen image when there is no display."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from lio.errors import LioError


def _load_colored(path: Path):
    import open3d as o3d
    from matplotlib import colormaps

    pcd = o3d.io.read_point_cloud(str(path))
    xyz = np.asarray(pcd.points)
    if len(xyz) == 0:
        raise LioError(f"{path} holds no points; was the run too short to make a keyframe?")
    z = xyz[:, 2]
    lo, hi = np.percentile(z, [2, 98])
    pcd.colors = o3d.utility.Vector3dVector(colormaps["viridis"](np.clip((z - lo) / max(hi - lo, 1e-6), 0, 1))[:, :3])
    return pcd


def render_image(pcd, image: Path, width: int = 1280, height: int = 960) -> None:
    """Top-down render of a coloured cloud without a display, through matplotlib (Open3D's
    off-screen renderer needs EGL, which a headless server often lacks)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    xyz = np.asarray(pcd.points)
    colors = np.asarray(pcd.colors)
    if len(xyz) > 400_000:
        keep = np.random.default_rng(0).choice(len(xyz), 400_000, replace=False)
        xyz, colors = xyz[keep], colors[keep]
    fig, ax = plt.subplots(figsize=(width / 100, height / 100), dpi=100)
    ax.scatter(xyz[:, 0], xyz[:, 1], c=colors, s=0.2, linewidths=0)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"{len(np.asarray(pcd.points))} points, coloured by elevation")
    fig.tight_layout()
    fig.savefig(image)
    plt.close(fig)


def view_map(out_dir: Path, map_name: str = "GlobalMap.pcd", image: Path | None = None) -> str:
    path = Path(out_dir) / map_name
    if not path.is_file() and (Path(out_dir) / "map.yaml").is_file():
        raise LioError(
            f"{out_dir} holds a 2D run: its map is map.pgm with map.yaml (ROS map_server format), drawn in map.png"
        )
    if not path.is_file():
        raise LioError(
            f"{path} does not exist; give a folder written by `lio run` (maps: GlobalMap.pcd, "
            "CornerMap.pcd, SurfMap.pcd)"
        )
    try:
        pcd = _load_colored(path)
    except LioError:
        raise
    except Exception as exc:  # noqa: BLE001 - Open3D raises RuntimeError and others for a damaged file
        raise LioError(f"{path} is not a readable PCD ({type(exc).__name__}); rerun `lio run`") from None
    has_display = bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    if image is None and has_display:
        import open3d as o3d

        o3d.visualization.draw_geometries([pcd], window_name=f"lio view {path}")
        return f"showed {path}"
    image = image or Path(out_dir) / (Path(map_name).stem + "_view.png")
    try:
        render_image(pcd, image)
    except OSError as exc:
        raise LioError(
            f"the image {image} cannot be written ({exc.strerror or exc}); give --image PATH in a writable folder"
        ) from None
    return f"no display: rendered {path} to {image}" if not has_display else f"rendered {path} to {image}"
