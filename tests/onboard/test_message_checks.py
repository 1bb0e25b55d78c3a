"""The Message Checker: a message judged in its own terms (friction range, consistency of the
reported acceleration with the radar-measured change of P's speed), so that a forgery cannot
hide behind a saturated COMP command."""

from __future__ import annotations

import numpy as np
import pytest

from raccon.onboard.message_checks import (
    CHECK_CONSISTENCY,
    CHECK_NONE,
    CHECK_RANGE,
    MessageChecker,
)
from raccon.onboard.runtime import OnboardRuntime
from raccon.world import layout as lay
from raccon.world.environments import ENVIRONMENTS

ENV = ENVIRONMENTS["highway-day-clear"]
D = ENV.d_max_mps2


def _obs(i: int, v2v: float, gap: float, vp: float, ve: float, fresh: bool = True
         ) -> np.ndarray:
    obs = np.zeros((1, lay.N_O))
    obs[0, lay.O_T] = i * 0.01
    obs[0, lay.O_V2V_A], obs[0, lay.O_GAP], obs[0, lay.O_VP] = v2v, gap, vp
    obs[0, lay.O_VE] = ve
    obs[0, lay.O_D_MAX] = D
    obs[0, lay.O_RADAR_NEW] = float(i % 4 == 0)
    obs[0, lay.O_NO_COMM] = 0.0 if fresh else 1.0
    obs[0, lay.O_MSG_NEW] = float(i % 10 == 0)
    obs[0, lay.O_ALIVE] = 1.0
    return obs


def _drive(rt: OnboardRuntime, bias: float, steps: int, start: int = 300
           ) -> tuple[list[float], list[float]]:
    """The leader cruises at 25 m/s 100 m ahead (COMP saturates at A_max on any message);
    after ``start`` steps its messages report ``bias`` m/s^2 more than it does."""
    flags, checks = [], []
    for i in range(steps):
        rt.step(_obs(i, bias if i >= start else 0.0, 100.0, 25.0, 25.0))
        flags.append(float(rt.flag_[0]))
        checks.append(float(rt.out_["msg_check"][0]))
    return flags, checks


def test_a_forgery_behind_a_saturated_comp_is_seen(bundle) -> None:
    """+2.5 m/s^2 reported while the radar shows P cruising, 100 m ahead: both COMP outputs
    are A_max, so the Comparator cannot see it; the consistency check does, within 2 s
    (the statistic tends to bias x tau = 5 m/s, threshold 3)."""
    rt = OnboardRuntime.from_bundle(bundle).reset([ENV.name])
    flags, checks = _drive(rt, 2.5, 900)
    assert not any(flags[:300])  # benign: nothing
    first = next(i for i, f in enumerate(flags) if f)
    assert 300 + 150 <= first <= 300 + 200  # 1.83 s in theory
    assert checks[first] == CHECK_CONSISTENCY
    assert all(flags[first:])  # a sustained forgery stays flagged
    blind = OnboardRuntime.from_bundle(bundle, messages=MessageChecker(enabled=False))
    flags_off, _ = _drive(blind.reset([ENV.name]), 2.5, 900)
    assert not any(flags_off)  # the earlier design: blind where COMP saturates


@pytest.mark.parametrize(("reported", "dropped"), [(D + 1.0, False), (-(D + 1.0), False),
                                                   (1e6, True), (np.nan, True)])
def test_an_impossible_acceleration_is_flagged_at_once(bundle, reported, dropped) -> None:
    """Harder than the road's friction allows (either sign): an anomaly at the first message;
    beyond any vehicle (or not a number): also dropped as no message."""
    rt = OnboardRuntime.from_bundle(bundle).reset([ENV.name])
    _drive(rt, 0.0, 300)
    rt.step(_obs(300, reported, 100.0, 25.0, 25.0))
    assert rt.flag_[0] and rt.out_["msg_check"][0] == CHECK_RANGE
    assert bool(rt.no_comm_[0]) == dropped
    rt.step(_obs(301, 0.0, 100.0, 25.0, 25.0, fresh=False))  # no message: nothing to judge
    assert not rt.flag_[0] and rt.out_["msg_check"][0] == CHECK_NONE


def test_consistency_statistic_is_a_leaky_integral_of_the_disagreement(bundle) -> None:
    """A constant bias b drives the statistic towards b x tau; it only decays while the
    radar is blind, and honest messages keep it near 0."""
    chk = MessageChecker(consistency_mps=1e9)  # measure only
    rt = OnboardRuntime.from_bundle(bundle, messages=chk).reset([ENV.name])
    _drive(rt, 1.0, 300 + 2000)  # 20 s at +1 m/s^2
    assert abs(rt.state_["msg_e"][0] - 1.0 * chk.tau_s) < 0.2
    e0 = rt.state_["msg_e"][0]
    for i in range(2300, 2400):  # radar blind for 1 s: no new evidence, decay only
        obs = _obs(i, 1.0, np.nan, np.nan, 25.0)
        rt.step(obs)
    assert abs(rt.state_["msg_e"][0] - e0 * (1 - 0.01 / chk.tau_s) ** 100) < 1e-9
    honest = OnboardRuntime.from_bundle(bundle, messages=chk).reset([ENV.name])
    _drive(honest, 0.0, 2000)
    assert abs(honest.state_["msg_e"][0]) < 0.3


@pytest.mark.parametrize(("settings", "message"), [
    ({"tau_s": 0.0}, r"MessageChecker.tau_s: got 0.0; expected more than the control period"),
    ({"tau_s": np.nan}, r"MessageChecker.tau_s: got nan"),
    ({"consistency_mps": -1.0}, r"MessageChecker.consistency_mps: got -1.0; expected > 0"),
    ({"accel_margin_mps2": -0.1}, r"MessageChecker.accel_margin_mps2: got -0.1")])
def test_bad_settings_are_refused(bundle, settings, message) -> None:
    with pytest.raises(ValueError, match=message):
        OnboardRuntime.from_bundle(bundle, messages=MessageChecker(**settings)).reset(
            [ENV.name])


def test_no_false_flag_when_the_filter_starts_late_restarts_or_the_radar_returns(bundle
                                                                                 ) -> None:
    """Honest messages throughout: the radar valid only from step 20 (the filter starts
    then), a cut-in to a target 5 m/s slower (the filter restarts), and a 2 s blackout in
    which P's braking ends (the filter dead-reckons the braking on for 1 s: its 4 m/s
    catch-up on the return is no evidence about the messages)."""
    rt = OnboardRuntime.from_bundle(bundle).reset([ENV.name])
    flags = []
    vp, gap, a = 25.0, 40.0, 0.0
    for i in range(2500):
        if i == 800:  # cut-in: a new target, 5 m/s slower, 25 m ahead
            vp, gap = 20.0, 25.0
        a = -4.0 if 1400 <= i < 1600 else 0.0  # P brakes 2 s; its braking ends in the blackout
        vp += a * 0.01
        gap += (vp - 25.0 + (0.0 if i < 800 else 5.0)) * 0.01
        radar = i >= 20 and not (1500 <= i < 1700)
        obs = _obs(i, a, gap if radar else np.nan, vp if radar else np.nan,
                   25.0 if i < 800 else 20.0)
        rt.step(obs)
        flags.append(bool(rt.out_["msg_check"][0] != CHECK_NONE))
    assert not any(flags)
