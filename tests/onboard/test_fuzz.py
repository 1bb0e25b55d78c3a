"""The fuzzing harness (:mod:`raccon.onboard.fuzz`), small and seeded.

Every class of every section (open loop into ``OnboardRuntime.step`` in both modes; closed
loop with corrupted sensor rows, with hostile messages from the fuzzing attack mechanism, and
with crafted messages written into the ego's receive queue) runs on three scenarios (one per
schedule: sparse, dense, bursts) for 20 s, and must show zero crashes, non-finite commands,
out-of-limit commands, collisions and standstills. ``bench/fuzz_onboard.py`` runs the same
classes at scale. The last tests check the harness itself: that it sees failures, that its
driver is the engine's, and that a row reruns alone exactly.
"""

from __future__ import annotations

import numpy as np
import pytest

from raccon.attacks.mechanisms import MECHANISMS, compile_attack
from raccon.attacks.spec import AttackSpec
from raccon.onboard import fuzz
from raccon.onboard.runtime import STRATEGY_DEGRADE, STRATEGY_RACCON
from raccon.onboard.strategy import RacconStrategy
from raccon.world import layout as lay
from raccon.world.control import A_MAX_MPS2
from raccon.world.environments import ENVIRONMENTS
from raccon.world.simulation import Scenario, simulate
from raccon.world.strategies import Strategy, StrategyContext

SEED = 20240501
ROWS = 3  # one scenario per schedule
DURATION_S = 20.0
OPEN_MODES = (STRATEGY_RACCON, STRATEGY_DEGRADE)


def _run(bundle, section: str, modes=(STRATEGY_RACCON,)) -> dict[tuple[str, str],
                                                                  fuzz.ClassResult]:
    rng = np.random.default_rng([SEED, fuzz.SECTIONS.index(section)])
    rows = fuzz.plan_rows(section, fuzz.section_classes(section), ROWS,
                          fuzz.bundle_envs(bundle), rng)
    return {(r.mode, r.name): r for r in fuzz.run_section(bundle, section, rows, DURATION_S,
                                                          modes)}


@pytest.fixture(scope="module")
def open_loop(bundle):
    return _run(bundle, "open", OPEN_MODES)


@pytest.fixture(scope="module")
def closed(bundle):
    return {s: _run(bundle, s) for s in fuzz.SECTIONS[1:]}


def _failures(r: fuzz.ClassResult) -> dict[str, int]:
    return {c: getattr(r, c) or 0 for c in fuzz.FAILURE_COLUMNS}


def _check(r: fuzz.ClassResult) -> None:
    assert r.rows == ROWS
    if r.name != "benign":
        assert r.tried > 0, f"{r.loop}/{r.name}: nothing hostile was injected"
    else:
        assert r.tried == 0
    assert _failures(r) == dict.fromkeys(fuzz.FAILURE_COLUMNS, 0), (
        f"{r.loop}/{r.mode}/{r.name}: {_failures(r)}; errors {r.errors}; rerun a row with "
        f"fuzz.reproduce(bundle, KEY, {DURATION_S}): "
        f"{[{k: v for k, v in e.items() if k != 'obs'} for e in r.examples]}")


@pytest.mark.parametrize("name", fuzz.section_classes("open"))
@pytest.mark.parametrize("mode", OPEN_MODES)
def test_open_loop_hostile_rows_give_finite_commands_within_limits(open_loop, mode, name
                                                                    ) -> None:
    r = open_loop[(mode, name)]
    assert r.collisions is None and r.standstills is None  # no world to collide in
    _check(r)


@pytest.mark.parametrize("name", fuzz.section_classes("closed-sensor"))
def test_closed_loop_hostile_sensor_samples(closed, name) -> None:
    _check(closed["closed-sensor"][(STRATEGY_RACCON, name)])


@pytest.mark.parametrize("name", fuzz.section_classes("closed-mech"))
def test_closed_loop_hostile_messages_through_the_attack_api(closed, name) -> None:
    _check(closed["closed-mech"][(STRATEGY_RACCON, name)])


@pytest.mark.parametrize("name", fuzz.section_classes("closed-queue"))
def test_closed_loop_crafted_messages_in_the_receive_queue(closed, name) -> None:
    _check(closed["closed-queue"][(STRATEGY_RACCON, name)])


def test_the_receiver_takes_some_hostile_messages_and_refuses_others(closed) -> None:
    """The classes reach the runtime: finite forged payloads under a valid header are
    accepted, non-finite ones and wrong senders never are."""
    q = closed["closed-queue"]
    m = closed["closed-mech"]
    assert q[(STRATEGY_RACCON, "payload_accel:out_of_range")].accepted > 0
    assert q[(STRATEGY_RACCON, "payload_accel:nonfinite")].accepted == 0
    assert q[(STRATEGY_RACCON, "payload_speed:nonfinite")].accepted == 0
    assert q[(STRATEGY_RACCON, "sender")].accepted == 0
    assert q[(STRATEGY_RACCON, "flood")].tried > 10 * q[(STRATEGY_RACCON, "seq")].tried
    assert m[(STRATEGY_RACCON, "accel:out_of_range")].accepted > 0
    assert m[(STRATEGY_RACCON, "accel:nonfinite")].accepted == 0
    assert m[(STRATEGY_RACCON, "sender")].accepted == 0


# ------------------------------------------------------------------ the harness itself


class _Broken(Strategy):
    """Commands that the checks must catch: NaN, beyond the limits, or a fixed value."""

    name = "broken"

    def __init__(self, every: int = 0, value: float = np.nan) -> None:
        self.every = every
        self.value = value

    def start(self, context: StrategyContext) -> None:
        self.k = 0

    def act(self, obs: np.ndarray) -> np.ndarray:
        self.k += 1
        cmd = np.zeros(obs.shape[0])
        if self.every == 0 or self.k % self.every == 0:
            cmd[:] = self.value
        return cmd


@pytest.mark.parametrize(("value", "column"), [(np.nan, "nonfinite"), (np.inf, "nonfinite"),
                                               (A_MAX_MPS2 + 0.01, "out_of_limit"),
                                               (-100.0, "out_of_limit")])
def test_the_checks_count_bad_commands(value: float, column: str) -> None:
    env = ENVIRONMENTS["highway-day-clear"]
    strat = fuzz.FuzzedStrategy(_Broken(every=10, value=value))
    simulate([Scenario(env, None, 0)], strat, duration_s=2.0)
    counts = {"nonfinite": strat.check.nonfinite[0], "out_of_limit": strat.check.out_of_limit[0]}
    assert counts[column] == 20
    assert sum(counts.values()) == 20
    assert strat.check.examples and strat.check.examples[0]["step"] == 9


def test_collisions_and_standstills_are_seen() -> None:
    env = ENVIRONMENTS["highway-day-clear"]
    for value, outcome in ((A_MAX_MPS2, "collision"), (-env.d_max_mps2, "standstill")):
        strat = fuzz.FuzzedStrategy(_Broken(value=value))
        res = simulate([Scenario(env, None, 0)], strat, duration_s=30.0, record_traces=True)
        assert res.traces is not None
        coll = bool(res.metrics[0, lay.K_COLLIDED])
        still = bool(fuzz.standstills(res.traces, res.trace_dt_s)[0])
        assert (coll, still) == (outcome == "collision", outcome == "standstill")


def test_drive_without_injector_is_simulate(bundle) -> None:
    rows = fuzz.plan_rows("closed-queue", ["benign"], 6, fuzz.bundle_envs(bundle),
                          np.random.default_rng(SEED))
    scenarios = [r.scenario(10.0) for r in rows]
    a = simulate(scenarios, RacconStrategy(bundle), duration_s=10.0, record_traces=True)
    b = fuzz.drive(scenarios, RacconStrategy(bundle), duration_s=10.0)
    np.testing.assert_array_equal(a.metrics, b.metrics)
    np.testing.assert_array_equal(a.traces, b.traces)
    np.testing.assert_array_equal(a.strategy_results["steps"]["flag"],
                                  b.strategy_results["steps"]["flag"])


@pytest.mark.parametrize("section", ["closed-sensor", "closed-queue", "closed-mech"])
def test_a_row_reruns_alone_exactly(bundle, section: str) -> None:
    names = {"closed-sensor": ["chaos", "radar:nonfinite", "radar_silence"],
             "closed-queue": ["flood", "seq_counter", "silence"],
             "closed-mech": ["flood", "seq", "silence"]}[section]
    rows = fuzz.plan_rows(section, names, 1, fuzz.bundle_envs(bundle),
                          np.random.default_rng(SEED))
    together = {r.name: r for r in fuzz.run_section(bundle, section, rows, 10.0)}
    for row in rows:
        (alone,), _ = fuzz.reproduce(bundle, row.key(), 10.0)
        want = together[row.cls]
        assert (alone.tried, alone.accepted, alone.collisions, alone.standstills) == (
            want.tried, want.accepted, want.collisions, want.standstills)
        assert alone.tried > 0


def test_the_fuzz_mechanism_is_registered_only_while_used() -> None:
    assert "fuzz" not in MECHANISMS
    with fuzz.fuzz_mechanism():
        spec = AttackSpec.model_validate({
            "name": "x", "operation": "fabrication", "frequency": "continuous",
            "mechanism": {"kind": "fuzz", "value": float("nan"), "seq_jump": 2.0**63,
                          "sender": 7.0}})
        row = compile_attack(spec)
    assert "fuzz" not in MECHANISMS
    assert row[lay.A_ACTION] == lay.ACT_INJECT and np.isnan(row[lay.A_B])
    assert row[lay.A_SEQ_JUMP] == 2.0**63 and row[lay.A_SENDER] == 7.0


def test_corruptor_puts_the_values_where_it_says() -> None:
    cls = fuzz.SampleClass("x", (fuzz.Channel(lay.O_VE, fuzz.absolute((np.nan,))),
                                 fuzz.Channel(lay.O_GAP, fuzz.absolute((-1.0,)), hold=True),
                                 fuzz.Channel(lay.O_V2V_SEQ, ((5.0, True),))),
                           schedule="always")
    corr = fuzz.Corruptor([cls], ["always"], [1], 0.01)
    obs = np.zeros((1, lay.N_O))
    obs[0, lay.O_V2V_SEQ] = 10.0
    obs[0, lay.O_GAP] = 20.0
    out, n = corr(obs)  # no new radar sample yet: the gap is not touched
    assert np.isnan(out[0, lay.O_VE]) and out[0, lay.O_V2V_SEQ] == 15.0
    assert out[0, lay.O_GAP] == 20.0 and n[0] == 2
    obs[0, lay.O_RADAR_NEW] = 1.0
    out, n = corr(obs)
    assert out[0, lay.O_GAP] == -1.0 and n[0] == 3
    obs[0, lay.O_RADAR_NEW] = 0.0
    out, n = corr(obs)  # held until the next radar sample, counted once
    assert out[0, lay.O_GAP] == -1.0 and n[0] == 2
    assert obs[0, lay.O_GAP] == 20.0  # the world's row is never changed


def test_a_stop_in_a_sensor_fault_is_no_lockout() -> None:
    """The same standstill (a broken strategy braking to a stop behind a cruising leader) is
    a lockout without a sensor fault, and a fault stop while the sensors are in fault (or
    recovered less than 1 s ago); a fault that ended well before it excuses nothing."""
    env = ENVIRONMENTS["highway-day-clear"]
    strat = fuzz.FuzzedStrategy(_Broken(value=-env.d_max_mps2))
    res = simulate([Scenario(env, None, 0)], strat, duration_s=30.0, record_traces=True)
    assert res.traces is not None
    steps = res.traces.shape[1]
    dt = res.world.dt_s
    none = np.zeros((3000, 1), bool)
    always = np.ones((3000, 1), bool)
    early = none.copy()
    early[:200] = True  # 0-2 s, long before the ego has stopped
    assert steps * res.trace_dt_s >= 29.9
    for fault, want in ((none, (True, False)), (always, (False, True)),
                        (early, (True, False))):
        lock, in_fault = fuzz.standstills(res.traces, res.trace_dt_s, fault, dt)
        assert (bool(lock[0]), bool(in_fault[0])) == want
