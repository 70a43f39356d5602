"""PNG plots of a 2D run: trajectory.png (odometry against the estimate, loop edges, ground
truth when given), map.png (the grid with the path on it) and compare2d's side-by-side maps."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lio.slam2d import grid as grid_mod

GRID_COLOURS = {grid_mod.UNKNOWN: 0.8, grid_mod.FREE: 1.0, grid_mod.OCCUPIED: 0.0}


def _figure(width_in: float = 8.0, height_in: float = 7.0, cols: int = 1):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, cols, figsize=(width_in * cols, height_in), squeeze=False)
    return plt, fig, axes[0]


DISPLAY_PX = 900  # a map is drawn at about this many pixels across (at the figures' dpi)
CROP_MARGIN_M = 1.0
WALL_QUANTILE = 0.5  # percent of the occupied cells on each side that the crop may leave out


def display_grid(grid: np.ndarray, spec, path_xy: np.ndarray, display_px: int = DISPLAY_PX):
    """The grid as drawn: cropped to what was seen (the walls and the path, with a margin, not
    the free rays beyond the walls up to maxUrange), then pooled to about ``display_px``
    pixels so that a wall stays a wall (a block with an occupied cell is drawn occupied, and
    walls are drawn two pixels thick). Returns (image 0..1, extent); map.pgm is unchanged."""
    r = spec.resolution_m
    rows, cols = np.nonzero(grid == grid_mod.OCCUPIED)
    lo_xy = np.array([spec.origin_xy[0], spec.origin_xy[1]], dtype=float)
    if len(rows):  # the few hits far out through windows and doors are left out
        q_lo, q_hi = (
            np.percentile(cols, [WALL_QUANTILE, 100 - WALL_QUANTILE]),
            np.percentile(rows, [WALL_QUANTILE, 100 - WALL_QUANTILE]),
        )
        walls_lo = lo_xy + r * np.array([q_lo[0], q_hi[0]])
        walls_hi = lo_xy + r * np.array([q_lo[1] + 1, q_hi[1] + 1])
    else:
        walls_lo, walls_hi = lo_xy, lo_xy + r * np.array([grid.shape[1], grid.shape[0]])
    if len(path_xy):
        walls_lo = np.minimum(walls_lo, path_xy[:, :2].min(axis=0))
        walls_hi = np.maximum(walls_hi, path_xy[:, :2].max(axis=0))
    c0, r0 = np.floor((walls_lo - CROP_MARGIN_M - lo_xy) / r).astype(int)
    c1, r1 = np.ceil((walls_hi + CROP_MARGIN_M - lo_xy) / r).astype(int)
    c0, r0 = max(c0, 0), max(r0, 0)
    c1, r1 = min(c1, grid.shape[1]), min(r1, grid.shape[0])
    crop = grid[r0:r1, c0:c1]
    k = max(1, int(np.ceil(max(crop.shape) / display_px)))
    h, w = (crop.shape[0] + k - 1) // k, (crop.shape[1] + k - 1) // k
    padded = np.full((h * k, w * k), grid_mod.UNKNOWN, dtype=crop.dtype)
    padded[: crop.shape[0], : crop.shape[1]] = crop
    blocks = padded.reshape(h, k, w, k)
    occupied = (blocks == grid_mod.OCCUPIED).any(axis=(1, 3))
    free = (blocks == grid_mod.FREE).any(axis=(1, 3))
    thick = occupied.copy()  # walls two pixels thick: one pixel is lost at the figure's size
    thick[1:, :] |= occupied[:-1, :]
    thick[:, 1:] |= occupied[:, :-1]
    image = np.full((h, w), GRID_COLOURS[grid_mod.UNKNOWN])
    image[free] = GRID_COLOURS[grid_mod.FREE]
    image[thick] = GRID_COLOURS[grid_mod.OCCUPIED]
    x0, y0 = lo_xy + r * np.array([c0, r0])
    extent = (x0, x0 + w * k * r, y0, y0 + h * k * r)
    return image, extent


def _draw_map(ax, grid, spec, path_xy, title: str, gt_xy=None) -> None:
    image, extent = display_grid(grid, spec, np.asarray(path_xy))
    ax.imshow(image, cmap="gray", vmin=0.0, vmax=1.0, origin="lower", extent=extent, interpolation="nearest")
    if gt_xy is not None:
        ax.plot(gt_xy[:, 0], gt_xy[:, 1], color="k", lw=0.8, ls=":", label="ground truth")
    ax.plot(path_xy[:, 0], path_xy[:, 1], color="tab:blue", lw=0.8, alpha=0.7, label="estimate")
    ax.plot(path_xy[:1, 0], path_xy[:1, 1], "o", color="tab:green", ms=5, label="start")
    ax.set_xlim(extent[0], extent[1])
    ax.set_ylim(extent[2], extent[3])
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, map)")
    ax.set_ylabel("y (m, map)")
    ax.set_title(title)
    ax.legend(loc="upper right", fontsize=8)


def plot_map(path: Path, result, gt=None) -> Path:
    plt, fig, (ax,) = _figure()
    r = result.report
    _draw_map(
        ax,
        result.grid,
        result.spec,
        result.estimate.T_map_base,
        f"{r['method']}: {r['map']['width']} x {r['map']['height']} cells at {result.spec.resolution_m:g} m",
        gt,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)


def plot_trajectory(path: Path, result, gt=None) -> Path:
    plt, fig, (ax,) = _figure()
    est = result.estimate
    if gt is not None:
        ax.plot(gt[:, 0], gt[:, 1], color="k", lw=1.0, ls=":", label="ground truth")
    if result.odometry is not None:
        ax.plot(result.odometry[:, 0], result.odometry[:, 1], color="0.5", lw=1.0, ls="--", label="wheel odometry")
    ax.plot(est.T_map_base[:, 0], est.T_map_base[:, 1], color="tab:blue", lw=1.2, label=result.report["method"])
    kf = est.T_map_keyframe
    for n, (i, j) in enumerate(est.loops):
        ax.plot(kf[[i, j], 0], kf[[i, j], 1], color="tab:red", lw=0.8, label="loop closure" if n == 0 else None)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, map)")
    ax.set_ylabel("y (m, map)")
    ev = result.report.get("evaluation")
    title = f"{result.report['method']}: {len(est.loops)} loops"
    if ev:
        title += f", ATE {ev['ate_rmse_m']:.3f} m"
    ax.set_title(title)
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)


def plot_comparison(path: Path, results: dict, gt=None) -> Path:
    """The methods' maps side by side, each with its path (and the truth's)."""
    plt, fig, axes = _figure(7.0, 6.5, cols=len(results))
    for ax, (name, res) in zip(axes, results.items()):
        ev = res.report.get("evaluation")
        title = name + (f": ATE {ev['ate_rmse_m']:.3f} m" if ev else "")
        agree = res.report.get("map_agreement")
        if agree:
            title += f", map F1 {agree['f1']:.2f}"
        _draw_map(ax, res.grid, res.spec, res.estimate.T_map_base, title, gt)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def replot(out_dir: Path, report: dict) -> list[str]:
    """`lio plot` on a 2D run's folder: trajectory.png and map.png again from its files."""
    from types import SimpleNamespace

    from lio.errors import LioError
    from lio.io.trajfile import read_tum

    def planar(path: Path) -> np.ndarray:
        _, T = read_tum(path)
        return np.column_stack([T[:, 0, 3], T[:, 1, 3], np.arctan2(T[:, 1, 0], T[:, 0, 0])])

    out_dir = Path(out_dir)
    try:
        grid, spec = grid_mod.read_map(out_dir / "map.yaml")
    except (OSError, KeyError, TypeError, ValueError, IndexError) as err:
        raise LioError(f"{err}; rerun `lio run` to write the map again") from None
    keyframes = planar(out_dir / "keyframes.tum")
    pairs = report.get("loops") if isinstance(report.get("loops"), list) else []

    def index(v) -> bool:
        return isinstance(v, int) and not isinstance(v, bool) and 0 <= v < len(keyframes)

    estimate = SimpleNamespace(
        T_map_base=planar(out_dir / "poses.tum"),
        T_map_keyframe=keyframes,
        loops=[tuple(p) for p in pairs if isinstance(p, list) and len(p) == 2 and index(p[0]) and index(p[1])],
    )
    from lio.commands import validate

    # What the figures take from the report, as `lio run` writes it: a hand-edited field is left out.
    report = {
        "method": str(report.get("method", "2D run")),
        "evaluation": report["evaluation"] if validate.has_score(report) else None,
        "map": {"width": spec.shape[1], "height": spec.shape[0]},
    }
    odometry = planar(out_dir / "odometry.tum") if (out_dir / "odometry.tum").is_file() else None
    result = SimpleNamespace(report=report, grid=grid, spec=spec, estimate=estimate, odometry=odometry)
    return [str(plot_trajectory(out_dir / "trajectory.png", result)), str(plot_map(out_dir / "map.png", result))]
