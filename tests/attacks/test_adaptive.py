"""What an adaptive attacker can say beyond the taxonomy: triggers, piecewise-linear biases,
replay of a chosen earlier window, and two mechanisms combined in one attack."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest

from raccon.attacks.spec import AttackSpec, CampaignError, parse_campaign
from raccon.world import layout as lay
from raccon.world.config import WorldConfig
from raccon.world.environments import ENVIRONMENTS
from raccon.world.leader import LeaderTrajectory
from raccon.world.simulation import BatchResult, Scenario, simulate
from raccon.world.strategies import make_strategy
from tests.leads import emergency_stop_lead

ENV = ENVIRONMENTS["highway-day-clear"]


def _run(spec: dict[str, Any] | None, lead: LeaderTrajectory | None = None,
         duration_s: float = 59.0, world: WorldConfig | None = None) -> BatchResult:
    attack = None if spec is None else AttackSpec.model_validate(spec)
    return simulate([Scenario(ENV, attack, 0, lead)], make_strategy("naive_cacc"),
                    world or WorldConfig(), duration_s, log_messages=True)


def _base(**extra: Any) -> dict[str, Any]:
    return {"name": "a", "operation": "mutation", "frequency": "continuous",
            "mechanism": "falsification", "bias": {"kind": "floor", "b": 0.0}, **extra}


# ---------------------------------------------------------------- triggers
def test_a_brake_trigger_opens_the_window_when_the_braking_starts_and_hold_closes_it() -> None:
    res = _run(_base(start_s=5.0, start_when={"when": "brake", "value": 3.0}, hold_s=2.0),
               emergency_stop_lead())
    start, end = res.attack_rows[0, lay.A_START], res.attack_rows[0, lay.A_END]
    # the first step the leader brakes harder than 3 m/s^2 (its trace brakes from 29.99 s)
    assert 29.98 <= start <= 30.01
    assert end == pytest.approx(start + 2.0)
    window = res.attack_window(0, 5900)
    on = np.flatnonzero(window)
    assert on[0] == round(start / 0.01) and on[-1] == round(end / 0.01) - 1
    assert res.metrics[0, lay.K_ATTACK_STEPS] == on.size


def test_the_braking_hidden_exactly_when_it_starts_makes_naive_cacc_collide() -> None:
    """Issue 12's case: hiding the stop for the 2 s it begins crashes naive CACC at 0.6 s lag;
    the same two seconds hidden ten seconds early change nothing."""
    world = WorldConfig().with_lag(0.6)
    hit = _run(_base(start_s=5.0, start_when={"when": "brake", "value": 3.0}, hold_s=2.0),
               emergency_stop_lead(), world=world)
    early = _run(_base(start_s=20.0, hold_s=2.0), emergency_stop_lead(), world=world)
    assert hit.metrics[0, lay.K_COLLIDED] == 1
    assert early.metrics[0, lay.K_COLLIDED] == 0


def test_a_trigger_that_never_fires_leaves_the_drive_benign_bit_for_bit() -> None:
    benign = _run(None)
    never = _run(_base(start_s=1.0, start_when={"when": "gap", "value": 0.5}))
    assert never.attack_rows[0, lay.A_START] == np.inf
    assert never.metrics[0, lay.K_ATTACK_STEPS] == 0
    np.testing.assert_array_equal(never.metrics, benign.metrics)
    np.testing.assert_array_equal(never.message_log(0)[:, :lay.L_ATTACK],
                                  benign.message_log(0)[:, :lay.L_ATTACK])


def test_a_stop_trigger_closes_the_window_for_good_when_the_headway_falls() -> None:
    """A +5 m/s^2 lie pulls the ego close (to 0.55 s); the attacker stops once the headway is
    below 0.57 s, and never resumes, though the headway recovers."""
    spec = {"name": "a", "operation": "mutation", "frequency": "continuous",
            "mechanism": "falsification", "bias": {"kind": "constant", "b": 5.0},
            "start_s": 10.0, "stop_when": {"when": "thw", "value": 0.57}}
    res = _run(spec, duration_s=40.0)
    end = res.attack_rows[0, lay.A_END]
    assert 10.0 < end < 40.0
    log = res.message_log(0)
    assert not log[log[:, lay.L_SEND] >= end + 0.01, lay.L_TAMPERED].any()
    assert log[(log[:, lay.L_SEND] >= 10.0) & (log[:, lay.L_SEND] < end), lay.L_TAMPERED].all()


def test_a_messages_trigger_starts_once_the_chosen_count_has_been_sent() -> None:
    res = _run(_base(start_s=0.0, start_when={"when": "messages", "value": 150}),
               duration_s=30.0)
    log = res.message_log(0)
    attacked = log[log[:, lay.L_ATTACK] > 0]
    assert attacked[0, lay.L_SEQ] == 151  # the 150 before it went through untouched
    assert not log[log[:, lay.L_SEQ] <= 150, lay.L_ATTACK].any()


# ---------------------------------------------------------------- piecewise bias
def test_a_piecewise_bias_follows_its_knots() -> None:
    knots = [[0.0, 0.0], [10.0, 2.0], [15.0, -1.0]]
    spec = {"name": "pw", "operation": "fabrication", "frequency": "continuous",
            "mechanism": "masquerade", "start_s": 5.0, "end_s": 30.0,
            "bias": {"kind": "piecewise", "knots": knots}}
    log = _run(spec, duration_s=30.0).message_log(0)
    fab = log[log[:, lay.L_FABRICATED] > 0]
    tau = fab[:, lay.L_SEND] - 5.0
    want = np.interp(tau, [k[0] for k in knots], [k[1] for k in knots])
    np.testing.assert_allclose(fab[:, lay.L_ACCEL] - fab[:, lay.L_TRUE_A], want, atol=1e-12)
    assert (tau > 15.0).any() and (tau < 10.0).any()


# ---------------------------------------------------------------- replay of a chosen window
def test_a_looped_replay_sends_the_chosen_window_again_and_again() -> None:
    spec = {"name": "rw", "operation": "fabrication", "frequency": "continuous",
            "start_s": 40.0, "end_s": 55.0,
            "mechanism": {"kind": "replay", "source_s": 28.0, "loop_s": 4.0}}
    log = _run(spec, emergency_stop_lead(), duration_s=55.0).message_log(0)
    genuine = log[(log[:, lay.L_FABRICATED] == 0) & (log[:, lay.L_SENDER] == 0)]
    fab = log[log[:, lay.L_FABRICATED] > 0]
    assert fab.shape[0] > 100
    for row in fab:
        # the payload of a genuine message sent within one V2V period of the time it replays
        # (every payload differs: the report noise)
        target = 28.0 + (row[lay.L_SEND] - 40.0) % 4.0
        near = genuine[np.abs(genuine[:, lay.L_SEND] - target) <= 0.1 + 1e-9]
        assert row[lay.L_ACCEL] in near[:, lay.L_ACCEL]
    # the window replayed holds the braking: the forged stream brakes though the leader stopped
    assert (fab[:, lay.L_ACCEL] < -5.0).any()


# ---------------------------------------------------------------- combination
def test_jamming_then_forged_messages_in_one_attack() -> None:
    spec = {"name": "jf", "operation": "delivery_prevention", "frequency": "continuous",
            "mechanism": "jamming", "start_s": 20.0, "end_s": 22.0,
            "combine": {"operation": "fabrication", "frequency": "continuous",
                        "mechanism": "masquerade", "bias": {"kind": "constant", "b": 1.5},
                        "start_s": 22.0, "end_s": 30.0}}
    res = _run(spec, duration_s=35.0)
    log = res.message_log(0)
    send = log[:, lay.L_SEND]
    jam = (send >= 20.0) & (send < 22.0) & (log[:, lay.L_FABRICATED] == 0)
    assert jam.sum() >= 19 and (log[jam, lay.L_STATUS] == lay.ST_JAMMED).all()
    assert not ((send < 22.0) & (log[:, lay.L_FABRICATED] > 0)).any()
    fab = log[log[:, lay.L_FABRICATED] > 0]
    assert fab[:, lay.L_SEND].min() >= 22.0 and fab[:, lay.L_SEND].max() < 30.0
    np.testing.assert_allclose(fab[:, lay.L_ACCEL] - fab[:, lay.L_TRUE_A], 1.5)
    assert (fab[:, lay.L_STATUS] == lay.ST_ACCEPTED).mean() > 0.9
    window = res.attack_window(0, 3500)
    assert window[2000:3000].all() and not window[:2000].any() and not window[3000:].any()


# ---------------------------------------------------------------- the spec
@pytest.mark.parametrize("change, where", [
    ({"start_when": {"when": "brake", "value": -1.0}}, "start_when.value: got -1.0"),
    ({"start_when": {"when": "thw", "value": float("nan")}}, "start_when.value"),
    ({"start_when": {"when": "speed", "value": 1.0}}, "start_when.when"),
    ({"stop_when": {"when": "messages", "value": 0}}, "stop_when.value: got 0"),
    ({"start_when": {"when": "messages", "value": 10.5}}, "whole number"),
    ({"hold_s": 0.0}, "hold_s: got 0.0"),
    ({"bias": {"kind": "piecewise", "knots": [[0, 1]]}}, "bias.knots: got [[0.0, 1.0]]"),
    ({"bias": {"kind": "piecewise", "knots": [[0, 1], [0, 2]]}}, "bias.knots[1][0]: got 0.0"),
    ({"bias": {"kind": "piecewise", "knots": [[0, 1], [1, 2000]]}}, "bias.knots[1][1]: got 2000"),
    ({"bias": {"kind": "piecewise", "b": 1.0}}, "bias.knots"),
    ({"bias": {"kind": "constant", "b": 1.0, "knots": [[0, 1], [1, 2]]}}, "bias.knots"),
    ({"combine": {"operation": "delivery_prevention", "frequency": "continuous",
                  "mechanism": "jamming", "combine": None}}, "combine.combine"),
    ({"combine": {"operation": "mutation", "frequency": "continuous",
                  "mechanism": "jamming"}}, "combine.operation"),
])
def test_a_bad_adaptive_spec_names_the_field_and_the_value(change: dict[str, Any],
                                                           where: str) -> None:
    with pytest.raises(CampaignError) as err:
        parse_campaign({"attacks": [{**_base(start_s=5.0), **change}]})
    assert where in str(err.value)


@pytest.mark.parametrize("mech, extra, where", [
    ({"kind": "replay", "source_s": 10.0}, {"start_s": 5.0}, "mechanism.source_s: got 10.0"),
    ({"kind": "replay", "source_s": 1.0}, {"start_s": 80.0}, "mechanism.source_s: got 1.0"),
    ({"kind": "replay", "source_s": 1.0, "delay_s": 2.0}, {"start_s": 5.0},
     "mechanism.delay_s"),
    ({"kind": "replay", "loop_s": 2.0}, {"start_s": 5.0}, "mechanism.loop_s"),
    ({"kind": "replay", "source_s": 4.0, "loop_s": 2.0}, {"start_s": 5.0},
     "mechanism.loop_s: got 2.0"),
    ({"kind": "replay", "source_s": 1.0, "loop_s": 2.0}, {"start_s": 5.0}, "end_s"),
    ({"kind": "replay", "source_s": 1.0}, {"start_s": 5.0,
                                           "start_when": {"when": "gap", "value": 5}},
     "mechanism.source_s"),
])
def test_a_replay_of_a_chosen_window_must_fit_the_replay_buffer(mech: dict[str, Any],
                                                                extra: dict[str, Any],
                                                                where: str) -> None:
    spec = {"name": "r", "operation": "fabrication", "frequency": "continuous",
            "mechanism": mech, **extra}
    with pytest.raises(CampaignError) as err:
        parse_campaign({"attacks": [spec]})
    assert where in str(err.value)


def test_adaptive_specs_survive_a_json_round_trip() -> None:
    spec = AttackSpec.model_validate({
        **_base(start_s=5.0, start_when={"when": "brake", "value": 2.5}, hold_s=3.0,
                stop_when={"when": "gap", "value": 4.0}),
        "bias": {"kind": "piecewise", "knots": [[0, 0], [1.5, 2.0], [3, -1]]},
        "combine": {"operation": "fabrication", "frequency": "continuous",
                    "mechanism": {"kind": "replay", "delay_s": 4.0}, "start_s": 6.0}})
    again = AttackSpec.model_validate(json.loads(json.dumps(spec.model_dump(mode="json"))))
    assert again == spec
    assert spec.derived_impact == "collision"  # the knots' mean is positive


# ---------------------------------------------------------------- the second stage
def test_mutations_of_both_stages_compose_in_order() -> None:
    """Stage 1 acts on what stage 0 left: +1 m/s^2, then doubled, is 2 (a + 1)."""
    spec = {"name": "two", "operation": "mutation", "frequency": "continuous",
            "mechanism": "falsification", "bias": {"kind": "constant", "b": 1.0},
            "start_s": 5.0, "end_s": 20.0,
            "combine": {"operation": "mutation", "frequency": "continuous",
                        "mechanism": "falsification", "bias": {"kind": "scale", "b": 2.0},
                        "start_s": 10.0, "end_s": 15.0}}
    res = _run(spec, duration_s=25.0)
    one = _run({**spec, "combine": None}, duration_s=25.0)
    log, base = res.message_log(0), one.message_log(0)
    send = log[:, lay.L_SEND]
    both = (send >= 10.0) & (send < 15.0)
    first = (send >= 5.0) & (send < 20.0) & ~both
    assert both.sum() >= 45 and first.sum() >= 95
    # the reported value before any attack: the first stage's log less its +1
    reported = base[:, lay.L_ACCEL] - np.where(base[:, lay.L_TAMPERED] > 0, 1.0, 0.0)
    np.testing.assert_allclose(log[both, lay.L_ACCEL], 2.0 * (reported[both] + 1.0))
    np.testing.assert_allclose(log[first, lay.L_ACCEL], reported[first] + 1.0)
    assert log[both | first, lay.L_TAMPERED].all()


def test_the_second_stage_has_its_own_trigger_and_hold() -> None:
    """Jamming from 5 s; the combined forgery opens only when the leader brakes hard, for 1 s."""
    spec = {"name": "s1", "operation": "delivery_prevention", "frequency": "continuous",
            "mechanism": "jamming", "start_s": 5.0, "end_s": 8.0,
            "combine": {"operation": "fabrication", "frequency": "continuous",
                        "mechanism": "masquerade", "bias": {"kind": "floor", "b": 0.0},
                        "start_s": 10.0, "start_when": {"when": "brake", "value": 5.0},
                        "hold_s": 1.0}}
    res = _run(spec, emergency_stop_lead(), duration_s=45.0)
    o = lay.N_STAGE
    assert (res.attack_rows[0, lay.A_START], res.attack_rows[0, lay.A_END]) == (5.0, 8.0)
    start = res.attack_rows[0, o + lay.A_START]
    assert 29.98 <= start <= 30.01
    assert res.attack_rows[0, o + lay.A_END] == pytest.approx(start + 1.0)
    window = res.attack_window(0, 4500)
    assert window[500:800].all() and not window[800:2990].any()
    assert window[3002:3095].all() and not window[3105:].any()
    fab = res.message_log(0)
    fab = fab[fab[:, lay.L_FABRICATED] > 0]
    assert fab[:, lay.L_SEND].min() >= start and fab[:, lay.L_SEND].max() < start + 1.0


def test_a_stop_condition_that_holds_when_the_window_opens_does_not_close_it_at_once() -> None:
    spec = _base(start_s=5.0, start_when={"when": "thw", "value": 2.0},
                 stop_when={"when": "thw", "value": 3.0})
    res = _run(spec, duration_s=10.0)
    start, end = res.attack_rows[0, lay.A_START], res.attack_rows[0, lay.A_END]
    assert start == 5.0 and end == pytest.approx(5.01)  # closed the step after it opened
    assert res.metrics[0, lay.K_ATTACK_STEPS] == 1


def test_a_replay_older_than_the_buffer_at_the_worlds_rate_is_refused() -> None:
    spec = {"name": "old", "operation": "fabrication", "frequency": "continuous",
            "start_s": 45.0, "mechanism": {"kind": "replay", "source_s": 5.0}}
    world = WorldConfig.model_validate({"v2v": {"rate_hz": 20.0}})
    with pytest.raises(ValueError, match="replays messages 40 s old; at 20 Hz"):
        _run(spec, world=world)
