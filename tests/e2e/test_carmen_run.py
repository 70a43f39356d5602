"""A real CARMEN log slice (tests/data/README.md) through the commands a user runs on it."""

from __future__ import annotations

import json
from pathlib import Path

from lio.commands.cli import main

DATA = Path(__file__).parents[1] / "data"
ACES = DATA / "aces_0-60s.clf.bz2"
RELATIONS = DATA / "aces_0-60s.relations"


def test_run_info_eval_and_compare2d_on_a_carmen_log(tmp_path, capsys):
    assert main(["info", str(ACES)]) == 0
    out = capsys.readouterr().out
    assert "CARMEN log" in out and "FLASER, 371 scans" in out and "50 m or more are 'no return'" in out
    run = tmp_path / "run"
    assert main(["run", str(ACES), "-o", str(run), "-q", "--no-plots"]) == 0
    report = json.loads((run / "report.json").read_text())
    assert report["mode"] == "2d" and report["scans"]["used"] == 371
    # Loop candidates whose ICP match failed were searched again over a window, and some closed.
    assert report["counts"]["loops_wide"] >= 1 and report["counts"]["loops"] >= 3
    capsys.readouterr()
    assert main(["eval", "--relations", str(RELATIONS), str(run)]) == 0
    table = capsys.readouterr().out
    assert "relations used: 45 of 45" in table and "absolute translational error" in table
    trans_m = float(table.split("absolute translational error")[1].split()[0])
    assert trans_m < 0.1  # a minute of ACES, mapped: centimetres per relation
    assert main(["eval", "--relations", str(RELATIONS), str(run), "--json", str(tmp_path / "m.json")]) == 0
    assert json.loads((tmp_path / "m.json").read_text())["used"] == 45
    cmp = tmp_path / "cmp"
    rc = main(["compare2d", str(ACES), "-o", str(cmp), "--methods", "graphslam", "--relations", str(RELATIONS)])
    assert rc == 0
    rows = json.loads((cmp / "comparison.json").read_text())["rows"]
    assert {r["method"] for r in rows} == {"wheel odometry", "graphslam"}
    assert all(r["relations"]["used"] == 45 for r in rows)


def test_eval_relations_that_match_no_pose_is_an_error(tmp_path, capsys):
    poses = tmp_path / "poses.tum"
    poses.write_text("1.0 0 0 0 0 0 0 1\n2.0 1 0 0 0 0 0 1\n")
    assert main(["eval", "--relations", str(RELATIONS), str(poses)]) == 2
    assert "none of the 45 relations" in capsys.readouterr().err


def test_gmapping_with_many_particles_keeps_its_maps_small(tmp_path, capsys):
    """100 particles at GMapping's 0.05 m on a minute of ACES: as whole grids over the route's
    bounding box they would take gigabytes; patches shared until written take what was seen."""
    from lio.config import load_config
    from lio.slam2d.bag2d import read_inputs
    from lio.slam2d.gmapping import map_spec
    from lio.slam2d.motion import chain, scan_increments

    cfg = tmp_path / "gm.yaml"
    cfg.write_text("slam2d:\n  method: gmapping\n  particles: 100\n  delta: 0.05\n")
    run = tmp_path / "run"
    assert main(["run", str(ACES), "-c", str(cfg), "-o", str(run), "-q", "--no-plots"]) == 0, capsys.readouterr().err
    report = json.loads((run / "report.json").read_text())
    counts = report["counts"]
    assert counts["particles"] == 100 and counts["resamples"] > 0
    used, _ = load_config(run / "config.yaml")
    inputs = read_inputs(ACES, used.topics)
    whole_mb = map_spec(inputs, chain(scan_increments(inputs)), used.slam2d, 50.0).cells * 100 * 24 / 2**20
    assert whole_mb > 8000 and counts["map_mb"] < whole_mb / 16  # 10 GB as whole grids; about 0.4 GB here
    capsys.readouterr()
    assert main(["eval", "--relations", str(RELATIONS), str(run)]) == 0
    trans_m = float(capsys.readouterr().out.split("absolute translational error")[1].split()[0])
    assert trans_m < 0.1


def test_gmapping_maps_that_outgrow_their_bound_are_an_error_that_says_what_to_change(tmp_path, capsys, monkeypatch):
    import lio.slam2d.gmapping as gmapping

    monkeypatch.setattr(gmapping, "MAX_MAP_BYTES", 16 << 20)
    cfg = tmp_path / "gm.yaml"
    cfg.write_text("slam2d:\n  method: gmapping\n")
    out = tmp_path / "run"
    assert main(["run", str(ACES), "-c", str(cfg), "-o", str(out), "-q"]) == 2
    err = capsys.readouterr().err
    assert "outgrew" in err and "slam2d.delta" in err and "slam2d.particles" in err and "Traceback" not in err
    assert not out.exists()
