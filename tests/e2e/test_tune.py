"""lio tune (issue 13): Optuna studies on a real Dask LocalCluster, stored in SQLite."""

from __future__ import annotations

import csv

import optuna
import pytest
import yaml

from lio.commands.cli import main
from lio.commands.tune import parse_space, to_liosam_params, tune
from lio.commands.tune_space import DEFAULT_SPACE_2D
from lio.config import load_config
from lio.errors import ConfigError

SPACE = {"mapping.keyframe_dist_m": [0.3, 3.0], "surroundingkeyframeAddingAngleThreshold": [0.1, 0.4]}


@pytest.fixture()
def bad_config(drive_bag):
    """The drive's config with keyframes 15 m apart (clipped to the space's 3 m in trial 0)."""
    cfg, _ = load_config(drive_bag.config_yaml)
    cfg.mapping.keyframe_dist_m = 15.0
    cfg.mapping.keyframe_angle_rad = 1.5
    cfg.loop.enable = False
    return cfg


@pytest.mark.slow
def test_study_improves_on_a_bad_base_config_and_resumes(drive_bag, bad_config, tmp_path):
    out = tmp_path / "tune"
    args = dict(gts=[drive_bag.gt_lidar_tum], space=parse_space(SPACE), jobs=2, objective="ate")
    study = tune([drive_bag.bag_path], bad_config, out, trials=4, **args)
    values = [t.value for t in study.trials]
    assert len(values) == 4 and all(v is not None for v in values)
    assert study.trials[0].params["mapping.keyframe_dist_m"] == 3.0  # the base, clipped to the space
    assert study.best_value < values[0]  # the search beat the base config
    best = yaml.safe_load((out / "best.yaml").read_text())
    assert best["mapping"]["keyframe_dist_m"] == pytest.approx(study.best_params["mapping.keyframe_dist_m"])
    liosam = yaml.safe_load((out / "best_params.yaml").read_text())["lio_sam"]
    assert liosam["surroundingkeyframeAddingDistThreshold"] == pytest.approx(best["mapping"]["keyframe_dist_m"])
    assert (out / "history.png").stat().st_size > 5000
    with open(out / "trials.csv", newline="") as f:
        assert [r["state"] for r in csv.DictReader(f)] == ["COMPLETE"] * 4

    # The same study name and storage continue the study.
    again = tune([drive_bag.bag_path], bad_config, out, trials=2, **args)
    assert [t.number for t in again.trials] == list(range(6))
    stored = optuna.load_study(study_name="lio-tune", storage=f"sqlite:///{out / 'study.db'}")
    assert len(stored.trials) == 6 and stored.trials[1].params == study.trials[1].params


@pytest.mark.slow
def test_failing_trials_are_recorded_and_the_study_goes_on(drive_bag, bad_config, tmp_path, capsys):
    """rpe needs a 100 m segment and the 12 s drive is 67 m: every trial fails with that reason."""
    cfg_path = tmp_path / "bad.yaml"
    cfg_path.write_text(bad_config.to_yaml())
    space = tmp_path / "space.yaml"
    space.write_text(yaml.safe_dump(SPACE))
    out = tmp_path / "tune"
    argv = ["tune", str(drive_bag.bag_path), "-c", str(cfg_path), "--gt", str(drive_bag.gt_lidar_tum)]
    rc = main([*argv, "--space", str(space), "--trials", "2", "--objective", "rpe", "--out", str(out)])
    captured = capsys.readouterr()
    assert rc == 2 and "no trial of study 'lio-tune' completed" in captured.err
    with open(out / "trials.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [r["state"] for r in rows] == ["FAIL", "FAIL"]
    assert all("shorter than one 100 m segment" in r["error"] for r in rows)


def test_search_space_errors_before_any_trial():
    with pytest.raises(ConfigError, match="unknown config key 'mapping.keyframe_dist'.*keyframe_dist_m"):
        parse_space({"mapping.keyframe_dist": [0.5, 1.0]})
    with pytest.raises(ConfigError, match="empty range"):
        parse_space({"mapping.keyframe_dist_m": [1.0, 1.0]})
    with pytest.raises(ConfigError, match="not a number"):
        parse_space({"loop.method": [0, 1]})
    with pytest.raises(ConfigError, match="log-scaled"):
        parse_space({"imu.acc_noise": {"low": 0.0, "high": 1.0, "log": True}})
    with pytest.raises(ConfigError, match="space is empty"):
        parse_space({})
    (p,) = parse_space({"mappingCornerLeafSize": [0.1, 0.3]})  # LIO-SAM's name
    assert p.key == "mapping.corner_leaf_m"


def test_liosam_params_round_trip(drive_config, tmp_path):
    path = tmp_path / "params.yaml"
    drive_config.mapping.keyframe_dist_m = 1.7
    path.write_text(to_liosam_params(drive_config))
    back, _ = load_config(path)
    assert back.mapping.keyframe_dist_m == 1.7
    assert back.imu.acc_noise == drive_config.imu.acc_noise


@pytest.mark.slow
def test_a_worker_killed_mid_study_is_retried_and_every_trial_accounted_for(drive_bag, bad_config, tmp_path):
    import os
    import signal
    import threading

    from dask.distributed import LocalCluster

    killed = []
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0") as cluster:

        def kill_a_worker(trial, study):
            if trial.number == 1:  # the second round starts now; each trial maps for a few seconds
                pid = next(iter(cluster.workers.values())).process.pid

                def kill():
                    os.kill(pid, signal.SIGKILL)
                    killed.append(pid)

                # Soon, while the next trials map: at 2 s a fast machine had finished them (the
                # worker gone, nothing killed).
                threading.Timer(0.3, kill).start()

        study = tune(
            [drive_bag.bag_path],
            bad_config,
            tmp_path / "tune",
            gts=[drive_bag.gt_lidar_tum],
            space=parse_space(SPACE),
            trials=4,
            jobs=2,
            scheduler=cluster.scheduler_address,
            on_trial=kill_a_worker,
        )
    assert killed
    assert [t.state.name for t in study.trials] == ["COMPLETE"] * 4


@pytest.mark.slow
def test_multi_objective_map_scores_and_pareto_front(drive_bag, bad_config, tmp_path):
    """Error and wall time together: a Pareto front, plotted; every score is kept per trial."""
    import matplotlib

    from lio.commands.tune import summary

    out = tmp_path / "tune"
    style_before = dict(matplotlib.rcParams)
    study = tune([drive_bag.bag_path], bad_config, out, gts=[drive_bag.gt_lidar_tum], space=parse_space(SPACE),
                 trials=3, jobs=2, objective="ate,time")  # fmt: skip
    assert dict(matplotlib.rcParams) == style_before  # Optuna's plot style stays in its plots
    assert len(study.directions) == 2 and all(len(t.values) == 2 for t in study.trials)
    assert (out / "pareto.png").stat().st_size > 5000
    with open(out / "trials.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert {r["pareto"] for r in rows} <= {"True", "False"} and "True" in {r["pareto"] for r in rows}
    for r, t in zip(rows, study.trials):
        assert float(r["value_ate"]) == pytest.approx(t.values[0]) == pytest.approx(float(r["score_ate"]))
        assert r["score_map"] == "" and float(r["score_time"]) > 0  # the map score costs a pass: only when asked
    text = summary(study, bad_config)
    assert "Pareto front" in text and "ate" in text and "time" in text
    with pytest.raises(ConfigError, match="optimises ate,time, not ate"):
        tune([drive_bag.bag_path], bad_config, out, gts=[drive_bag.gt_lidar_tum], trials=1, objective="ate")


@pytest.mark.slow
def test_map_objective_needs_no_reference_and_a_timeout_fails_the_trial(drive_bag, bad_config, tmp_path, capsys):
    study = tune([drive_bag.bag_path], bad_config, tmp_path / "m", space=parse_space(SPACE), trials=2, jobs=2,
                 objective="map")  # fmt: skip
    assert [t.state.name for t in study.trials] == ["COMPLETE"] * 2
    assert all(t.value == pytest.approx(t.user_attrs["scores"]["map"]) for t in study.trials)
    assert all(t.user_attrs["scores"]["map_entropy"] < 0 for t in study.trials)
    assert all(t.user_attrs["scores"]["ate"] is None for t in study.trials)  # no --gt given
    cfg_path = tmp_path / "bad.yaml"
    cfg_path.write_text(bad_config.to_yaml())
    out = tmp_path / "t"
    rc = main(["tune", str(drive_bag.bag_path), "-c", str(cfg_path), "--objective", "map", "--trials", "2",
               "--trial-timeout", "0.2", "--out", str(out)])  # fmt: skip
    assert rc == 2 and "no trial of study 'lio-tune' completed" in capsys.readouterr().err
    with open(out / "trials.csv", newline="") as f:
        assert all("passed --trial-timeout 0.2 s" in r["error"] for r in csv.DictReader(f))


class _Done:
    """A finished Dask future's stand-in for the pruning test."""

    def __init__(self, value):
        self.value, self.cancelled = value, False

    def result(self):
        return {"bag": f"b{self.value}.bag", "values": [self.value], "scores": {"ate": self.value}, "wall_s": 1.0}

    def cancel(self):
        self.cancelled = True


def test_a_hopeless_trial_is_pruned_after_its_first_bag(tmp_path):
    from lio.commands.tune import PRUNER_STARTUP_TRIALS, _finish, _open_study

    study = _open_study("p", f"sqlite:///{tmp_path / 's.db'}", ["ate"])
    for k in range(PRUNER_STARTUP_TRIALS + 1):
        _finish(study, study.ask(), [_Done(1.0 + 0.1 * k), _Done(1.0)], None)
    trial = study.ask()
    rest = _Done(1.0)
    _finish(study, trial, [_Done(50.0), rest], None)
    assert study.trials[-1].state.name == "PRUNED" and rest.cancelled
    assert study.trials[-1].user_attrs["pruned"] == "after 1 of 2 bags"
    good = study.ask()
    _finish(study, good, [_Done(0.5), _Done(0.5)], None)
    assert study.trials[-1].state.name == "COMPLETE" and study.trials[-1].value == 0.5


def test_objectives_are_checked():
    from lio.commands.tune import parse_objectives

    assert parse_objectives("ate,time") == ["ate", "time"]
    for bad in ("time", "ate,ate", "speed", ""):
        with pytest.raises(ConfigError, match="--objective"):
            parse_objectives(bad)


def test_package_level_tune_and_batch_are_the_functions():
    import lio
    import lio.commands.batch
    import lio.commands.tune

    assert lio.tune is lio.commands.tune.tune and lio.batch is lio.commands.batch.batch


def test_a_journal_file_storage_holds_the_study(tmp_path):
    from lio.commands.tune import _finish, _open_study

    (tmp_path / "j").mkdir()
    url = f"journal:{tmp_path / 'j' / 'study.log'}"
    study = _open_study("j", url, ["ate"])
    _finish(study, study.ask(), [_Done(0.7)], None)
    again = _open_study("j", url, ["ate"])
    assert [t.value for t in again.trials] == [0.7] and (tmp_path / "j" / "study.log").stat().st_size > 0


def test_a_run_that_lost_the_map_counts_as_diverged():
    from lio.commands.tune import divergence

    lost = {"scans": {"mapped": 150, "skipped": {"process_interval": 200, "registration_failed:too few": 49}}}
    assert divergence(lost) == "diverged: scan-to-map registration failed on 49 of 199 scans"
    fine = {"scans": {"mapped": 190, "skipped": {"registration_failed:too few": 9, "few_features": 30}}}
    assert divergence(fine) is None


@pytest.fixture(scope="module")
def house_2d(tmp_path_factory):
    """25 s of the simulated TurtleBot3 house: a LaserScan bag with wheel odometry and ground truth."""
    from lio.sim.turtlebot import simulate_2d

    return simulate_2d(tmp_path_factory.mktemp("house") / "sim", "turtlebot-house", seed=3, duration_s=25.0)


@pytest.mark.slow
def test_a_2d_bag_is_tuned_over_the_2d_methods_keys(house_2d, tmp_path):
    """Without a space, a LaserScan bag's study searches the 2D method's keys (graphslam's, then
    gmapping's), trial 0 is the base config, and best.yaml carries the best trial's values."""
    cfg, _ = load_config(house_2d.config_yaml)
    for method in ("graphslam", "gmapping"):
        cfg.slam2d.method = method
        out = tmp_path / method
        study = tune([house_2d.bag_path], cfg, out, gts=[house_2d.gt_tum], trials=3, jobs=2, objective="ate")
        assert [t.state.name for t in study.trials] == ["COMPLETE"] * 3
        keys = set(study.trials[0].params)
        assert keys == set(DEFAULT_SPACE_2D[method]), keys
        assert study.trials[0].params == {k: getattr(cfg.slam2d, k.split(".")[1]) for k in keys}
        assert all(0 < t.value < 0.1 for t in study.trials)  # an ATE of the house, in metres
        best = yaml.safe_load((out / "best.yaml").read_text())["slam2d"]
        assert {k: best[k.split(".")[1]] for k in keys} == pytest.approx(study.best_params)


@pytest.mark.slow
def test_a_carmen_log_is_tuned_on_its_relations(tmp_path, capsys):
    """lio tune on the ACES slice with --objective relations: the trials' value is the mean
    translational error of the log's relations, as lio eval --relations gives it."""
    from lio.commands.cli import main as lio_main

    data = __import__("pathlib").Path(__file__).resolve().parents[1] / "data"
    log, relations = data / "aces_0-60s.clf.bz2", data / "aces_0-60s.relations"
    out = tmp_path / "study"
    rc = lio_main(
        ["tune", str(log), "--gt", str(relations), "--objective", "relations", "--trials", "2", "-o", str(out), "-q"]
    )
    assert rc == 0, capsys.readouterr().err
    with open(out / "trials.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [r["state"] for r in rows] == ["COMPLETE"] * 2
    (trial0,) = (out / "trials" / "00000").iterdir()  # the log's folder
    capsys.readouterr()
    assert (
        lio_main(["eval", "--relations", str(relations), str(trial0 / "poses.tum"), "--json", str(tmp_path / "e.json")])
        == 0
    )
    mean_m = __import__("json").loads((tmp_path / "e.json").read_text())["translation_m"]["mean"]
    # The trial scores its poses in memory, lio eval reads poses.tum (9 decimals): the same
    # figure to the file's rounding (about 1e-9 m per pose; a different metric is off by far more).
    assert float(rows[0]["value_relations"]) == pytest.approx(mean_m, rel=1e-6)
    assert 0.005 < mean_m < 0.2
