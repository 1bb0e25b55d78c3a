"""Golden tests: COMP against hand-computed values of the paper's equations (section II-C)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from raccon.world.control import (
    A_MAX_MPS2,
    CONTROLLERS,
    Controller,
    acc_accel,
    cacc_accel,
    g_safe_m,
    register_controller,
)


def test_g_safe_hand_computed() -> None:
    # 0.1*20 + 400/(2*8) - 324/(2*8) + 1 = 2 + 25 - 20.25 + 1
    assert g_safe_m(20.0, 18.0, 8.0, 8.0) == pytest.approx(7.75)
    # different capabilities: 0.1*10 + 100/12 - 100/16 + 1
    assert g_safe_m(10.0, 10.0, 6.0, 8.0) == pytest.approx(1.0 + 100 / 12 - 100 / 16 + 1.0)


def test_cacc_gap_control_hand_computed() -> None:
    # a_P=0.5, v_P=24, v_E=25, g=15: 0.66*0.5 + 0.99*(-1) + 4.08*(15 - 13.75 - 1)
    expected = 0.33 - 0.99 + 4.08 * 0.25
    assert cacc_accel(0.5, 24.0, 25.0, 15.0, 8.0, 8.0) == pytest.approx(expected)


def test_cacc_equilibrium_is_zero() -> None:
    v = 25.0
    assert cacc_accel(0.0, v, v, 1.0 + 0.55 * v, 8.0, 8.0) == pytest.approx(0.0, abs=1e-12)


def test_acc_gap_control_hand_computed() -> None:
    # -0.66*8 + 0.99*(1) + 4.08*(40 - 24 - 1)
    expected = -0.66 * 8 + 0.99 + 4.08 * 15
    assert acc_accel(3.0, 21.0, 20.0, 40.0, 8.0, 8.0) == pytest.approx(min(expected, A_MAX_MPS2))
    # a case inside the limits: g = 26 -> -5.28 + 0.99 + 4.08*1 = -0.21
    assert acc_accel(0.0, 21.0, 20.0, 26.0, 8.0, 8.0) == pytest.approx(-5.28 + 0.99 + 4.08)


def test_acc_ignores_v2v() -> None:
    assert acc_accel(-5.0, 21.0, 20.0, 26.0, 8.0, 8.0) == acc_accel(5.0, 21.0, 20.0, 26.0, 8.0, 8.0)


def test_collision_avoidance_mode_when_gap_at_or_below_g_safe() -> None:
    gs = g_safe_m(20.0, 15.0, 8.0, 8.0)
    assert cacc_accel(2.0, 15.0, 20.0, gs, 8.0, 8.0) == -8.0
    assert acc_accel(2.0, 15.0, 20.0, gs - 0.1, 8.0, 8.0) == -8.0
    assert cacc_accel(2.0, 15.0, 20.0, gs + 0.5, 8.0, 8.0) > -8.0


def test_paper_acc_law_at_cacc_gap_asks_huge_deceleration() -> None:
    # issue 3's remark: about -70 m/s^2 at 25 m/s before clipping; clipped to -D_max here
    v = 25.0
    gap = 1.0 + 0.55 * v
    unclipped = -0.66 * 8 + 4.08 * (gap - 1.2 * v - 1.0)
    assert unclipped == pytest.approx(-71.6, abs=0.2)
    assert acc_accel(0.0, v, v, gap, 8.0, 8.0) == -8.0


@given(
    a_p=st.floats(-20, 20), v_p=st.floats(0, 40), v_e=st.floats(0, 40), gap=st.floats(0, 200),
    d=st.floats(1.0, 9.0),
)
def test_cacc_output_within_limits(a_p: float, v_p: float, v_e: float, gap: float, d: float
                                   ) -> None:
    for law in (cacc_accel, acc_accel):
        a = law(a_p, v_p, v_e, gap, d, d)
        assert -d <= a <= A_MAX_MPS2


def test_batch_controller_matches_scalar() -> None:
    rng = np.random.default_rng(0)
    n = 50
    a_p, v_p, v_e = rng.normal(0, 1, n), rng.uniform(0, 30, n), rng.uniform(0, 30, n)
    gap = rng.uniform(0, 40, n)
    out = CONTROLLERS["cacc"](a_p, v_p, v_e, gap, 8.0, 8.0)
    ref = [cacc_accel(*x, 8.0, 8.0) for x in zip(a_p, v_p, v_e, gap, strict=True)]
    # equal to rounding: numba may fuse a multiply-add differently once the law is inlined
    # into another caller
    np.testing.assert_allclose(out, ref, rtol=1e-14, atol=1e-14)


def test_register_controller_rejects_duplicates_and_plain_functions() -> None:
    with pytest.raises(ValueError, match="already registered"):
        register_controller(Controller("cacc", cacc_accel, True, 0.55, "dup"))
    with pytest.raises(TypeError, match="numba"):
        register_controller(Controller("plain", lambda *a: 0.0, True, 0.55, "x"))  # type: ignore[arg-type]
