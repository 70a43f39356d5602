"""PNG figures of a run: trajectory, map, elevation, timing, loop closures.

Everything is drawn from above (x east/forward, y left) in the map frame, in metres, with an
equal aspect so distances read true. Each title ends with ``title_suffix`` (which bag, which
config) so a figure still says where it came from once it leaves the output folder.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, never a window: runs on servers without a display
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402

from lio.output.plot_data import MAP_WIDTH_PX, TopView, top_view  # noqa: E402

LOOP_COLOURS = {"radius": "tab:red", "scancontext": "tab:purple", "scan_context": "tab:purple"}
_OTHER_LOOP_COLOUR = "tab:orange"
_DPI = 110
# zlib level of the PNGs: the figures are drawn at the end of every run, while the user waits.
# Level 1 instead of 6: the four figures of a KITTI run 0.45 -> 0.40 s of CPU, files 10-20 %
# larger (the map 224 -> 249 KB).
PNG_COMPRESS_LEVEL = 1
# A track this many times wider than tall (a straight drive) is drawn in wide, low panels: at
# equal aspect a square one would leave it a thin line in white space.
_WIDE_TRACK = 2.5


def _title(text: str, suffix: str) -> str:
    return f"{text}\n{suffix}" if suffix else text


def _save(fig, path: str | os.PathLike, dpi: int = _DPI, tight: bool = True) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if tight:
        fig.tight_layout()
        # tight_layout leaves a placeholder layout engine behind (with a colorbar), and savefig
        # then draws the whole figure once more before drawing it for the file. Without it the
        # file is the same, byte for byte, 15-20 % sooner.
        fig.set_layout_engine(None)
    fig.savefig(path, dpi=dpi, pil_kwargs={"compress_level": PNG_COMPRESS_LEVEL})
    plt.close(fig)
    return path


def _plan_axes(ax, adjustable: str = "datalim") -> None:
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal", adjustable=adjustable)
    ax.grid(True, alpha=0.3)


def _loop_colour(method: str) -> str:
    return LOOP_COLOURS.get(str(method).lower(), _OTHER_LOOP_COLOUR)


def _draw_loops(ax, xy: np.ndarray, edges: Sequence[tuple[int, int, str]], **style) -> list:
    """Loop edges as segments between keyframe positions; returns legend handles per method."""
    if not edges:
        return []
    i = np.array([e[0] for e in edges], dtype=int)
    j = np.array([e[1] for e in edges], dtype=int)
    methods = [str(e[2]) for e in edges]
    segments = np.stack([xy[i], xy[j]], axis=1)
    ax.add_collection(
        LineCollection(
            segments,
            colors=[_loop_colour(m) for m in methods],
            linewidths=style.get("linewidth", 1.6),
            linestyles=style.get("linestyle", "solid"),
            alpha=style.get("alpha", 0.9),
            zorder=3,
        )
    )
    handles = []
    for method in sorted(set(methods)):
        count = methods.count(method)
        handles.append(
            Line2D(
                [],
                [],
                color=_loop_colour(method),
                linestyle=style.get("linestyle", "solid"),
                label=f"{style.get('label_prefix', 'loop')} {method} ({count})",
            )
        )
    return handles


def _trajectory_panel(
    ax, xy: np.ndarray, times_s: np.ndarray, loop_edges, gps_xy, title: str, legend_outside: bool = False, gt_xy=None
):
    ax.plot(xy[:, 0], xy[:, 1], color="0.6", lw=0.8, zorder=1)
    sc = ax.scatter(xy[:, 0], xy[:, 1], c=times_s, s=6, cmap="viridis", zorder=2)
    handles = [
        Line2D(
            [], [], marker="o", color="w", markerfacecolor="tab:green", markersize=7, label="keyframes (colour = time)"
        )
    ]
    handles += _draw_loops(ax, xy, loop_edges)
    if gt_xy is not None and len(gt_xy):
        ax.plot(gt_xy[:, 0], gt_xy[:, 1], color="k", lw=0.9, ls="--", zorder=3)
        handles.append(Line2D([], [], color="k", lw=0.9, ls="--", label="ground truth (aligned as for the ATE)"))
    if gps_xy is not None and len(gps_xy):
        gps_xy = np.asarray(gps_xy, dtype=float)
        # Under the track and faint: hundreds of fixes must not hide the trajectory.
        ax.scatter(gps_xy[:, 0], gps_xy[:, 1], marker="x", s=8, c="tab:orange", alpha=0.45, linewidths=0.6, zorder=0)
        handles.append(Line2D([], [], marker="x", linestyle="", color="tab:orange", label=f"GPS fixes ({len(gps_xy)})"))
    ax.plot(xy[0, 0], xy[0, 1], "k^", ms=8, zorder=5)
    handles.append(Line2D([], [], marker="^", linestyle="", color="k", label="start"))
    _plan_axes(ax)
    if legend_outside:  # a long thin track: a legend inside would sit on it
        ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    else:
        ax.legend(handles=handles, loc="best", fontsize=8)
    ax.set_title(title)
    return sc


def plot_trajectory(
    path: str | os.PathLike,
    positions: np.ndarray,
    times_s: np.ndarray,
    loop_edges: Sequence[tuple[int, int, str]] = (),
    gps_xy: np.ndarray | None = None,
    odom_positions: np.ndarray | None = None,
    title_suffix: str = "",
    gt_xy: np.ndarray | None = None,
) -> Path:
    """Keyframe trajectory from above coloured by time, loop edges by method, GPS fixes as x,
    and ``gt_xy`` (a ground truth in the same frame) as a dashed line.

    With ``odom_positions`` (the same keyframes before any loop/GPS correction) the figure has
    two panels, "odometry only" and "optimised", on the same axes limits.
    """
    xy = np.asarray(positions, dtype=float)[:, :2]
    gt_xy = np.asarray(gt_xy, dtype=float)[:, :2] if gt_xy is not None and len(gt_xy) else None
    times_s = np.asarray(times_s, dtype=float)
    t_rel_s = times_s - times_s[0] if len(times_s) else times_s
    if odom_positions is None:
        span = np.ptp(xy, axis=0) + 1.0 if len(xy) else np.ones(2)
        figsize = (8, 7)
        if span[0] > _WIDE_TRACK * span[1]:  # a wide, low figure: a square one leaves a thin line
            figsize = (12, float(np.clip(10.0 * span[1] / span[0] + 2.5, 3.5, 7.0)))
        fig, ax = plt.subplots(figsize=figsize)
        sc = _trajectory_panel(
            ax, xy, t_rel_s, loop_edges, gps_xy, _title("Trajectory from above", title_suffix), gt_xy=gt_xy
        )
        fig.colorbar(sc, ax=ax, label="time since start (s)")
        return _save(fig, path)

    odom_xy = np.asarray(odom_positions, dtype=float)[:, :2]
    span = np.ptp(np.concatenate([xy, odom_xy]), axis=0) + 1.0
    # A track much wider than tall (a straight drive) gets the panels one above the other, so
    # each keeps a useful height at equal aspect.
    wide = span[0] > _WIDE_TRACK * span[1]
    if wide:
        panel_h = float(np.clip(11.0 * span[1] / span[0], 1.5, 5.0))
        fig, (ax_odom, ax_opt) = plt.subplots(2, 1, figsize=(14, 2 * panel_h + 2.2), layout="constrained")
    else:
        # Constrained layout places the colorbar shared by both panels without wasted margins.
        fig, (ax_odom, ax_opt) = plt.subplots(1, 2, figsize=(14, 6.5), layout="constrained")
    _trajectory_panel(ax_odom, odom_xy, t_rel_s, (), gps_xy, "odometry only", legend_outside=wide, gt_xy=gt_xy)
    sc = _trajectory_panel(
        ax_opt, xy, t_rel_s, loop_edges, gps_xy, "optimised (loops, GPS)", legend_outside=wide, gt_xy=gt_xy
    )
    # The faint odometry track on the optimised panel shows what each correction moved.
    ax_opt.plot(odom_xy[:, 0], odom_xy[:, 1], color="tab:gray", lw=0.8, ls="--", alpha=0.6, zorder=0)
    # Same limits on both panels so they compare at a glance (shared axes cannot keep an
    # equal aspect with datalim, so the limits are set by hand).
    every_xy = [odom_xy, xy] + ([np.asarray(gps_xy, dtype=float)[:, :2]] if gps_xy is not None and len(gps_xy) else [])
    every_xy += [gt_xy] if gt_xy is not None else []
    lo = np.min([a.min(axis=0) for a in every_xy], axis=0)
    hi = np.max([a.max(axis=0) for a in every_xy], axis=0)
    pad = 0.05 * max(float(np.max(hi - lo)), 1.0)
    for ax in (ax_odom, ax_opt):
        ax.set_xlim(lo[0] - pad, hi[0] + pad)
        ax.set_ylim(lo[1] - pad, hi[1] + pad)
        ax.set_aspect("equal", adjustable="box")
    fig.colorbar(
        sc,
        ax=[ax_odom, ax_opt],
        label="time since start (s)",
        shrink=0.8,
        location="bottom" if wide else "right",
        aspect=40 if wide else 20,
    )
    fig.suptitle(_title("Trajectory from above", title_suffix))
    return _save(fig, path, tight=False)


def plot_map(path: str | os.PathLike, xyz: np.ndarray, title_suffix: str = "", width_px: int = MAP_WIDTH_PX) -> Path:
    """The map from above, each pixel coloured by the highest point in it (elevation z).

    Drawn as an image, not as markers: every point counts and a map of millions of points is
    drawn as fast as a small one.
    """
    return plot_top_view(path, top_view([np.asarray(xyz, dtype=float)], width_px), title_suffix)


def plot_top_view(path: str | os.PathLike, view: TopView | None, title_suffix: str = "") -> Path:
    """``plot_map`` of a top view computed already (``lio.output.plot_data``; None: an empty map)."""
    top, extent = (view.top, view.extent) if view is not None else (None, (0.0, 1.0, 0.0, 1.0))
    aspect = (extent[3] - extent[2]) / max(extent[1] - extent[0], 1e-9)
    fig, ax = plt.subplots(figsize=(9, float(np.clip(1.8 + 7.0 * aspect, 4.0, 11.0))))
    if top is not None:
        # Clip colours to the 2-98 % elevation range so a few outliers do not wash out the map.
        lo, hi = np.nanpercentile(top, [2, 98])
        image = ax.imshow(
            top,
            origin="lower",
            extent=extent,
            cmap="turbo",
            vmin=lo,
            vmax=hi if hi > lo else lo + 1e-3,
            interpolation="nearest",
            # The nearest value, then its colour: the same pixels as colouring the whole image
            # first ("rgba", matplotlib's choice here), in 60 instead of 100 ms.
            interpolation_stage="data",
        )
        fig.colorbar(image, ax=ax, label="highest point, elevation z (m)", shrink=0.9)
    _plan_axes(ax, adjustable="box")
    n_points = view.n_points if view is not None else 0
    ax.set_title(_title(f"Map from above ({n_points:,} points)", title_suffix))
    return _save(fig, path, dpi=150)


def plot_elevation(
    path: str | os.PathLike,
    times_s: np.ndarray,
    height_m: np.ndarray,
    title_suffix: str = "",
    gt: tuple[np.ndarray, np.ndarray] | None = None,
    tilt_deg: float | None = None,
) -> Path:
    """Height (m) over time, relative to the first keyframe; ``gt`` = (times_s, height_m) of a
    reference on the same clock. ``tilt_deg``: the heights are along gravity, which is this far
    from the map's z; None: they are the map's z (no IMU saw gravity)."""
    times_s = np.asarray(times_s, dtype=float)
    t0 = times_s[0] if len(times_s) else 0.0
    fig, ax = plt.subplots(figsize=(10, 4.5))
    ax.plot(times_s - t0, height_m, color="tab:blue", lw=1.2, label="estimate")
    if gt is not None:
        gt_t, gt_h = (np.asarray(a, dtype=float) for a in gt)
        ax.plot(gt_t - t0, gt_h, color="k", lw=1.0, ls="--", label="ground truth (aligned as for the ATE)")
    ax.set_xlabel("time since start (s)")
    if tilt_deg is None:
        ax.set_ylabel("z in the map frame (m)")
        title = "Height: map z (no IMU, so not levelled by gravity)"
    else:
        ax.set_ylabel("height along gravity (m)")
        title = f"Height along gravity (measured by the IMU, {tilt_deg:.2f}° from the map's z)"
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best")
    ax.set_title(_title(title, title_suffix))
    return _save(fig, path)


def plot_timing(
    path: str | os.PathLike, times_s: np.ndarray | None, per_scan_ms: dict[str, np.ndarray], title_suffix: str = ""
) -> Path:
    """Processing time per scan, one stacked band per stage, with the mean total in the title.

    ``times_s`` are the scans' stamps (None: plotted against the scan number). The y axis stops
    near the 95th percentile, so one slow scan (the first one, or one with a loop check) does not
    flatten the rest; its value is written on the plot.
    """
    stages = list(per_scan_ms)
    values = np.array([np.asarray(per_scan_ms[s], dtype=float) for s in stages]).reshape(len(stages), -1)
    n = values.shape[1]
    if times_s is None:
        x, xlabel = np.arange(n, dtype=float), "scan number (skipped scans left out)"
    else:
        times_s = np.asarray(times_s, dtype=float)
        x, xlabel = times_s - (times_s[0] if len(times_s) else 0.0), "scan time since start (s)"
    fig, ax = plt.subplots(figsize=(10, 4.5))
    total = values.sum(axis=0) if stages else np.zeros(0)
    clipped = ""
    if stages and n:
        ax.stackplot(
            x, values, labels=[f"{s} (mean {v.mean():.1f} ms)" for s, v in zip(stages, values)], alpha=0.85, step="mid"
        )
        top = 1.15 * float(np.percentile(total, 95))
        if total.max() > 1.5 * top:
            ax.set_ylim(0.0, top)
            clipped = f", axis cut: max {total.max():.0f} ms at {x[int(np.argmax(total))]:g}"
        ax.legend(loc="upper left", fontsize=8, ncol=2)
    mean_total = float(total.mean()) if total.size else 0.0
    ax.set_xlabel(xlabel)
    ax.set_ylabel("time per scan (ms)")
    ax.grid(True, alpha=0.3)
    ax.set_title(_title(f"Processing time per scan (mean total {mean_total:.1f} ms{clipped})", title_suffix))
    return _save(fig, path)


def plot_loops(
    path: str | os.PathLike, positions: np.ndarray, loop_records: Sequence[dict], title_suffix: str = ""
) -> Path:
    """Loop candidates on the trajectory: accepted solid, rejected dashed, coloured by method.

    ``loop_records`` are dicts with keys query, match (keyframe indices), method, accepted.
    """
    xy = np.asarray(positions, dtype=float)[:, :2]
    fig, ax = plt.subplots(figsize=(8, 7))
    ax.plot(xy[:, 0], xy[:, 1], color="0.4", lw=1.0, zorder=1)
    handles = [Line2D([], [], color="0.4", label=f"trajectory ({len(xy)} keyframes)")]
    accepted = [(r["query"], r["match"], r["method"]) for r in loop_records if r.get("accepted")]
    rejected = [(r["query"], r["match"], r["method"]) for r in loop_records if not r.get("accepted")]
    handles += _draw_loops(ax, xy, accepted, label_prefix="accepted")
    handles += _draw_loops(ax, xy, rejected, linestyle="dashed", alpha=0.4, linewidth=0.8, label_prefix="rejected")
    _plan_axes(ax)
    ax.legend(handles=handles, loc="best", fontsize=8)
    ax.set_title(_title(f"Loop closures: {len(accepted)} accepted, {len(rejected)} rejected", title_suffix))
    return _save(fig, path)


def plot_gps(
    path: str | os.PathLike,
    trajectory_en: np.ndarray,
    fixes_en: np.ndarray,
    outliers_en: np.ndarray,
    agreement: dict,
    title_suffix: str = "",
) -> Path:
    """The optimised trajectory over the GPS fixes, in metres east and north of the ENU origin
    (the first fix), with the fixes the outlier gate rejected and the agreement figures."""
    fig, ax = plt.subplots(figsize=(9, 8))
    fixes_en, outliers_en = np.asarray(fixes_en).reshape(-1, 2), np.asarray(outliers_en).reshape(-1, 2)
    ax.scatter(fixes_en[:, 0], fixes_en[:, 1], marker="x", s=10, c="tab:orange", linewidths=0.7, alpha=0.6, zorder=1)
    handles = [Line2D([], [], marker="x", linestyle="", color="tab:orange", label=f"accepted fixes ({len(fixes_en)})")]
    if len(outliers_en):
        ax.scatter(outliers_en[:, 0], outliers_en[:, 1], marker="o", s=18, facecolors="none", edgecolors="tab:red")
        handles.append(
            Line2D(
                [], [], marker="o", linestyle="", markerfacecolor="none", color="tab:red",
                label=f"rejected as outliers ({len(outliers_en)})",
            )
        )  # fmt: skip
    (line,) = ax.plot(trajectory_en[:, 0], trajectory_en[:, 1], "-", color="tab:blue", lw=1.2, zorder=2)
    line.set_label("optimised trajectory (antenna)")
    handles.insert(0, line)
    ax.legend(handles=handles, loc="best", fontsize=8)
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    compared = agreement.get("fixes_compared", 0)
    of = f" of the {len(fixes_en)} accepted, those within the trajectory's time" if compared != len(fixes_en) else ""
    figures = (
        f"horizontal RMS {agreement.get('horizontal_rms_m', float('nan')):.2f} m, "
        f"max {agreement.get('horizontal_max_m', float('nan')):.2f} m over {compared} fixes{of}"
    )
    ax.set_title(_title(f"Trajectory over GPS (ENU): {figures}", title_suffix))
    return _save(fig, path)
