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
