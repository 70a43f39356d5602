"""Every figure is written as a PNG of a sensible size with real content on it."""

from __future__ import annotations

import matplotlib.image as mpimg
import numpy as np
import pytest

from lio.output import plots
from lio.output.plot_data import corrected, top_view


def _ink_fraction(path) -> float:
    """Fraction of pixels that are not (near-)white background."""
    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[0] >= 300 and img.shape[1] >= 300
    return float((img[..., :3] < 0.9).any(axis=2).mean())


@pytest.fixture(scope="module")
def run():
    n = 300
    t = np.linspace(0, 120, n)
    a = np.linspace(0, 2 * np.pi, n)
    positions = np.column_stack([30 * np.cos(a), 20 * np.sin(a), 0.5 * np.sin(3 * a)])
    odom = positions + np.column_stack([0.02 * np.arange(n), 0.01 * np.arange(n), np.zeros(n)])
    return t, positions, odom


def test_trajectory_single_panel(tmp_path, run):
    t, positions, _ = run
    loops = [(290, 2, "radius"), (250, 40, "scancontext")]
    gps = positions[::20, :2] + 0.5
    path = plots.plot_trajectory(
        tmp_path / "trajectory.png", positions, t, loops, gps_xy=gps, title_suffix="walk.bag / default.yaml"
    )
    assert _ink_fraction(path) > 0.03


def test_trajectory_two_panels_are_wider(tmp_path, run):
    t, positions, odom = run
    one = plots.plot_trajectory(tmp_path / "one.png", positions, t)
    two = plots.plot_trajectory(
        tmp_path / "two.png", positions, t, [(290, 2, "radius")], odom_positions=odom, title_suffix="walk.bag"
    )
    w_one = mpimg.imread(one).shape[1]
    w_two = mpimg.imread(two).shape[1]
    assert w_two > 1.5 * w_one
    assert _ink_fraction(two) > 0.03


def test_map_draws_every_point_as_a_top_view(tmp_path):
    rng = np.random.default_rng(0)
    xyz = rng.uniform([-50, -50, 0], [50, 50, 5], (400_000, 3))
    full = plots.plot_map(tmp_path / "full.png", xyz, title_suffix="walk.bag")
    # A 10 m wide street only: the same figure with most of the square empty.
    street = plots.plot_map(tmp_path / "street.png", np.vstack([xyz[np.abs(xyz[:, 1]) < 5], [[0, -50, 0], [0, 50, 0]]]))
    assert _ink_fraction(full) > 0.15  # 400k points fill the 100 m square
    assert _ink_fraction(full) > 2 * _ink_fraction(street)
    nan_row = plots.plot_map(tmp_path / "nan.png", np.vstack([xyz[:1000], [[np.nan, 0, 0]]]))
    assert nan_row.is_file()


def test_top_view_keeps_the_highest_point():
    xyz = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 3.0], [10.0, 5.0, -2.0]])
    view = top_view([xyz[:1], xyz[1:]], width_px=10)  # the parts of a map, as the run passes them
    top, extent = view.top, view.extent
    assert view.n_points == 3
    assert np.nanmax(top) == 3.0 and np.nanmin(top) == -2.0
    assert top[0, 0] == 3.0 and top[-1, -1] == -2.0
    assert np.isnan(top).sum() == top.size - 2
    assert extent[0] == 0.0 and extent[1] >= 10.0 and extent[2] == 0.0 and extent[3] >= 5.0


def test_top_view_leaves_out_non_finite_points_and_is_none_without_any():
    xyz = np.array([[0.0, 0.0, 1.0], [np.nan, 0.0, 9.0], [4.0, np.inf, 9.0], [2.0, 1.0, 0.5]], dtype=np.float32)
    view = top_view([xyz], width_px=4)
    assert view.n_points == 2 and np.nanmax(view.top) == 1.0 and view.extent[0] == 0.0
    assert top_view([xyz[1:3]], width_px=4) is None and top_view([np.zeros((0, 3))], width_px=4) is None


def test_map_empty_cloud_still_writes(tmp_path):
    path = plots.plot_map(tmp_path / "map.png", np.zeros((0, 3)))
    assert path.is_file() and _ink_fraction(path) > 0.005  # axes and title


def test_elevation_with_ground_truth(tmp_path, run):
    t, positions, _ = run
    path = plots.plot_elevation(
        tmp_path / "elevation.png", t, positions[:, 2], "walk.bag", gt=(t, positions[:, 2] + 0.1)
    )
    assert _ink_fraction(path) > 0.02


def test_timing_stacked_stages(tmp_path, run):
    t, _, _ = run
    rng = np.random.default_rng(1)
    stages = {
        "deskew": rng.uniform(2, 4, len(t)),
        "features": rng.uniform(5, 8, len(t)),
        "registration": rng.uniform(20, 40, len(t)),
    }
    path = plots.plot_timing(tmp_path / "timing.png", t, stages, "walk.bag")
    assert _ink_fraction(path) > 0.1


def test_loops_accepted_and_rejected(tmp_path, run):
    _, positions, _ = run
    records = [
        {"query": 290, "match": 3, "method": "radius", "accepted": True},
        {"query": 280, "match": 15, "method": "scancontext", "accepted": True},
        {"query": 200, "match": 100, "method": "scancontext", "accepted": False},
    ]
    path = plots.plot_loops(tmp_path / "loops.png", positions, records, "walk.bag")
    assert _ink_fraction(path) > 0.02
    img = mpimg.imread(path)[..., :3]
    # Radius loops are drawn in tab:red (214, 39, 40): some pixels must have that colour.
    red = np.abs(img - np.array([214, 39, 40]) / 255).max(axis=2) < 0.08
    assert red.sum() > 20


def test_loop_colours_differ_by_method():
    assert plots._loop_colour("radius") != plots._loop_colour("scancontext")
    assert plots._loop_colour("unknown") not in (plots._loop_colour("radius"), plots._loop_colour("scancontext"))


def test_saving_skips_the_extra_draw_and_writes_the_same_file(tmp_path, run, monkeypatch):
    """``_save`` drops the layout engine tight_layout leaves behind, so savefig does not draw
    the figure twice; the file is byte for byte the one tight_layout + savefig writes."""
    import matplotlib.figure
    import matplotlib.pyplot as plt

    t, positions, _ = run

    def figure():
        fig, ax = plt.subplots(figsize=(6, 5))
        sc = ax.scatter(positions[:, 0], positions[:, 1], c=t, s=6)
        fig.colorbar(sc, ax=ax, label="time (s)")
        return fig

    fig = figure()
    fig.tight_layout()
    fig.savefig(tmp_path / "plain.png", dpi=plots._DPI, pil_kwargs={"compress_level": plots.PNG_COMPRESS_LEVEL})
    plt.close(fig)
    draws = []
    real_draw = matplotlib.figure.Figure.draw
    monkeypatch.setattr(matplotlib.figure.Figure, "draw", lambda self, r: draws.append(1) or real_draw(self, r))
    plots._save(figure(), tmp_path / "saved.png")
    assert (tmp_path / "saved.png").read_bytes() == (tmp_path / "plain.png").read_bytes()
    assert len(draws) == 1


def test_the_odometry_panel_is_drawn_only_when_loops_or_gps_moved_the_keyframes():
    """Without a loop or a GPS factor, "odometry only" and "optimised" are one trajectory:
    trajectory.png then has one panel (the run's figure and `lio plot`'s alike)."""
    assert not corrected([], {"enabled": False})
    assert not corrected([], {"received": 40, "accepted": 40, "factors_added": 0})
    assert not corrected([], None)
    assert not corrected([], "garbled")
    assert corrected([(12, 3, "radius")], {"enabled": False})
    assert corrected([], {"received": 40, "factors_added": 2})
