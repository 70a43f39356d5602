"""``lio view``: the maps in an Open3D window, or an off-screen image when there is no display."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from lio.errors import LioError


def _load_colored(path: Path):
    """The map as a legacy Open3D cloud coloured by height, and the offset subtracted from its
    points. The tensor reader keeps float64 coordinates (frame utm, about 10⁶ m), which the
    legacy reader returns as zeros; the points are shifted to their centre so that the
    window's float32 rendering keeps millimetres."""
    import open3d as o3d
    from matplotlib import colormaps

    try:
        with open(path, "rb") as f:
            head = f.read(512)
    except OSError as exc:
        raise LioError(f"{path} cannot be read ({exc.strerror or exc})") from None
    if not any(line.startswith((b"VERSION", b"FIELDS")) for line in head.splitlines()):
        raise LioError(f"{path} is not a PCD file (no PCD header); give a map `lio run` wrote (GlobalMap.pcd, ...)")
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)  # its warnings are not for the user
    cloud = o3d.t.io.read_point_cloud(str(path))
    if "positions" not in cloud.point or len(cloud.point.positions) == 0:
        raise LioError(f"{path} holds no readable points (an empty map, or a damaged file); rerun `lio run`")
    xyz = cloud.point.positions.numpy().astype(np.float64)
    finite = np.isfinite(xyz).all(axis=1)
    xyz = xyz[finite]
    if len(xyz) == 0:
        raise LioError(f"{path} holds no finite points; rerun `lio run`")
    offset = np.floor(np.median(xyz, axis=0)) if np.abs(xyz).max() > 1e5 else np.zeros(3)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz - offset))
    z = xyz[:, 2]
    lo, hi = np.percentile(z, [2, 98])
    pcd.colors = o3d.utility.Vector3dVector(colormaps["viridis"](np.clip((z - lo) / max(hi - lo, 1e-6), 0, 1))[:, :3])
    return pcd, offset


def render_image(pcd, image: Path, width: int = 1280, height: int = 960, offset=(0.0, 0.0, 0.0)) -> None:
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
    shifted = any(offset)
    ax.set_xlabel(f"x - {offset[0]:.0f} [m]" if shifted else "x [m]")
    ax.set_ylabel(f"y - {offset[1]:.0f} [m]" if shifted else "y [m]")
    ax.set_title(f"{len(np.asarray(pcd.points))} points, coloured by elevation")
    fig.tight_layout()
    fig.savefig(image)
    plt.close(fig)


def view_map(out_dir: Path, map_name: str = "GlobalMap.pcd", image: Path | None = None, overwrite: bool = False) -> str:
    """Show the map in a window, or render it to ``image`` (by default ``<map>_view.png`` beside
    the map, refused when it exists unless ``overwrite``)."""
    from lio.commands import validate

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
    has_display = bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    if image is None and not has_display:
        image = path.parent / (path.stem + "_view.png")  # beside the map, wherever --map points
        validate.output_file("the image (no display)", image, overwrite)
    try:
        pcd, offset = _load_colored(path)
    except LioError:
        raise
    except Exception as exc:  # noqa: BLE001 - Open3D raises RuntimeError and others for a damaged file
        raise LioError(f"{path} is not a readable PCD ({type(exc).__name__}); rerun `lio run`") from None
    if image is None:
        import open3d as o3d

        o3d.visualization.draw_geometries([pcd], window_name=f"lio view {path}")
        return f"showed {path}" + (
            f" (shifted by {offset[0]:.0f}, {offset[1]:.0f}, {offset[2]:.0f} m)" if any(offset) else ""
        )
    try:
        render_image(pcd, image, offset=offset)
    except OSError as exc:
        raise LioError(
            f"the image {image} cannot be written ({exc.strerror or exc}); give --image PATH in a writable folder"
        ) from None
    return f"no display: rendered {path} to {image}" if not has_display else f"rendered {path} to {image}"
