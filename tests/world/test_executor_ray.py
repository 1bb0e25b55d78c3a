"""Campaigns on a real Ray cluster give the runs this process gives, bit for bit.

CI starts a cluster (``ray start --head`` on loopback) and names it in
``$RACCON_TEST_RAY_ADDRESS``; without it these tests start a local one of two CPUs.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from pathlib import Path

import pytest

from raccon.cli import main, resolve_campaign
from raccon.evaluation.campaign import run_campaign
from raccon.evaluation.runs_dataset import read_runs
from raccon.world.environments import parse_env_list
from raccon.world.executor import RayShards, Shards, WorkerError, _reachable, executor

ray = pytest.importorskip("ray")

ADDRESS = os.environ.get("RACCON_TEST_RAY_ADDRESS") or None


@pytest.fixture(scope="module")
def cluster() -> Iterator[RayShards]:
    with RayShards(ADDRESS, workers=2) as pool:
        yield pool


def test_a_cluster_it_started_it_stops_and_one_it_joined_it_leaves_running() -> None:
    if ray.is_initialized():
        pytest.skip("this process already holds a Ray connection")
    with RayShards(workers=1) as pool:
        assert ray.is_initialized() and pool.workers == 1
    assert not ray.is_initialized()  # it started a local one for the run: stopped


def _slow_first(x: int) -> int:
    import time

    time.sleep(0.4 if x == 0 else 0.0)
    return 10 * x


def _dies(x: int) -> int:
    os._exit(3)


def _fails_on_three(x: int) -> int:
    if x == 3:
        raise ArithmeticError(f"task {x} refuses")
    return 10 * x


def _square_each(xs: list[int]) -> list[int]:
    return [x * x for x in xs]


def test_ray_tasks_come_back_in_order_and_a_tasks_own_error_is_raised(
        cluster: RayShards) -> None:
    assert not cluster.in_process and cluster.workers == 2
    assert cluster.map(_square_each, list(range(9))) == [x * x for x in range(9)]
    # the first task finishes last; the results still come back in the tasks' order
    assert [i for i, _ in cluster.completed(_slow_first, [0, 1, 2, 3])][-1] == 0
    assert cluster.each(_slow_first, [0, 1, 2, 3]) == [0, 10, 20, 30]
    done: list[float] = []
    assert cluster.each(_fails_on_three, [0, 1, 2], progress=done.append) == [0, 10, 20]
    assert done[-1] == 1.0
    with pytest.raises(ArithmeticError, match="task 3 refuses"):
        cluster.each(_fails_on_three, [1, 3, 5, 7])
    with pytest.raises(WorkerError, match="a Ray worker died before it finished"):
        cluster.each(_dies, [1])


def _jsonable(result: dict[str, object]) -> str:
    return json.dumps(result, sort_keys=True, default=str)


def test_a_campaign_on_ray_drives_the_runs_one_process_drives(
        cluster: RayShards, tmp_path: Path) -> None:
    campaign = resolve_campaign("builtin:demo")
    envs = parse_env_list("highway-day-clear,suburban-night-snowy")
    kw = dict(seeds=(0, 1), duration_s=60.0, batch_size=5)
    local = run_campaign(campaign, envs, "naive_cacc", out_dir=tmp_path / "local",
                         workers=Shards(1), **kw)
    remote = run_campaign(campaign, envs, "naive_cacc", out_dir=tmp_path / "ray",
                          workers=cluster, **kw)
    assert local["n_runs"] == remote["n_runs"] == 2 * 2 * 6
    assert len({r["thw"]["min_s"] for r in local["runs"]}) > 4  # the runs differ
    assert _jsonable(local) == _jsonable(remote)
    # the datasets too: same rows, same order, whichever batch finished first
    a, b = read_runs(tmp_path / "local" / "runs"), read_runs(tmp_path / "ray" / "runs")
    assert a.num_rows == 24 and a.sort_by("run").equals(b.sort_by("run"))


def test_simulate_with_executor_ray_writes_the_results_of_the_local_executor(
        cluster: RayShards, tmp_path: Path) -> None:
    args = ["simulate", "--attacks", "builtin:demo", "--env", "city-day-rainy",
            "--replicates", "2", "--minutes", "1", "--no-traces"]
    ray_args = ["--executor", "ray"] + (["--ray-address", ADDRESS] if ADDRESS else [])
    assert main([*args, *ray_args, "--out", str(tmp_path / "ray")]) == 0
    assert main([*args, "--workers", "2", "--out", str(tmp_path / "local")]) == 0
    assert ((tmp_path / "ray" / "results.json").read_bytes()
            == (tmp_path / "local" / "results.json").read_bytes())
    assert ray.is_initialized()  # the command left the cluster it did not start running


def test_an_address_where_no_cluster_answers_is_refused_at_once_naming_the_option() -> None:
    # ray.init itself would wait for minutes; the check answers in well under a second
    with pytest.raises(ValueError, match=r"--ray-address: got '127.0.0.1:1'; no Ray cluster"):
        _reachable("127.0.0.1:1", "--ray-address")
    with pytest.raises(ValueError, match=r"RAY_ADDRESS: got 'nonsense'; expected HOST:PORT"):
        _reachable("nonsense", "RAY_ADDRESS")
    _reachable("auto", "--ray-address")  # left to Ray
    with pytest.raises(ValueError, match=r"--ray-address: got '\[::1\]:1'; no Ray cluster"):
        _reachable("[::1]:1", "--ray-address")
    with pytest.raises(ValueError, match=r"got '::1:6379'; expected HOST:PORT .*\[HOST\]"):
        _reachable("::1:6379", "--ray-address")  # Ray would refuse it, naming nothing
    with pytest.raises(ValueError, match="--ray-address: got ''; expected HOST:PORT"):
        executor("ray", None, "")


def test_sumo_with_executor_ray_writes_the_results_of_the_local_executor(
        cluster: RayShards, tmp_path: Path) -> None:
    """A drive in SUMO runs in a Ray worker (libsumo in that process) as it does here."""
    if not os.environ.get("RACCON_REQUIRE_SUMO"):
        pytest.importorskip("libsumo")
    args = ["sumo", "--sumocfg", "builtin:highway-waves", "--attacks", "builtin:demo",
            "--only", "ramp-collision", "--minutes", "0.5", "--no-traces"]
    ray_args = ["--executor", "ray"] + (["--ray-address", ADDRESS] if ADDRESS else [])
    assert main([*args, *ray_args, "--out", str(tmp_path / "ray")]) == 0
    assert main([*args, "--workers", "1", "--out", str(tmp_path / "local")]) == 0
    local = (tmp_path / "local" / "results.json").read_bytes()
    assert (tmp_path / "ray" / "results.json").read_bytes() == local
    runs = json.loads(local)["runs"]
    assert [r["sumo"]["end"] for r in runs] == ["duration", "duration"]
