"""The sweep on a Dask or a Ray cluster of separate processes gives the local run's files, byte for byte."""

import json

from app.cli import main
from pipeline.cluster import dask_cluster, ray_cluster

SWEEP = ["simulate", "--grid", "5", "--runs", "3", "--episodes", "6", "--placements", "0,0;4,0", "--algorithms", "q,clear,ps-pstar"]


def test_a_sweep_on_a_dask_cluster_gives_the_local_summary_byte_for_byte(tmp_path):
    # two placements are two chunks, so the cluster runs tasks of its own; a `dask scheduler`
    # and two `dask worker` processes, started and stopped here
    assert main([*SWEEP, "--jobs", "1", "--out", str(tmp_path / "local")]) == 0
    with dask_cluster(workers=2) as address:
        assert main([*SWEEP, "--scheduler", address, "--out", str(tmp_path / "dask")]) == 0
        assert main([*SWEEP, "--backend", "dask", "--scheduler", address, "--jobs", "2", "--out", str(tmp_path / "dask2")]) == 0
    local = (tmp_path / "local" / "summary.json").read_bytes()
    assert (tmp_path / "dask" / "summary.json").read_bytes() == local
    assert (tmp_path / "dask2" / "summary.json").read_bytes() == local
    assert (tmp_path / "dask" / "curves.npz").read_bytes() == (tmp_path / "local" / "curves.npz").read_bytes()
    assert len(json.loads(local)["results"]) == 6


def test_a_sweep_on_a_ray_cluster_gives_the_local_files_byte_for_byte(tmp_path, monkeypatch):
    # a `ray start --head` (no CPUs) and a worker node of two CPUs, started and stopped here;
    # the command connects through RAY_ADDRESS, as the recipe says, and its two chunks run
    # in two Ray worker processes
    assert main([*SWEEP, "--jobs", "1", "--out", str(tmp_path / "local")]) == 0
    with ray_cluster(workers=1, cpus=2) as address:
        monkeypatch.setenv("RAY_ADDRESS", address)
        assert main([*SWEEP, "--backend", "ray", "--out", str(tmp_path / "ray")]) == 0
    for name in ("summary.json", "curves.npz"):
        assert (tmp_path / "ray" / name).read_bytes() == (tmp_path / "local" / name).read_bytes()


def test_scheduler_with_another_backend_exits_2_with_one_line(tmp_path, capsys):
    assert main([*SWEEP, "--backend", "ray", "--scheduler", "tcp://127.0.0.1:1", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--scheduler" in err[0]
