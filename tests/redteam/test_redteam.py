"""``raccon redteam``: the search space, the search beside random sampling, and its outputs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from raccon.attacks.spec import AttackSpec, load_campaign
from raccon.cli import main
from raccon.evaluation.campaign import run_campaign
from raccon.redteam.search import RedTeamConfig, run_redteam
from raccon.redteam.space import decode, dimension, to_point
from raccon.world.config import WorldConfig
from raccon.world.environments import ENVIRONMENTS, parse_env_list
from raccon.world.strategies import make_strategy
from tests.leads import emergency_stop_lead

pytest.importorskip("nevergrad")


def test_every_point_of_the_space_is_a_valid_attack_that_survives_json() -> None:
    rng = np.random.default_rng(3)
    d = dimension()
    # uniform draws, and the corners and centre of the box (the edges are where full-scale
    # biases and extreme times live)
    vectors = [rng.uniform(size=d) for _ in range(3000)]
    vectors += [np.zeros(d), np.ones(d), np.full(d, 0.5)]
    vectors += [rng.integers(0, 2, size=d).astype(float) for _ in range(300)]
    families = set()
    for i, u in enumerate(vectors):
        x = to_point(u)
        for threshold in (None, 0.4):
            spec = decode(x, f"a{i}", 300.0, threshold)
            families.add(x["family"])
            assert 2.0 <= spec.start_s <= 295.0
            # search.parquet and worst.yaml keep the attack as JSON: it must come back the same
            for dump in (spec.model_dump(mode="json"),
                         spec.model_dump(mode="json", exclude_none=True)):
                assert AttackSpec.model_validate(json.loads(json.dumps(dump))) == spec
    assert len(families) == 8  # every mechanism family is reachable
    with pytest.raises(ValueError, match="coordinates"):
        to_point(np.zeros(d - 1))
    with pytest.raises(ValueError, match="family"):
        decode({**to_point(np.zeros(d)), "family": "telepathy"}, "a", 300.0)


def test_random_search_samples_the_whole_box_uniformly() -> None:
    """The baseline must be sampling, not a normal around the centre that hardly reaches the
    edges (where a full-scale hidden braking lives)."""
    from raccon.redteam.search import RANDOM_OPTIMIZER, _optimizer

    opt = _optimizer(RANDOM_OPTIMIZER, 1, 2000, 50)
    x = np.array([opt.ask().value for _ in range(2000)])
    assert 0.0 <= x.min() and x.max() <= 1.0
    for edge in (x < 0.05, x > 0.95):
        assert 0.04 < edge.mean() < 0.06  # 5 % for uniform draws


def test_a_stealthy_attacker_reads_the_thresholds_and_searches_in_their_units() -> None:
    x = to_point(np.full(dimension(), 0.5))
    x |= {"family": "falsification", "field": "acceleration", "bias": "constant", "b": 0.5}
    absolute = decode({**x, "unit": "absolute"}, "a", 300.0, threshold=0.4)
    relative = decode({**x, "unit": "threshold"}, "a", 300.0, threshold=0.4)
    blind = decode({**x, "unit": "threshold"}, "a", 300.0, threshold=None)
    assert absolute.bias.b == pytest.approx(4.0)  # half of 8 m/s^2
    assert relative.bias.b == pytest.approx(0.4)  # half of two thresholds
    assert blind.bias.b == pytest.approx(4.0)  # no threshold known: absolute


def test_the_search_finds_the_collision_a_hidden_emergency_stop_causes() -> None:
    """The issue's sanity check: at a 0.6 s lag, hiding the leader's emergency stop makes naive
    CACC collide; a search of 40 drives (two generations of 20) finds such an attack, and the
    benign drive does not collide. (Random draws find one here too: this checks the search's
    plumbing, not its advantage over sampling, which the reports measure.)"""
    cfg = RedTeamConfig(defences=("naive_cacc",), envs=(ENVIRONMENTS["highway-day-clear"],),
                        budget=40, population=20, duration_s=59.0,
                        world=WorldConfig().with_lag(0.6), lead=emergency_stop_lead(), seed=0)
    res = run_redteam(cfg, lambda name: make_strategy(name))
    assert not res["benign"]["naive_cacc"]["highway-day-clear"].collided
    search = [r for r in res["rows"] if r["method"] == "search"]
    assert len(search) == 40 and any(r["collided"] for r in search)
    assert max(r["score"] for r in search) > 10.0


def test_the_search_beats_random_sampling_of_the_same_budget() -> None:
    """Against naive CACC on the highway (one-minute drives, 1,000 of each method) the
    search's worst attack cuts the headway far more than random sampling's best: seeds 0 to 5
    gave 3.10-3.36 against 1.63-2.69 (benign 1.42); seed 0 here."""
    cfg = RedTeamConfig(defences=("naive_cacc",), envs=(ENVIRONMENTS["highway-day-clear"],),
                        budget=1000, population=50, duration_s=60.0, seed=0)
    rows = run_redteam(cfg, lambda name: make_strategy(name))["rows"]
    best = {m: max(r["score"] for r in rows if r["method"] == m) for m in ("search", "random")}
    assert best["search"] > best["random"] + 0.5
    # the search got there by searching: its first generation (random draws) was not there
    first = max(r["score"] for r in rows if r["method"] == "search" and r["generation"] == 0)
    assert best["search"] > first + 0.5


def test_the_efficiency_search_is_told_a_slope_across_harmless_attacks() -> None:
    """Attacks that change no share of time are told apart by their mean headway (more is
    nearer an efficiency loss); the guide never reorders harms, and safety is told its score."""
    from raccon.redteam.search import Outcome

    steps = 30_000  # a five-minute drive

    def out(above_steps: int, thw_mean: float | None) -> Outcome:
        return Outcome(collided=False, collision_time_s=None, thw_min_s=0.5, below_pct=0.0,
                       above_pct=100.0 * above_steps / steps, slow_pct=0.0, flagged_pct=0.0,
                       attack_start_s=None, thw_mean_s=thw_mean, steps=steps)

    still, moved, far = out(0, 0.60), out(0, 0.70), out(0, 5.0)
    assert still.score("efficiency", False) == moved.score("efficiency", False)
    assert still.guide("efficiency", False) < moved.guide("efficiency", False)
    # one more step above 0.75 s outranks any headway: the guide only breaks ties
    for n in (0, 1, 700):
        assert out(n + 1, 0.55).guide("efficiency", False) > out(n, 5.0).guide(
            "efficiency", False)
    assert moved.guide("safety", True) == moved.score("safety", True)
    assert far.guide("efficiency", False) > far.score("efficiency", False)


def test_a_red_team_run_reproduces_from_its_seed() -> None:
    cfg = RedTeamConfig(defences=("naive_cacc",), envs=(ENVIRONMENTS["city-day-snowy"],),
                        budget=12, population=6, duration_s=30.0, seed=5)
    a = run_redteam(cfg, lambda name: make_strategy(name))["rows"]
    b = run_redteam(cfg, lambda name: make_strategy(name))["rows"]
    assert [r["attack"] for r in a] == [r["attack"] for r in b]
    assert [r["score"] for r in a] == [r["score"] for r in b]
    other = RedTeamConfig(**{**cfg.__dict__, "seed": 6})
    c = run_redteam(other, lambda name: make_strategy(name))["rows"]
    assert [r["attack"] for r in a] != [r["attack"] for r in c]


@pytest.fixture(scope="module")
def two_env_bundle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A bundle with thresholds for the two environments below (1 minute each, 2 epochs)."""
    from raccon.data.dataset import build_dataset
    from raccon.training.train import train_bundle

    root = tmp_path_factory.mktemp("rt-model")
    build_dataset(root / "ds", parse_env_list(ENVS), minutes=1.0, block_s=10.0)
    return train_bundle(root / "ds", root / "m", epochs=2, batch_size=256)


ENVS = "highway-day-clear,city-day-snowy"


def test_redteam_command_writes_every_output_and_the_worst_attacks_replay_exactly(
        two_env_bundle: Path, tmp_path: Path) -> None:
    out = tmp_path / "rt"
    rc = main(["redteam", "--defence", "naive_cacc,raccon", "--model", str(two_env_bundle),
               "--env", ENVS, "--budget", "8", "--population",
               "4", "--minutes", "0.5", "--lag-s", "0.6", "--stealth", "--out", str(out)])
    assert rc == 0
    for name in ("search.parquet", "worst.yaml", "report.md", "report.html",
                 "convergence.png", "worst-naive_cacc.png", "worst-raccon.png",
                 "summary.json"):
        assert (out / name).is_file(), name
    import pyarrow.parquet as pq

    table = pq.read_table(out / "search.parquet").to_pylist()
    assert len(table) == 2 * 2 * 2 * 8  # defences x envs x methods x budget
    assert {r["method"] for r in table} == {"search", "random"}
    assert all(r["stealth"] and r["lag_s"] == 0.6 for r in table)
    summary = json.loads((out / "summary.json").read_text())
    for d in ("naive_cacc", "raccon"):
        for env in ("highway-day-clear", "city-day-snowy"):
            assert summary["defences"][d]["envs"][env]["replayed_exactly"] is True
            assert isinstance(summary["defences"][d]["envs"][env]["harm_possible"], bool)
    md = (out / "report.md").read_text()
    assert "## naive_cacc" in md and "## raccon" in md
    # worst.yaml is a campaign: raccon simulate's path drives it to the same outcome
    campaign = load_campaign(out / "worst.yaml")
    assert len(campaign.attacks) == 4
    raw = yaml.safe_load((out / "worst.yaml").read_text())
    assert all("worst safety stealth attack" in a["description"] for a in raw["attacks"])
    worst = {r["name"]: r for r in table}
    res = run_campaign(campaign, parse_env_list("city-day-snowy"),
                       lambda: make_strategy("naive_cacc"), seeds=range(0, 1),
                       world=WorldConfig().with_lag(0.6), duration_s=30.0, out_dir=None,
                       traces=False)
    name = next(a.name for a in campaign.attacks
                if a.name.startswith("redteam naive_cacc city-day-snowy"))
    run = next(r for r in res["runs"] if r["attack"] == name)
    assert run["collision"] == worst[name]["collided"]
    assert run["thw"]["min_s"] == worst[name]["thw_min_s"]  # bit for bit
    # the report's replay command drives that one attack (and the benign run) alone
    cmd = next(line for line in md.splitlines() if line.startswith("raccon simulate"))
    import shlex

    args = shlex.split(cmd)[1:]
    args[args.index("--out") + 1] = str(tmp_path / "replay")
    assert main(args) == 0
    replayed = json.loads((tmp_path / "replay" / "results.json").read_text())["runs"]
    only = args[args.index("--only") + 1]
    assert [r["attack"] for r in replayed] == ["benign", only]
    assert replayed[1]["thw"]["min_s"] == worst[only]["thw_min_s"]


def test_simulate_only_refuses_a_name_the_campaign_lacks(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["simulate", "--attacks", "builtin:demo", "--only", "no such attack",
               "--minutes", "0.1", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc != 0 and "no such attack" in err and "Traceback" not in err
    rc = main(["simulate", "--only", "x", "--minutes", "0.1", "--out", str(tmp_path / "o")])
    assert rc != 0 and "give --attacks" in capsys.readouterr().err


@pytest.mark.parametrize("args, message", [
    (["--optimizer", "Telepathy"], "optimizer: got 'Telepathy'"),
    (["--optimizer", "DiscreteDoerrOnePlusOne"], "cannot run this search"),
    (["--objective", "comfort"], "comfort"),
    (["--budget", "0"], "--budget"),
    (["--defence", "nobody"], "nobody"),
    (["--out", "/proc/raccon-cannot-write-here"], "cannot write there"),
])
def test_redteam_refuses_bad_options_with_a_clear_message(
        args: list[str], message: str, tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["redteam", "--defence", "naive_cacc", "--out", str(tmp_path / "o"), *args])
    assert rc != 0
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert not (tmp_path / "o" / "search.parquet").exists()


def test_redteam_refuses_an_unknown_predictor_before_any_drive(
        two_env_bundle: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["redteam", "--defence", "raccon[bogus]", "--model", str(two_env_bundle),
               "--env", ENVS, "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc != 0 and "bogus" in err and "Traceback" not in err
    assert "redteam" not in err  # no progress bar: refused before the search started


def test_the_worst_attacks_found_are_a_builtin_suite_evaluate_runs() -> None:
    from raccon.attacks.mechanisms import compile_attack
    from raccon.attacks.spec import builtin_campaign
    from raccon.evaluation.evaluate import SUITES, resolve_suites

    camp = builtin_campaign("redteam")
    assert "redteam" in SUITES and "redteam" in dict(resolve_suites(None))
    defences = {a.description.split(" vs ")[1].split(":")[0] for a in camp.attacks
                if a.description}
    assert defences == {"naive_cacc", "degrade_acc", "raccon", "raccon_paper"}
    for a in camp.attacks:
        compile_attack(a)
        assert a.name.startswith("redteam ")  # the name the search drove it under


def _run_dir(root: Path, tag: str, envs: dict[str, dict[str, object]]) -> Path:
    """A red-team output directory as write_outputs leaves it, for the suite tool."""
    d = root / tag
    d.mkdir()
    attacks, summary_envs = [], {}
    for env, v in envs.items():
        name = f"redteam raccon {env} search 00001"
        attacks.append({"name": name, "operation": "mutation", "frequency": "continuous",
                        "mechanism": {"kind": "falsification"}, "start_s": 5.0,
                        "bias": {"kind": "constant", "b": float(len(env))},
                        "description": "worst"})
        best = {"name": name, "score": v["score"]}
        summary_envs[env] = {"search": best, "random": {**best, "score": 0.0},
                             "harm_possible": v["harm_possible"],
                             "benign": {"thw_min_s": v["benign_thw"],
                                        "collided": v["benign_thw"] == 0.0}}
    (d / "summary.json").write_text(json.dumps({
        "objective": "safety", "stealth": False, "lag_s": 0.3, "budget": 4, "seed": 0,
        "duration_s": 60.0, "optimizer": "TwoPointsDE",
        "defences": {"raccon": {"envs": summary_envs}}}))
    (d / "worst.yaml").write_text(yaml.safe_dump({"attacks": attacks}))
    return d


def test_the_suite_tool_keeps_only_attacks_that_did_harm_past_a_benign_drive_that_held(
        tmp_path: Path) -> None:
    import importlib.util

    tool_path = Path(__file__).resolve().parents[2] / "tools" / "make_redteam_suite.py"
    spec = importlib.util.spec_from_file_location("make_redteam_suite", tool_path)
    assert spec is not None and spec.loader is not None
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    run = _run_dir(tmp_path, "a", {
        "city-day-rainy": {"score": 3.0, "harm_possible": True, "benign_thw": 0.6},
        "highway-day-clear": {"score": 9.0, "harm_possible": False, "benign_thw": 0.6},
        "suburban-day-windy": {"score": 12.0, "harm_possible": True, "benign_thw": 0.0},
    })
    campaign, _ = tool.suite([run])
    assert [a["name"] for a in campaign["attacks"]] == [
        "redteam raccon city-day-rainy search 00001"]
    nothing = _run_dir(tmp_path, "b", {
        "highway-day-clear": {"score": 9.0, "harm_possible": "False", "benign_thw": 0.6}})
    assert tool.suite([run, nothing])[0]["attacks"] == campaign["attacks"]
    # --add: the present attacks stay first, a new run's come after, none twice
    other = _run_dir(tmp_path, "c", {
        "city-night-clear": {"score": 4.0, "harm_possible": True, "benign_thw": 0.6}})
    added, sources = tool.suite([run, other], keep=(campaign, ["earlier run"]))
    assert [a["name"] for a in added["attacks"]] == [
        "redteam raccon city-day-rainy search 00001",
        "redteam raccon city-night-clear search 00001"]
    assert sources[0] == "earlier run" and len(sources) == 3


def test_a_red_team_run_is_the_same_bit_for_bit_on_any_number_of_workers(
        two_env_bundle: Path) -> None:
    """Each generation's batch split over two processes (round-robin shards, spawned workers
    that build their own defence and load the bundle) gives the rows one process gives: the
    world keys every scenario's random draws by its own seed, environment and attack name."""
    from raccon.redteam.search import Defences

    cfg = RedTeamConfig(defences=("raccon", "naive_cacc"), envs=tuple(parse_env_list(ENVS)),
                        budget=9, population=5, duration_s=40.0, seed=2,
                        world=WorldConfig().with_lag(0.6), model=two_env_bundle)
    one = run_redteam(cfg, Defences(two_env_bundle), workers=1)
    two = run_redteam(cfg, Defences(two_env_bundle), workers=2)
    assert len(one["rows"]) == 2 * 2 * 2 * 9
    assert one["rows"] == two["rows"]
    assert one["benign"] == two["benign"]
    # the rows are not all alike: the comparison above could have failed
    assert len({r["score"] for r in one["rows"]}) > 5


def test_a_detection_just_after_the_window_still_counts_against_a_stealthy_attack() -> None:
    from raccon.redteam.search import dilate

    window = np.zeros(20, dtype=bool)
    window[3:6] = True
    window[15] = True
    held = dilate(window, 2)
    assert np.flatnonzero(held).tolist() == [3, 4, 5, 6, 7, 15, 16, 17]
    assert not dilate(np.zeros(5, dtype=bool), 3).any()
    assert dilate(window, 0).tolist() == window.tolist()


def test_the_stealth_share_counts_late_alarms_without_diluting_a_caught_short_attack() -> None:
    from raccon.redteam.search import flagged_share

    window = np.zeros(400, dtype=bool)
    window[100:200] = True  # a 1 s attack at 100 steps/s
    flags = np.zeros(400, dtype=bool)
    flags[120:200] = True  # caught after 0.2 s, cleared when it ended
    assert flagged_share(flags, window, 200) == 80.0
    late = np.zeros(400, dtype=bool)
    late[210:260] = True  # raised 0.1 s after the window closed
    assert flagged_share(late, window, 200) == 50.0 and flagged_share(late, window, 0) == 0.0
    assert flagged_share(np.ones(400, dtype=bool), window, 200) == 100.0
    assert flagged_share(flags, np.zeros(400, dtype=bool), 200) == 0.0
