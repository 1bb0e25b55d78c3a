"""Plausibility Checker, GetTGap, COMP in numpy, and the anti-flapping mode rule."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from raccon.onboard.mitigator import (
    MODE_MITIGATION,
    MODE_NORMAL,
    MitigatorConfig,
    ModeTracker,
    acc_np,
    cacc_np,
    plausibility_check,
    worst_case_thw,
)
from raccon.world.control import acc_accel, cacc_accel


def test_numpy_comp_matches_the_compiled_laws() -> None:
    rng = np.random.default_rng(1)
    n = 200
    a_p, v_p, v_e = rng.normal(0, 1.5, n), rng.uniform(0, 30, n), rng.uniform(0, 30, n)
    gap, d = rng.uniform(0, 50, n), rng.uniform(2.5, 8.0, n)
    np.testing.assert_allclose(cacc_np(a_p, v_p, v_e, gap, d),
                               [cacc_accel(*x) for x in zip(a_p, v_p, v_e, gap, d, d,
                                                            strict=True)], atol=1e-12)
    np.testing.assert_allclose(acc_np(v_p, v_e, gap, d),
                               [acc_accel(0.0, *x) for x in zip(v_p, v_e, gap, d, d,
                                                                strict=True)], atol=1e-12)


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
    assert col[0] == 0 and chosen[0] == 2.5 or col[0] in (1, 2)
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
    dt = 0.01
    cfg = MitigatorConfig(hold_s=3.0, clean_messages=10)
    tr = ModeTracker(1, dt, cfg)
    modes = []
    for k in range(1000):
        alarm = np.array([k in (10, 150)])  # two isolated alarms 1.4 s apart
        msg = np.array([k % 10 == 0])
        modes.append(int(tr.step(alarm, msg)[0]))
    modes_arr = np.array(modes)
    assert modes_arr[9] == MODE_NORMAL and modes_arr[10] == MODE_MITIGATION
    # stays in mitigation through the second alarm and 3 s after it, then leaves once
    assert (modes_arr[10:450] == MODE_MITIGATION).all()
    assert modes_arr[-1] == MODE_NORMAL
    assert np.count_nonzero(np.diff(modes_arr) != 0) == 2
    assert tr.entries_[0] == 1


def test_mode_needs_clean_messages_to_leave() -> None:
    tr = ModeTracker(1, 0.01, MitigatorConfig(hold_s=0.5, clean_messages=10))
    tr.step(np.array([True]), np.array([False]))
    for _ in range(500):  # no messages at all: no evidence the stream is clean
        mode = tr.step(np.array([False]), np.array([False]))
    assert mode[0] == MODE_MITIGATION


@settings(max_examples=300, deadline=None)
@given(cmd=st.floats(-8.0, 2.5), gap=st.floats(0.0, 80.0), v_e=st.floats(0.0, 35.0),
       v_p=st.floats(0.0, 35.0), d=st.floats(2.0, 8.0), lag=st.floats(0.1, 0.7))
def test_stopping_guard_never_raises_and_restores_the_margin(cmd: float, gap: float,
                                                             v_e: float, v_p: float, d: float,
                                                             lag: float) -> None:
    from raccon.onboard.mitigator import stop_margin_m, stopping_guard

    c, g, ve, vp, dd = (np.array([x]) for x in (max(cmd, -d), gap, v_e, v_p, d))
    out = stopping_guard(c, g, ve, vp, dd, lag)
    assert out[0] <= c[0] + 1e-12 and out[0] >= -d - 1e-12
    if stop_margin_m(c, g, ve, vp, dd, lag)[0] >= 0:
        assert out[0] == c[0]  # no intervention while the leader's stop leaves room
    elif stop_margin_m(-dd, g, ve, vp, dd, lag)[0] >= 0:
        assert stop_margin_m(out, g, ve, vp, dd, lag)[0] >= -1e-6
    else:
        assert out[0] == pytest.approx(-d)  # nothing restores it: full braking


def test_stopping_guard_leaves_steady_cacc_alone_at_the_default_lag() -> None:
    from raccon.onboard.mitigator import stopping_guard

    v = np.array([10.0, 25.0, 30.0])
    gap = 1.0 + 0.55 * v
    out = stopping_guard(np.zeros(3), gap, v, v, np.full(3, 7.9), 0.3 + 0.2)
    np.testing.assert_array_equal(out, 0.0)
