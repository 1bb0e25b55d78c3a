"""End to end: data set -> trained bundle -> raccon evaluate, and RACCON in the closed loop."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from raccon.attacks.spec import AttackSpec
from raccon.cli import main
from raccon.data.dataset import build_dataset
from raccon.onboard.strategy import RacconStrategy
from raccon.training.train import train_bundle
from raccon.world import layout as lay
from raccon.world.environments import ENVIRONMENTS, parse_env_list
from raccon.world.simulation import Scenario, simulate
from raccon.world.strategies import make_strategy


@pytest.fixture(scope="module")
def model(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("e2e")
    build_dataset(root / "ds", parse_env_list("highway-day-clear,city-day-clear,"
                                              "suburban-day-clear"), minutes=3.0)
    return train_bundle(root / "ds", root / "model", epochs=6, batch_size=256)


def test_evaluate_writes_results_tables_and_report(model: Path, tmp_path: Path) -> None:
    out = tmp_path / "ev"
    rc = main(["evaluate", "--model", str(model), "--attacks", "builtin:paper-collision",
               "--env", "highway-day-clear", "--minutes", "1", "--out", str(out)])
    assert rc == 0
    res = json.loads((out / "results.json").read_text())
    runs = res["runs"]
    strategies = {r["strategy"] for r in runs}
    assert strategies == {"naive_cacc", "degrade_acc", "raccon", "raccon[paper]"}
    assert len(runs) == 4 * 7  # (6 attacks + benign) x 4 strategies
    for r in runs:
        if r["strategy"] == "naive_cacc":
            assert "detection" not in r
        else:
            assert set(r["detection"]) >= {"precision", "recall", "f1", "false_positive_pct",
                                           "latency_s"}
        assert isinstance(r["impactful"], bool)
    benign = [r for r in runs if r["attack"] == "benign" and r["strategy"] == "raccon"]
    assert benign[0]["detection"]["recall"] is None  # nothing tampered
    assert (out / "tables" / "table-V.md").is_file()
    assert (out / "tables" / "detection.csv").is_file()
    report = (out / "report.md").read_text()
    assert "Table V" in report and "## Goals" in report
    assert (out / "figures" / "paper-collision.png").is_file()
    assert set(res["goals"]) == {"degrade_acc", "raccon", "raccon[paper]"}


def _emergency_stop_lead(d_max: float):  # type: ignore[no-untyped-def]
    from raccon.world.leader import LeaderTrajectory

    dt = 0.01
    t = np.arange(6000) * dt
    a = np.where((t >= 30.0) & (t < 30.0 + 25.0 / d_max), -d_max, 0.0)
    v = np.maximum(0.0, 25.0 + np.cumsum(a) * dt)
    a = np.r_[np.diff(v) / dt, 0.0]
    return LeaderTrajectory(dt, v, a, 100.0 + np.cumsum(v) * dt, "test:emergency-stop")


def test_raccon_survives_hidden_emergency_braking_that_crashes_naive_cacc(model: Path
                                                                          ) -> None:
    env = ENVIRONMENTS["highway-day-clear"]
    lead = _emergency_stop_lead(env.d_max_mps2)
    hide = AttackSpec(name="hide", operation="mutation", frequency="continuous",
                      bias={"kind": "floor", "b": 0.0}, start_s=20.0, mechanism="mitm")
    naive = simulate([Scenario(env, hide, 0, lead)], make_strategy("naive_cacc"),
                     duration_s=59.0)
    assert naive.metrics[0, lay.K_COLLIDED] == 1
    strat = RacconStrategy(model)
    res = simulate([Scenario(env, hide, 0, lead)], strat, duration_s=59.0)
    assert res.metrics[0, lay.K_COLLIDED] == 0
    assert strat.flag_[3000:3400].any()  # the hidden braking is detected


def test_simulate_with_raccon_strategy(model: Path, tmp_path: Path) -> None:
    out = tmp_path / "sim"
    assert main(["simulate", "--strategy", "raccon", "--model", str(model), "--minutes", "0.5",
                 "--no-traces", "--out", str(out)]) == 0
    run = json.loads((out / "results.json").read_text())["runs"][0]
    assert run["strategy"] == "raccon" and "mitigation_pct" in run
    assert main(["simulate", "--strategy", "raccon", "--out", str(out)]) == 2  # no --model
