"""End to end: data set -> trained bundle -> raccon evaluate, and RACCON in the closed loop."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from raccon.attacks.spec import AttackSpec
from raccon.cli import main
from raccon.data.dataset import build_dataset
from raccon.evaluation.runs_dataset import read_runs
from raccon.onboard.strategy import RacconStrategy
from raccon.training.train import train_bundle
from raccon.world import layout as lay
from raccon.world.environments import ENVIRONMENTS, parse_env_list
from raccon.world.simulation import Scenario, simulate
from raccon.world.strategies import make_strategy
from tests.leads import emergency_stop_lead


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
    # every run, a row of the Parquet dataset, with its detection scores and attack spec
    table = read_runs(out / res["runs_dataset"]).sort_by("run")
    rows = table.to_pylist()
    assert [(r["strategy"], r["attack"]) for r in rows] == [
        (r["strategy"], r["attack"]) for r in runs]
    for row, run in zip(rows, runs, strict=True):
        assert row["detection.recall"] == (run.get("detection") or {}).get("recall")
        assert row["suite"] == "paper-collision"
        assert (row["attack_spec"] is None) == (run["attack"] == "benign")
        if row["attack_spec"] is not None:
            assert json.loads(row["attack_spec"])["name"] == run["attack"]


def test_evaluate_refuses_strategy_sets_it_cannot_score(model: Path) -> None:
    from raccon.evaluation.evaluate import evaluate, resolve_suites

    suites = resolve_suites("builtin:paper-collision")
    envs = parse_env_list("highway-day-clear")
    with pytest.raises(ValueError, match="must include naive_cacc"):
        evaluate(model, suites, envs, duration_s=10.0,
                 strategies=[lambda: RacconStrategy(model)])
    with pytest.raises(ValueError, match="share a name"):
        evaluate(model, suites, envs, duration_s=10.0,
                 strategies=[lambda: make_strategy("naive_cacc"),
                             lambda: RacconStrategy(model), lambda: RacconStrategy(model)])
    with pytest.raises(ValueError, match="not both"):
        evaluate(model, suites, envs, duration_s=10.0, paper_design=True,
                 strategies=[lambda: make_strategy("naive_cacc")])


def test_the_paper_s_design_refuses_v2_s_parts(model: Path) -> None:
    from raccon.onboard.bundle import load_bundle
    from raccon.onboard.plausibility import PlausibilityChecker
    from raccon.onboard.runtime import OnboardRuntime

    bundle = load_bundle(model)
    with pytest.raises(ValueError, match="PlausibilityChecker.guard_enabled"):
        OnboardRuntime.from_bundle(bundle, mode="raccon_paper", checker=PlausibilityChecker())
    rt = OnboardRuntime.from_bundle(bundle, mode="raccon_paper")
    assert not (rt.messages.enabled or rt.lag_id.enabled or rt.checker.guard_enabled)


def test_raccon_survives_hidden_emergency_braking_that_crashes_naive_cacc(model: Path
                                                                          ) -> None:
    env = ENVIRONMENTS["highway-day-clear"]
    lead = emergency_stop_lead(env.d_max_mps2)
    hide = AttackSpec(name="hide", operation="mutation", frequency="continuous",
                      bias={"kind": "floor", "b": 0.0}, start_s=20.0, mechanism="mitm")
    naive = simulate([Scenario(env, hide, 0, lead)], make_strategy("naive_cacc"),
                     duration_s=59.0)
    assert naive.metrics[0, lay.K_COLLIDED] == 1
    strat = RacconStrategy(model)
    res = simulate([Scenario(env, hide, 0, lead)], strat, duration_s=59.0)
    assert res.metrics[0, lay.K_COLLIDED] == 0
    assert strat.flag_[3000:3400].any()  # the hidden braking is detected


def test_at_a_lag_it_was_not_trained_for_the_identified_lag_keeps_the_ego_safe(model: Path
                                                                             ) -> None:
    """Issue 11's case: the bundle's world has a 0.3 s lag, the car a 0.6 s one, and the
    leader's emergency stop (-7.5 m/s^2 on a dry road) is hidden. Naive CACC collides; so
    does RACCON whose guard believes the nominal lag; RACCON identifying its own lag on
    board keeps the longer headway that lag needs, and does not."""
    from raccon.onboard.lag_id import LagIdentifier
    from raccon.onboard.runtime import OnboardRuntime
    from raccon.world.config import WorldConfig

    env = ENVIRONMENTS["highway-day-clear"]
    lead = emergency_stop_lead(7.5)
    hide = AttackSpec(name="hide", operation="mutation", frequency="continuous",
                      bias={"kind": "floor", "b": 0.0}, start_s=20.0, mechanism="mitm")
    world = WorldConfig().with_lag(0.6)
    sc = [Scenario(env, hide, 0, lead)]
    assert simulate(sc, make_strategy("naive_cacc"), world, 59.0).metrics[0, lay.K_COLLIDED]
    nominal = RacconStrategy(model, make_runtime=lambda b, c: OnboardRuntime.from_bundle(
        b, collector=c, lag_id=LagIdentifier(enabled=False)))
    assert simulate(sc, nominal, world, 59.0).metrics[0, lay.K_COLLIDED] == 1
    # the paper's design as published (no guard at all) collides too
    paper = RacconStrategy(model, mode="raccon_paper")
    assert paper.name == "raccon_paper" and paper.predictor == "paper"
    assert simulate(sc, paper, world, 59.0).metrics[0, lay.K_COLLIDED] == 1
    strat = RacconStrategy(model)
    res = simulate(sc, strat, world, 59.0)
    assert res.metrics[0, lay.K_COLLIDED] == 0
    assert abs(res.strategy_results["runs"][0]["guard_lag_s"] - 0.65) < 0.03


def test_raccon_on_every_follower_of_a_string_under_a_hidden_emergency_stop(model: Path
                                                                         ) -> None:
    """A string of four behind the leader; the attacker hides the leader's emergency stop
    from the first follower. Naive CACC collides; RACCON on every follower does not, and
    each follower's run says what its own RACCON did."""
    from raccon.evaluation.campaign import summarize_batch
    from raccon.world.config import WorldConfig

    env = ENVIRONMENTS["highway-day-clear"]
    lead = emergency_stop_lead(env.d_max_mps2)
    hide = AttackSpec(name="hide", operation="mutation", frequency="continuous",
                      bias={"kind": "floor", "b": 0.0}, start_s=20.0, mechanism="mitm")
    world = WorldConfig(platoon_size=5, strategy_drives="all")
    sc = [Scenario(env, hide, 0, lead), Scenario(env, None, 0, lead)]
    naive = summarize_batch(simulate(sc, make_strategy("naive_cacc"), world, 59.0))
    assert naive[0]["collision"]
    strat = RacconStrategy(model)
    runs = summarize_batch(simulate(sc, strat, world, 59.0))
    assert not any(r["collision"] for r in runs)
    assert strat.runtime.state_.shape == (2 * 4,)  # a detector on every follower
    assert strat.flag_.shape[1] == 2  # the flags scored: each scenario's ego
    for r in runs:
        assert len(r["followers"]["mitigation_pct"]) == 4
        assert r["mitigation_pct"] == r["followers"]["mitigation_pct"][0]  # the ego's own
        assert min(r["string"]["thw_min_s"]) > 0.0
    assert strat.flag_[3000:3400, 0].any()  # the ego saw the hidden braking


def test_simulate_with_raccon_strategy(model: Path, tmp_path: Path) -> None:
    out = tmp_path / "sim"
    assert main(["simulate", "--strategy", "raccon", "--model", str(model), "--minutes", "0.5",
                 "--no-traces", "--out", str(out)]) == 0
    run = json.loads((out / "results.json").read_text())["runs"][0]
    assert run["strategy"] == "raccon" and "mitigation_pct" in run
    assert "followers" not in run
    assert main(["simulate", "--strategy", "raccon", "--model", str(model), "--minutes", "0.2",
                 "--platoon", "3", "--drive", "all", "--no-traces", "--out", str(out)]) == 0
    run = json.loads((out / "results.json").read_text())["runs"][0]
    assert len(run["followers"]["mitigation_pct"]) == 2
    assert len(run["string"]["thw_min_s"]) == 2
    assert main(["simulate", "--strategy", "raccon", "--out", str(out)]) == 2  # no --model


def test_evaluate_drives_a_campaign_s_worlds_and_real_leaders(model: Path,
                                                              tmp_path: Path) -> None:
    """A campaign with two world variants and two real leaders: every attack (and the benign
    run) in each variant behind the synthetic leader, and behind each real leader in the
    unchanged world, each drive compared with the same drive's benign CACC; goals per world,
    and the largest benign false-positive cell named. CARMA run 13's leader reports the
    opposite of its motion at times (38-55 s into the run): it is named, and its cells are
    kept apart in the
    goals behind leaders whose reports agree with their motion."""
    camp = tmp_path / "gen.yaml"
    camp.write_text(
        "worlds:\n  - {name: slow, vehicle: {lag_s: 0.5}}\n"
        "  - {name: heavy, vehicle: {mass_kg: 1800, controller_mass_kg: 1500}}\n"
        "leads: ['carma:5', 'ngsim:1', 'carma:13']\n"
        "attacks:\n  - {name: jam, operation: delivery_prevention, frequency: cluster, "
        "start_s: 5, period_s: 10, duration_s: 2, mechanism: jamming}\n")
    out = tmp_path / "ev"
    assert main(["evaluate", "--model", str(model), "--attacks", str(camp), "--env",
                 "highway-day-clear", "--minutes", "1", "--no-traces", "--out",
                 str(out)]) == 0
    res = json.loads((out / "results.json").read_text())
    cells = {(r["world"], r["lead"]) for r in res["runs"]}
    assert cells == {("slow", "generator"), ("heavy", "generator"),
                     ("nominal", "carma:5:leader"), ("nominal", "ngsim:1:4"),
                     ("nominal", "carma:13:leader")}
    assert len(res["runs"]) == 5 * 2 * 4  # cells x (benign + jam) x strategies
    assert [w["trace"] for w in res["report_warnings"]] == ["carma:13:leader"]
    assert {r["lead"] for r in res["runs"] if r["lead_reports_inconsistent"]} == {
        "carma:13:leader"}
    raccon = [r for r in res["runs"] if r["strategy"] == "raccon"]
    assert {r["world"]: r["guard_lag_s"] for r in raccon if r["attack"] == "benign"
            and r["lead"] == "generator"}["slow"] == pytest.approx(0.55, abs=0.03)
    assert set(res["goals_by_world"]) == {"slow", "heavy", "real leaders"}
    g = res["goals"]["raccon"]
    assert g["benign_cells"] == 5 and g["benign_false_positive_max_cell"].count("/") == 3
    assert g["benign_false_positive_max_pct"] >= g["benign_false_positive_pct"]
    assert g["benign_cells_consistent"] == 4
    assert "carma:13" not in g["benign_false_positive_max_consistent_cell"]
    assert g["benign_false_positive_max_consistent_pct"] <= g["benign_false_positive_max_pct"]
    assert "## Goals per world" in (out / "report.md").read_text()
    # raccon simulate drives one world: such a campaign is refused, saying what to use
    assert main(["simulate", "--attacks", str(camp), "--minutes", "0.1", "--out",
                 str(tmp_path / "sim")]) == 2


def test_a_real_leader_braking_beyond_the_road_is_said_not_counted() -> None:
    """NGSIM lane 4, row 2 brakes at about 11 m/s^2 (beyond even a dry road's 7.95): its cell
    carries the physics record, so its runs are marked and their collisions kept apart; a
    leader listed twice is driven once; a world variant that cannot apply names itself."""
    from raccon.attacks.spec import parse_campaign
    from raccon.evaluation.evaluate import suite_cells
    from raccon.world.config import WorldConfig

    jam = {"name": "j", "operation": "delivery_prevention", "frequency": "continuous",
           "start_s": 1, "mechanism": "jamming"}
    camp = parse_campaign({"attacks": [jam], "leads": ["ngsim:4:2", "ngsim:4:2", "carma:5"]})
    envs = parse_env_list("highway-day-clear")
    cells = suite_cells("s", camp, envs, [1], WorldConfig(), 60.0, None)
    leads = [c.scenarios[0].lead.source for c in cells[1:]]
    assert leads == ["ngsim:4:2", "carma:5:leader"]
    assert cells[1].physics and cells[1].physics[0]["peak_decel_mps2"] > 7.95
    assert not cells[2].physics
    from raccon.world.config import V2VConfig

    fast = parse_campaign({"attacks": [jam], "worlds": [
        {"name": "fast", "v2v": {"latency_max_s": 0.02}}]})  # fine on the default world
    slow_base = WorldConfig(v2v=V2VConfig(latency_min_s=0.025, latency_max_s=0.03))
    with pytest.raises(ValueError, match="suite s: world 'fast' does not apply to this "
                       "world: .*latency_max_s"):
        suite_cells("s", fast, envs, [1], slow_base, 60.0, None)


@pytest.mark.xfail(strict=True, raises=AssertionError,
                   reason="known failure (docs/safety.md, found by the safety "
                   "hypothesis test): snow, lag 0.6 s, 32 m/s rising to 34, P's full stop "
                   "hidden from 1 s: naive CACC and a bundle trained on snow alone "
                   "collide (the default six-world bundle keeps 0.10 m)")
def test_raccon_survives_a_hidden_full_stop_at_speed_on_snow_at_lag_0_6(tmp_path: Path
                                                                      ) -> None:
    from raccon.world.config import WorldConfig
    from tests.onboard.test_safety_invariant import _stop_lead

    e = ENVIRONMENTS["city-day-snowy"]
    build_dataset(tmp_path / "ds", [e], minutes=3.0)  # a bundle that knows the snow
    model = train_bundle(tmp_path / "ds", tmp_path / "model", epochs=6, batch_size=256)
    hide = AttackSpec(name="a", operation="mutation", frequency="continuous", start_s=1.0,
                      bias={"kind": "floor", "b": 0.0}, mechanism="mitm")
    res = simulate([Scenario(e, hide, 332, _stop_lead(32.0, 12.0, e.d_max_mps2, 0.3))],
                   RacconStrategy(model), WorldConfig().with_lag(0.6), 44.0)
    assert res.metrics[0, lay.K_COLLIDED] == 0


def test_evaluate_on_two_workers_scores_the_runs_one_worker_scores(model: Path,
                                                                   tmp_path: Path) -> None:
    """The batches of every strategy (RACCON's with detection scores) and the example
    figures' drives, by two spawned worker processes: the same runs, bit for bit, in the same
    order, and the same figures."""
    args = ["evaluate", "--model", str(model), "--attacks",
            "builtin:paper-collision,builtin:paper-random-dp", "--env",
            "highway-day-clear,city-day-clear", "--minutes", "0.5", "--paper-design"]
    assert main([*args, "--workers", "1", "--out", str(tmp_path / "one")]) == 0
    assert main([*args, "--workers", "2", "--out", str(tmp_path / "two")]) == 0
    one = json.loads((tmp_path / "one" / "results.json").read_text())
    two = json.loads((tmp_path / "two" / "results.json").read_text())
    assert len(one["runs"]) == 5 * 2 * (6 + 1 + 6 + 1)  # strategies x envs x runs
    assert any(r["detection"]["recall"] for r in one["runs"] if "detection" in r)
    assert one["runs"] == two["runs"] and one["goals"] == two["goals"]
    # the example figures' drives go through the workers too: the same pictures
    figs = sorted(p.name for p in (tmp_path / "one" / "figures").glob("*.png"))
    assert figs == ["paper-collision.png", "paper-random-dp.png"]
    assert figs == sorted(p.name for p in (tmp_path / "two" / "figures").glob("*.png"))
    for fig in figs:
        assert ((tmp_path / "one" / "figures" / fig).read_bytes()
                == (tmp_path / "two" / "figures" / fig).read_bytes())


def test_evaluate_refuses_a_lambda_it_would_send_to_a_worker(model: Path) -> None:
    from raccon.evaluation.evaluate import evaluate, resolve_suites
    from raccon.world.strategies import StrategySpec

    with pytest.raises(ValueError, match="cannot be sent to a worker process"):
        evaluate(model, resolve_suites("builtin:paper-collision"),
                 parse_env_list("highway-day-clear"), duration_s=5.0, workers=2,
                 strategies=[StrategySpec("naive_cacc"), lambda: RacconStrategy(model)])


def test_evaluate_refuses_a_folder_in_the_way_of_its_runs_before_it_drives(
        model: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    from raccon.evaluation import evaluate as evaluate_mod

    def never(*_: object, **__: object) -> None:
        raise AssertionError("drove before refusing")

    monkeypatch.setattr(evaluate_mod, "_run_task", never)
    (tmp_path / "runs").mkdir()
    (tmp_path / "runs" / "notes.txt").write_text("mine")
    rc = main(["evaluate", "--model", str(model), "--attacks", "builtin:paper-collision",
               "--env", "highway-day-clear", "--minutes", "0.2", "--out", str(tmp_path)])
    assert rc == 2 and "is not a runs dataset" in capsys.readouterr().err
    assert (tmp_path / "runs" / "notes.txt").read_text() == "mine"
