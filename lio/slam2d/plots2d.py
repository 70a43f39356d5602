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


def grid_image(grid: np.ndarray) -> np.ndarray:
    image = np.full(grid.shape, GRID_COLOURS[grid_mod.UNKNOWN])
    image[grid == grid_mod.FREE] = GRID_COLOURS[grid_mod.FREE]
    image[grid == grid_mod.OCCUPIED] = GRID_COLOURS[grid_mod.OCCUPIED]
    return image


def _draw_map(ax, grid, spec, path_xy, title: str, gt_xy=None) -> None:
    r = spec.resolution_m
    extent = (
        spec.origin_xy[0],
        spec.origin_xy[0] + grid.shape[1] * r,
        spec.origin_xy[1],
        spec.origin_xy[1] + grid.shape[0] * r,
    )
    ax.imshow(grid_image(grid), cmap="gray", vmin=0.0, vmax=1.0, origin="lower", extent=extent, interpolation="nearest")
    if gt_xy is not None:
        ax.plot(gt_xy[:, 0], gt_xy[:, 1], color="k", lw=0.8, ls=":", label="ground truth")
    ax.plot(path_xy[:, 0], path_xy[:, 1], color="tab:blue", lw=1.0, label="estimate")
    ax.plot(path_xy[:1, 0], path_xy[:1, 1], "o", color="tab:green", ms=5, label="start")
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
