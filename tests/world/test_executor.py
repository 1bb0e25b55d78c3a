"""Campaigns spread over worker processes give the runs one process gives, bit for bit."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from raccon.cli import main
from raccon.evaluation.campaign import run_campaign
from raccon.world.environments import parse_env_list
from raccon.world.executor import Shards, default_workers


def _square_each(xs: list[int]) -> list[int]:
    return [x * x for x in xs]


def _tagged(x: int, tag: str) -> str:
    return f"{tag}{x}"


def test_shards_put_results_back_in_order_in_this_process_and_in_a_pool() -> None:
    items = list(range(11))
    with Shards(1) as one, Shards(3) as three:
        assert one.map(_square_each, items) == three.map(_square_each, items) == [
            x * x for x in items]
        for pool in (one, three):
            seen: list[float] = []
            assert pool.each(_tagged, [4, 5, 6], "t", progress=seen.append,
                             weights=[1, 1, 2]) == ["t4", "t5", "t6"]
            assert len(seen) == 3 and seen == sorted(seen) and seen[-1] == 1.0
            assert set(seen) <= {0.25, 0.5, 0.75, 1.0}  # shares of the weights done
    with pytest.raises(ValueError, match="workers: got 0"):
        Shards(0)


def _threads(_: int) -> tuple[str | None, ...]:
    import os

    return tuple(os.environ.get(v) for v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS",
                                             "MKL_NUM_THREADS"))


def test_workers_run_the_numerical_libraries_on_one_thread_unless_told_otherwise(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Two workers already fill two cores: their BLAS and OpenMP pools get one thread each
    (a variable the user set is theirs), and this process's environment is as it was once
    the pool closes."""
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("MKL_NUM_THREADS", "3")
    with Shards(2) as pool:
        seen = pool.each(_threads, [0, 1])
    assert seen == [("1", "1", "3"), ("1", "1", "3")]
    import os

    assert "OPENBLAS_NUM_THREADS" not in os.environ and "OMP_NUM_THREADS" not in os.environ
    assert os.environ["MKL_NUM_THREADS"] == "3"
    # two pools closed out of order: the second's workers keep one thread until it closes
    first, second = Shards(2), Shards(3)
    first.each(_threads, [0, 1])
    second.each(_threads, [0, 1])  # two of its three workers start
    first.close()
    assert os.environ.get("OPENBLAS_NUM_THREADS") == "1"
    assert {t[0] for t in second.each(_threads, list(range(6)))} == {"1"}  # and the third
    second.close()
    assert "OPENBLAS_NUM_THREADS" not in os.environ


def test_the_default_number_of_workers_comes_from_the_environment(
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("RACCON_WORKERS", "3")
    assert default_workers() == 3
    monkeypatch.setenv("RACCON_WORKERS", "many")
    with pytest.raises(ValueError, match="RACCON_WORKERS: got 'many'"):
        default_workers()


def _runs(out: Path) -> list[dict[str, object]]:
    return json.loads((out / "results.json").read_text())["runs"]


def test_simulate_on_two_workers_writes_the_runs_one_worker_writes(tmp_path: Path) -> None:
    args = ["simulate", "--attacks", "builtin:demo", "--env",
            "highway-day-clear,city-night-clear", "--replicates", "2", "--minutes", "1.5",
            "--lag-s", "0.6"]
    assert main([*args, "--workers", "1", "--out", str(tmp_path / "one")]) == 0
    assert main([*args, "--workers", "2", "--out", str(tmp_path / "two")]) == 0
    one, two = _runs(tmp_path / "one"), _runs(tmp_path / "two")
    assert len(one) == 2 * 2 * 6 and one == two
    assert len({r["thw"]["min_s"] for r in one}) > 4  # the runs differ: equality means much
    import pyarrow.parquet as pq

    for r in json.loads((tmp_path / "two" / "results.json").read_text())["runs"]:
        a = pq.read_table(tmp_path / "one" / r["trace"])
        b = pq.read_table(tmp_path / "two" / r["trace"])
        assert a.column_names == b.column_names and a.num_rows == b.num_rows > 100
        for name in a.column_names:  # the traces too, to the last bit (NaN where undefined)
            np.testing.assert_array_equal(a[name].to_numpy(), b[name].to_numpy())


def test_a_factory_that_cannot_reach_a_worker_is_refused_with_a_clear_message() -> None:
    from raccon.world.strategies import make_strategy

    envs = parse_env_list("highway-day-clear")
    with pytest.raises(ValueError, match="cannot be sent to a worker process"):
        run_campaign(None, envs, lambda: make_strategy("naive_cacc"), seeds=(0, 1),
                     duration_s=5.0, workers=2)
    # one batch runs in this process: nothing to send, nothing refused
    one = run_campaign(None, envs, lambda: make_strategy("naive_cacc"), duration_s=5.0,
                       workers=2)
    assert len(one["runs"]) == 1


def _fail_or_sleep(x: float) -> float:
    import time

    if x < 0:
        raise RuntimeError("task failed")
    time.sleep(x)
    return x


def test_a_task_that_cannot_be_sent_is_refused_even_when_it_is_not_the_first() -> None:
    import threading

    tasks: list[object] = [1, 2, threading.Lock()]  # the third cannot be pickled
    with Shards(2) as pool, pytest.raises(ValueError, match=r"task 2 of 3 .* cannot be sent"):
        pool.each(_tagged, tasks, "t")


def test_an_error_in_one_task_shows_without_waiting_for_the_others(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """One task fails at once while another would run for a minute: the error reaches the
    caller, and the pool is stopped, long before that minute is up."""
    import time

    from raccon.world import executor

    monkeypatch.setattr(executor, "warm_world_kernels", lambda: None)  # not timed here
    t0 = time.monotonic()
    with pytest.raises(RuntimeError, match="task failed"), Shards(2) as pool:
        pool.each(_fail_or_sleep, [60.0, -1.0])
    assert time.monotonic() - t0 < 30.0


def test_a_bad_worker_count_is_a_usage_error(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["simulate", "--workers", "0", "--out", str(tmp_path / "o")])
    assert rc == 2 and "--workers" in capsys.readouterr().err


@pytest.mark.parametrize(("args", "message"), [
    (["--executor", "spark"], "--executor: got 'spark'; expected local or ray"),
    (["--ray-address", "127.0.0.1:6379"], "--ray-address: only with --executor ray"),
])
def test_a_bad_executor_is_a_usage_error_naming_the_option(
        args: list[str], message: str, tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["simulate", *args, "--minutes", "0.1", "--out", str(tmp_path / "o")])
    assert rc == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "o" / "results.json").exists()


def _note_pid(path: str) -> None:
    import os

    Path(path).write_text(str(os.getpid()))


def _warm_note() -> None:
    import os

    _note_pid(os.environ["RACCON_TEST_WARM_NOTE"])


def test_a_registered_warm_up_runs_once_in_a_process_of_its_own(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import os

    from raccon.world import executor

    note = tmp_path / "pid"
    monkeypatch.setenv("RACCON_TEST_WARM_NOTE", str(note))
    monkeypatch.setattr(executor, "_warm_ups", [])
    monkeypatch.setattr(executor, "_warmed_ups", set())
    executor.register_warm_up("tests.world.test_executor:_warm_note")
    executor.register_warm_up("tests.world.test_executor:_warm_note")  # once is enough
    assert executor._warm_ups == ["tests.world.test_executor:_warm_note"]
    executor.warm_world_kernels()
    assert note.exists() and int(note.read_text()) != os.getpid()
    note.unlink()
    executor.warm_world_kernels()  # done: not again
    assert not note.exists()
    with pytest.raises(ValueError, match="warm-up: got 'no_function'"):
        executor.register_warm_up("no_function")
    # one that fails (here: no such module) leaves its kernels to the workers, no error
    executor.register_warm_up("raccon_no_such_module:warm")
    executor.warm_world_kernels()
    assert "raccon_no_such_module:warm" in executor._warmed_ups
