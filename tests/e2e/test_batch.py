"""lio batch (issue 13, its batch half): bags mapped in parallel on a real Dask LocalCluster."""

from __future__ import annotations

import csv
import shutil

import pytest

from lio.commands.batch import plan
from lio.commands.cli import main
from lio.errors import ConfigError


@pytest.mark.slow
def test_batch_of_three_bags_one_corrupt(drive_bag, tmp_path, capsys):
    corrupt = tmp_path / "corrupt.bag"
    corrupt.write_bytes(drive_bag.bag_path.read_bytes()[:300_000])  # ends inside the first chunk
    drive, again = tmp_path / "drive.bag", tmp_path / "again.bag"
    shutil.copy(drive_bag.bag_path, drive)
    shutil.copy(drive_bag.bag_path, again)
    out = tmp_path / "batch"
    args = ["batch", str(drive), str(again), str(corrupt), "--config", str(drive_bag.config_yaml)]
    rc = main([*args, "--out", str(out), "--jobs", "2"])
    captured = capsys.readouterr()
    assert rc == 2, captured.err
    assert "1 of 3 bags failed" in captured.err and "corrupt.bag" in captured.err
    with open(out / "summary.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [r["status"] for r in rows] == ["ok", "ok", "failed"]  # in the bags' order
    assert "no scan was mapped" in rows[2]["error"]
    for r in rows[:2]:
        assert float(r["length_m"]) > 20 and int(r["keyframes"]) > 5 and float(r["real_time_factor"]) > 0
    assert (out / "drive" / "poses.tum").is_file() and (out / "again" / "GlobalMap.pcd").is_file()
    # Parallel runs of one bag on two workers give the same files.
    assert (out / "drive" / "poses.tum").read_bytes() == (out / "again" / "poses.tum").read_bytes()
    assert not (out / "corrupt").exists()  # a failed run leaves no folder behind
    assert "drive.bag" in captured.out and "failed" in captured.out  # the printed table

    # Rerun: the complete results are kept, not mapped again.
    before = (out / "drive" / "poses.tum").stat().st_mtime_ns
    rc = main(["batch", str(drive), str(again), "--config", str(drive_bag.config_yaml), "--out", str(out)])
    assert rc == 0
    with open(out / "summary.csv", newline="") as f:
        assert [r["status"] for r in csv.DictReader(f)] == ["skipped (complete)"] * 2
    assert (out / "drive" / "poses.tum").stat().st_mtime_ns == before


def test_batch_plan_checks_inputs_before_running(drive_bag, tmp_path):
    other = tmp_path / "x" / "sim.bag"
    other.parent.mkdir()
    shutil.copy(drive_bag.bag_path, other)
    with pytest.raises(ConfigError, match="share the result folder 'sim'"):
        plan([drive_bag.bag_path, other], tmp_path / "out")
    with pytest.raises(ConfigError, match="bags not found"):
        plan([tmp_path / "missing.bag"], tmp_path / "out")
    with pytest.raises(ConfigError, match="1 --gt files for 2 bags"):
        plan([drive_bag.bag_path, tmp_path / "x"], tmp_path / "out", [drive_bag.gt_lidar_tum])
    assert not (tmp_path / "out").exists()


def test_local_workers_keep_glibc_malloc_thresholds_that_do_not_unmap_every_array():
    """Dask's nanny sets MALLOC_TRIM_THRESHOLD_=65536, which alone made every array above
    128 KiB an mmap and munmap; the workers lio starts get fixed thresholds at glibc's ceiling."""
    import os

    from lio.commands.batch import WORKER_MALLOC_ENV, dask_client

    client, cluster = dask_client(1, None)
    try:
        env = client.submit(lambda: {k: os.environ.get(k) for k in WORKER_MALLOC_ENV}, pure=False).result(timeout=60)
    finally:
        client.close()
        cluster.close()
    assert env == {k: str(v) for k, v in WORKER_MALLOC_ENV.items()}
