"""Plausibility Checker, GetTGap, the stopping guard, the corrected CACC under fake braking
and the anti-flapping mode rule, through the compiled kernels the on-board step uses."""

from __future__ import annotations

import numba as nb
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from raccon.attacks.spec import AttackSpec
from raccon.onboard.bundle import load_bundle
from raccon.onboard.kernel import STATE_DTYPE
from raccon.onboard.mitigator import (
    MODE_MITIGATION,
    MODE_NORMAL,
    mode_step,
    smooth_acc,
)
from raccon.onboard.plausibility import PlausibilityChecker
from raccon.world import layout as lay
from raccon.world.config import WorldConfig
from raccon.world.control import G_MIN_M, acc_accel, cacc_accel
from raccon.world.environments import ENVIRONMENTS
from raccon.world.simulation import Scenario, simulate
from tests.onboard.conftest import write_bundle

CHECK = PlausibilityChecker()


def worst_case_thw(a_e, gap, v_e, v_p, d, h):  # noqa: ANN001, ANN201
    return PlausibilityChecker(horizon_s=h).worst_case_thw(a_e, gap, v_e, v_p, d)


def plausibility_check(cands, gap, v_e, v_p, d):  # noqa: ANN001, ANN201
    return CHECK.choose(cands, gap, v_e, v_p, d)


@nb.njit
def _modes(S, alarms, msgs, dt, hold_s, clean):  # noqa: ANN001, ANN202
    out = np.empty(alarms.shape[0], np.int64)
    for k in range(alarms.shape[0]):
        out[k] = 1 if mode_step(S[0], alarms[k], msgs[k], dt, hold_s, clean) else 0
    return out


def modes(alarms: np.ndarray, msgs: np.ndarray, hold_s: float, clean: int
          ) -> tuple[np.ndarray, np.ndarray]:
    S = np.zeros(1, STATE_DTYPE)
    return _modes(S, alarms, msgs, 0.01, hold_s, float(clean)), S


def test_smooth_fallback_is_cacc_at_zero_and_acc_at_one() -> None:
    rng = np.random.default_rng(1)
    for _ in range(200):
        v_p, v_e, gap, d = rng.uniform(0, 30), rng.uniform(0, 30), rng.uniform(0, 60), 7.9
        # equal up to rounding (the compiler may fuse a multiply-add differently)
        assert smooth_acc(v_p, v_e, gap, d, 0.0) == pytest.approx(
            cacc_accel(0.0, v_p, v_e, gap, d, d), abs=1e-12)
        assert smooth_acc(v_p, v_e, gap, d, 1.0) == pytest.approx(
            acc_accel(0.0, v_p, v_e, gap, d, d), abs=1e-12)


@pytest.fixture(scope="module")
def blind_comparator(tmp_path_factory):  # type: ignore[no-untyped-def]
    """A bundle whose Comparator never flags: the Message Checker alone starts mitigation."""
    return load_bundle(write_bundle(tmp_path_factory.mktemp("blindc") / "m", thr=1e6))


@pytest.mark.parametrize("bias", [{"kind": "constant", "b": -3.7}, {"kind": "linear", "b": -0.1}])
def test_phantom_braking_does_not_steer_the_corrected_cacc(blind_comparator, bias) -> None:  # type: ignore[no-untyped-def]
    """Fake braking in every message from 20 s on (the Message Checker flags it: the radar
    shows none), behind two seeds' leaders on snow: naive CACC spends 30 to 56 points more
    of its time above 0.75 s than in its benign run; RACCON, driving on the radar's
    estimate, stays within 2 points of its own (measured: -3.0 to +0.1). Driving on the
    lower of the message and the filter throughout (the earlier rule) cost it 14 and 45-46
    points."""
    from raccon.onboard.strategy import RacconStrategy
    from raccon.world.strategies import make_strategy

    e = ENVIRONMENTS["city-day-snowy"]
    fake = AttackSpec(name="fake", operation="mutation", frequency="continuous", start_s=20.0,
                      bias=bias, mechanism="falsification")
    seeds = (1, 2)
    excess = {}
    for name, strat in (("naive", make_strategy("naive_cacc")),
                        ("raccon", RacconStrategy(blind_comparator))):
        k = simulate([Scenario(e, a, s) for a in (None, fake) for s in seeds], strat,
                     WorldConfig(), 180.0).metrics
        assert not k[:, lay.K_COLLIDED].any()
        above = 100.0 * k[:, lay.K_ABOVE] / k[:, lay.K_N_THW]
        excess[name] = above[len(seeds):] - above[:len(seeds)]
    assert np.all(excess["naive"] > 20.0)  # the attack costs CACC
    assert np.all(excess["raccon"] <= 2.0)


def test_the_corrected_cacc_keeps_up_with_an_accelerating_leader(blind_comparator) -> None:  # type: ignore[no-untyped-def]
    """Every message jammed from 20 s on: RACCON drives the rest of the city drive in
    mitigation, on the corrected CACC, and stays within 2 points of its own benign run's time
    above 0.75 s (measured -0.4 to +0.3 over seeds 1-3). With the fallbacks' bounded rise on
    the corrected CACC too (the earlier rule) the ego fell behind each of P's accelerations:
    +7.2, +2.3 and +3.6 points."""
    from raccon.onboard.strategy import RacconStrategy

    e = ENVIRONMENTS["city-night-clear"]
    jam = AttackSpec(name="jam", operation="delivery_prevention", frequency="continuous",
                     start_s=20.0, mechanism="jamming")
    seeds = (1, 2, 3)
    strat = RacconStrategy(blind_comparator)
    k = simulate([Scenario(e, a, s) for a in (None, jam) for s in seeds], strat,
                 WorldConfig(), 180.0).metrics
    assert not k[:, lay.K_COLLIDED].any()
    # the jammed drives: in mitigation from the jamming on, on the corrected CACC throughout
    cnt = strat.runtime.counters()
    jammed = cnt["choice_steps"][len(seeds):]
    assert np.all(cnt["mitigation_steps"][len(seeds):] >= 16000)
    assert np.all(jammed[:, 1] >= 0.99 * cnt["mitigation_steps"][len(seeds):])
    above = 100.0 * k[:, lay.K_ABOVE] / k[:, lay.K_N_THW]
    assert np.all(above[len(seeds):] - above[:len(seeds)] <= 2.0)


def test_worst_case_headway_hand_computed() -> None:
    # P brakes at 8 for 0.3 s from 25 m/s: 7.5 - 0.36 = 7.14 m; E keeps 25 m/s: 7.5 m
    thw = worst_case_thw(np.array([0.0]), np.array([14.75]), np.array([25.0]),
                         np.array([25.0]), np.array([8.0]), 0.3)
    assert thw[0] == pytest.approx((14.75 + 7.14 - 7.5) / 25.0)
    # both stop within the horizon: P from 1 m/s stops after 0.125 s (0.0625 m)
    thw = worst_case_thw(np.array([-8.0]), np.array([2.0]), np.array([1.0]),
                         np.array([1.0]), np.array([8.0]), 0.3)
    assert thw[0] == pytest.approx(2.0 / 1.0)


def test_checker_prefers_the_first_safe_candidate_and_falls_back() -> None:
    gap, v = np.array([14.75, 5.0]), np.array([25.0, 25.0])
    cands = np.array([[2.5, 0.0, -3.0], [2.5, 0.0, -3.0]])
    chosen, col = plausibility_check(cands, gap, v, v, np.array([8.0, 8.0]))
    thw = [worst_case_thw(cands[:1, i], gap[:1], v[:1], v[:1], np.array([8.0]), 0.3)[0]
           for i in range(3)]
    first = next(i for i, t in enumerate(thw) if t >= 0.55)  # some candidate is safe here
    assert col[0] == first and chosen[0] == cands[0, first]
    # in a far too short gap no candidate is safe: the ego brakes at its maximum
    assert col[1] == 3 and chosen[1] == -8.0


@settings(max_examples=300, deadline=None)
@given(
    cands=st.lists(st.floats(-8.0, 2.5), min_size=3, max_size=3),
    gap=st.floats(0.0, 80.0), v_e=st.floats(0.0, 35.0), v_p=st.floats(0.0, 35.0),
    d=st.floats(2.0, 8.0),
)
def test_checker_never_applies_an_unsafe_command_when_a_safe_one_exists(
        cands: list[float], gap: float, v_e: float, v_p: float, d: float) -> None:
    c = np.maximum(np.array([cands]), -d)  # commands are limited to the road's D_max
    g, ve, vp, dd = (np.array([x]) for x in (gap, v_e, v_p, d))
    chosen, col = plausibility_check(c, g, ve, vp, dd)
    thw = np.array([worst_case_thw(c[:, i], g, ve, vp, dd, 0.3)[0] for i in range(3)])
    if (thw >= 0.55).any():
        assert thw[col[0]] >= 0.55
        assert col[0] == int(np.argmax(thw >= 0.55))  # the most efficient safe one
    else:
        assert col[0] == 3 and chosen[0] == -d  # full braking: more conservative than any
        assert worst_case_thw(np.array([-d]), g, ve, vp, dd, 0.3)[0] >= thw.max() - 1e-9
    assert np.isfinite(chosen).all()


def test_mode_does_not_flap() -> None:
    """One alarm enters mitigation; leaving needs the hold time and clean messages."""
    k = np.arange(1000)
    alarm = np.isin(k, (10, 150))  # two isolated alarms 1.4 s apart
    msg = k % 10 == 0
    modes_arr, S = modes(alarm, msg, hold_s=3.0, clean=10)
    assert modes_arr[9] == MODE_NORMAL and modes_arr[10] == MODE_MITIGATION
    # stays in mitigation through the second alarm and 3 s after it, then leaves once
    assert (modes_arr[10:450] == MODE_MITIGATION).all()
    assert modes_arr[-1] == MODE_NORMAL
    assert np.count_nonzero(np.diff(modes_arr) != 0) == 2
    assert S["entries"][0] == 1


def test_mode_needs_clean_messages_to_leave() -> None:
    alarm = np.zeros(501, bool)
    alarm[0] = True
    out, _ = modes(alarm, np.zeros(501, bool), hold_s=0.5, clean=10)
    assert out[-1] == MODE_MITIGATION  # no messages at all: no evidence the stream is clean


@settings(max_examples=300, deadline=None)
@given(cmd=st.floats(-8.0, 2.5), gap=st.floats(0.0, 80.0), v_e=st.floats(0.0, 35.0),
       v_p=st.floats(0.0, 35.0), d=st.floats(2.0, 8.0), lag=st.floats(0.1, 0.7),
       a_now=st.floats(-8.0, 2.5))
def test_stopping_guard_never_raises_and_restores_the_margin(cmd: float, gap: float,
                                                             v_e: float, v_p: float, d: float,
                                                             lag: float, a_now: float) -> None:
    from raccon.onboard.plausibility import stop_margin_m

    chk = PlausibilityChecker()
    c = max(cmd, -d)
    a0 = max(a_now, -d)
    out, margin = chk.guard(np.array([c]), gap, v_e, v_p, d, lag, a0)
    assert out[0] <= c + 1e-12 and out[0] >= -d - 1e-12
    m = [stop_margin_m(x, gap, v_e, v_p, d, chk.guard_extra_s, lag, a0) for x in (c, -d)]
    if m[0] >= 0:
        assert out[0] == c  # no intervention while the leader's stop leaves room
    elif m[1] >= 0:
        assert margin[0] >= -1e-6  # restored, by the least braking that restores it
        assert margin[0] < 0.05 or out[0] == c
    else:
        assert out[0] == pytest.approx(-d)  # nothing restores it: full braking


@settings(max_examples=300, deadline=None)
@given(gap=st.floats(0.0, 80.0), v_e=st.floats(0.0, 35.0), v_p=st.floats(0.0, 35.0),
       d=st.floats(2.0, 8.0), lag=st.floats(0.05, 0.7), a_now=st.floats(-8.0, 2.5),
       c1=st.floats(-8.0, 2.5), c2=st.floats(-8.0, 2.5),
       share=st.one_of(st.just(1.0), st.floats(0.5, 1.0)))
def test_stop_margin_is_monotone_and_matches_a_simulated_stop(gap, v_e, v_p, d, lag, a_now,
                                                              c1, c2, share) -> None:
    """Harder braking never leaves less room; and the closed form never promises more room
    than a fine simulation of the lagged ego (hold, then full braking, its brakes delivering
    ``share`` of ``d``) leaves, by more than 3 cm, nor less by more than 5 cm plus 1 % of the
    distance."""
    from raccon.onboard.plausibility import stop_margin_m

    lo, hi = sorted((max(c1, -d), max(c2, -d)))
    a0 = max(a_now, -d)
    hold = 0.2
    assert (stop_margin_m(lo, gap, v_e, v_p, d, hold, lag, a0, share)
            >= stop_margin_m(hi, gap, v_e, v_p, d, hold, lag, a0, share) - 1e-9)
    dt, v, a, x, t = 1e-4, v_e, a0, 0.0, 0.0
    while (t < hold or v > 0.0) and t < 60.0:  # the ego never reverses
        u = (hi if hi >= 0.0 else share * hi) if t < hold else -share * d
        a = u + (a - u) * np.exp(-dt / lag)  # the lag, exactly over the step
        v_next = max(v + a * dt, 0.0)
        x += 0.5 * (v + v_next) * dt
        v = v_next
        t += dt
    want = gap + v_p * v_p / (2 * d) - x - G_MIN_M
    got = stop_margin_m(hi, gap, v_e, v_p, d, hold, lag, a0, share)
    assert got <= want + 0.03  # never optimistic beyond 3 cm
    assert got >= want - 0.05 - 0.01 * x


def test_stopping_guard_leaves_steady_cacc_alone_at_the_default_lag() -> None:
    v = np.array([10.0, 25.0, 30.0])
    gap = 1.0 + 0.55 * v
    out, _ = PlausibilityChecker().guard(np.zeros(3), gap, v, v, 7.9, lag_s=0.3)
    np.testing.assert_array_equal(out, 0.0)


def test_stopping_guard_reaches_its_tolerance_on_flat_margins_too() -> None:
    """Against a 60-step bisection of the margin: the guard's command is safe and within
    GUARD_TOL_SHARE of [-d, cmd] of the largest safe one, on moving drives and at standstill,
    where the margin is flat over most commands (the ego cannot move within the hold) and
    regula falsi alone crawls."""
    from raccon.onboard.plausibility import GUARD_TOL_SHARE, stop_margin_m
    from tests.onboard.reference import stop_margin

    rng = np.random.default_rng(11)
    n = 400000
    stand = rng.random(n) < 0.5
    d = rng.uniform(0.5, 15.0, n)
    v_e = np.where(stand, 0.0, rng.uniform(0.0, 45.0, n))
    v_p = np.where(stand, rng.uniform(0.0, 3.0, n), rng.uniform(0.0, 45.0, n))
    gap = np.where(stand, rng.uniform(0.5, 2.0, n), rng.uniform(0.2, 150.0, n))
    lag = rng.uniform(0.05, 1.05, n)
    a0 = np.where(rng.random(n) < 0.5, rng.uniform(-d, 2.5), rng.normal(0.0, 0.05, n))
    cmd = rng.uniform(-d, 2.5)
    chk = PlausibilityChecker()
    hold = chk.guard_extra_s
    # the rows where the guard searches: cmd unsafe, full braking safe
    searched = ((stop_margin(cmd, gap, v_e, v_p, d, hold, lag, a0) < 0.0)
                & (stop_margin(-d, gap, v_e, v_p, d, hold, lag, a0) >= 0.0))
    rows = np.concatenate([np.flatnonzero(searched & ~stand)[:3000],
                           np.flatnonzero(searched & stand)[:3000]])
    assert (stand[rows]).sum() > 1000 and (~stand[rows]).sum() > 1000
    # the case a review found: regula falsi alone ended 0.55 m/s^2 (315 tolerances) low
    cases = np.array([[0.5335, 0.96443, 0.0, 0.68548, 6.60503, 0.07365, -0.01184]])
    cmd, gap, v_e, v_p, d, lag, a0 = (np.concatenate([x[rows], cases[:, i]]) for i, x in
                                      enumerate((cmd, gap, v_e, v_p, d, lag, a0)))
    out = np.array([chk.guard(np.array([c]), g, e, p, dd, la, a)[0][0]
                    for c, g, e, p, dd, la, a in zip(cmd, gap, v_e, v_p, d, lag, a0, strict=True)])
    lo, hi = -d.copy(), cmd.copy()
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        good = stop_margin(mid, gap, v_e, v_p, d, hold, lag, a0) >= 0.0
        lo, hi = np.where(good, mid, lo), np.where(good, hi, mid)
    tol = (cmd + d) * GUARD_TOL_SHARE
    assert np.all(out >= lo - tol * (1 + 1e-9)), np.max((lo - out) / tol)
    assert np.all(out <= hi + 1e-9)
    margins = [stop_margin_m(o, g, e, p, dd, hold, la, a) for o, g, e, p, dd, la, a in
               zip(out, gap, v_e, v_p, d, lag, a0, strict=True)]
    assert min(margins) >= 0.0
    assert out[-1] > 0.0  # the reviewed case: it pulls away, as the bisection did


def test_the_batch_guard_takes_the_brakes_shortfall_off_the_gap_as_the_step_does() -> None:
    """``guard(..., drag_per_kg=k)`` is the guard on a gap shorter by the shortfall: the same
    commands and margins, and at 35 m/s on snow a lower command than without it."""
    from raccon.onboard.plausibility import brake_shortfall_m

    chk, k = PlausibilityChecker(), 0.5 * 1.225 * 0.66 / 1500.0
    cmd, gap, v_e, v_p, d = np.array([1.0, 0.5, 2.0]), np.array([30.0, 30.0, 12.0]), \
        np.array([35.0, 25.0, 10.0]), np.array([35.0, 24.0, 11.0]), np.array([2.65, 7.9, 4.8])
    with_drag = chk.guard(cmd, gap, v_e, v_p, d, 0.6, 0.0, drag_per_kg=k)
    short = np.array([brake_shortfall_m(v, dd, 0.6, k) for v, dd in zip(v_e, d, strict=True)])
    by_hand = chk.guard(cmd, gap - short, v_e, v_p, d, 0.6, 0.0)
    np.testing.assert_array_equal(with_drag[0], by_hand[0])
    np.testing.assert_array_equal(with_drag[1], by_hand[1])
    assert with_drag[0][0] < chk.guard(cmd, gap, v_e, v_p, d, 0.6, 0.0)[0][0]


def test_the_batch_guard_counts_brakes_that_deliver_a_share_of_the_command() -> None:
    """``guard(..., brake_share=g)``: the ego's braking is ``g d`` in the stopping model, P's
    still ``d``. At 30 m/s on snow and 25 m/s on a dry road a command the whole brake
    allows is cut; the margins are those of ``stop_margin_m`` with the share; a share of 1 is
    the default; a bad share is refused by name and value."""
    from raccon.onboard.plausibility import brake_shortfall_m, stop_margin_m

    chk, k = PlausibilityChecker(), 0.5 * 1.225 * 0.66 / 1500.0
    cmd, gap, v_e, v_p, d = np.array([1.0, 0.5]), np.array([30.0, 18.0]), \
        np.array([30.0, 25.0]), np.array([30.0, 24.0]), np.array([2.65, 7.9])
    whole = chk.guard(cmd, gap, v_e, v_p, d, 0.3, 0.0, drag_per_kg=k)
    weak = chk.guard(cmd, gap, v_e, v_p, d, 0.3, 0.0, drag_per_kg=k, brake_share=0.85)
    np.testing.assert_array_equal(whole[0], cmd)
    assert np.all(weak[0] < cmd)
    np.testing.assert_array_equal(
        chk.guard(cmd, gap, v_e, v_p, d, 0.3, 0.0, drag_per_kg=k, brake_share=1.0)[0], whole[0])
    for i in range(2):
        g = gap[i] - brake_shortfall_m(v_e[i], d[i], 0.3, k)
        assert weak[1][i] == stop_margin_m(weak[0][i], g, v_e[i], v_p[i], d[i],
                                           chk.guard_extra_s, 0.3, 0.0, 0.85)
    with pytest.raises(ValueError, match=r"PlausibilityChecker.guard brake_share: got 0.0"):
        chk.guard(cmd, gap, v_e, v_p, d, 0.3, 0.0, brake_share=0.0)
