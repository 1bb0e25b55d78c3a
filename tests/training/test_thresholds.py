"""Comparator semantics and threshold calibration on hand-made residuals."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from raccon.training.thresholds import (
    MIN_THRESHOLD_MPS2,
    SAFETY_MARGIN,
    calibrate_threshold,
    message_fp_pct,
    message_scores,
    persistent_residual,
    step_flags,
)


def _naive_flags(r: np.ndarray, thr: float, m: int) -> np.ndarray:
    """The streaming Comparator: a counter of consecutive exceedances, flag at m."""
    run, out = 0, np.zeros(len(r), bool)
    for t, x in enumerate(r):
        run = run + 1 if x > thr else 0
        out[t] = run >= m
    return out


def test_persistence_needs_m_consecutive_exceedances() -> None:
    r = np.array([0.0, 2.0, 2.0, 0.0, 2.0, 2.0, 2.0, 2.0, 0.0])
    np.testing.assert_array_equal(step_flags(r, 1.0, 1), r > 1.0)
    np.testing.assert_array_equal(step_flags(r, 1.0, 3),
                                  [0, 0, 0, 0, 0, 0, 1, 1, 0])
    # strictly above: a residual equal to the threshold does not count
    assert not step_flags(np.full(5, 1.0), 1.0, 1).any()
    # the first m-1 steps of a sequence are never flagged
    assert not step_flags(np.full(2, 5.0), 1.0, 3).any()
    assert step_flags(np.full(3, 5.0), 1.0, 3).tolist() == [False, False, True]
    p = persistent_residual(r, 3)
    assert np.isneginf(p[:2]).all() and p[6] == 2.0 and p[5] == 0.0


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(0, 3), min_size=0, max_size=40), st.floats(0, 3),
       st.integers(1, 5))
def test_step_flags_match_the_streaming_counter(r: list[float], thr: float, m: int) -> None:
    arr = np.array(r, float)
    np.testing.assert_array_equal(step_flags(arr, thr, m), _naive_flags(arr, thr, m))
    # windowed-minimum form used by the calibration agrees
    np.testing.assert_array_equal(persistent_residual(arr, m) > thr, _naive_flags(arr, thr, m))


def test_a_message_is_flagged_if_any_step_while_held_is() -> None:
    r = np.array([5.0, 5.0, 0.0, 0.0, 0.0, 0.0, 5.0, 0.0, 0.0, 0.0])
    seq = np.array([0, 0, 1, 1, 2, 2, 2, 3, 3, 3])
    # m = 1: steps 0-1 are flagged but seq 0 (no message held) is ignored; message 2 flagged
    assert message_fp_pct(r, seq, 1.0, 1) == pytest.approx(100 / 3)
    # m = 2: step 1 is flagged (steps 0 and 1 exceed) but belongs to seq 0; nothing else
    assert message_fp_pct(r, seq, 1.0, 2) == 0.0
    # the window runs across message boundaries: [5, 5, 5] ends inside message 1
    r2 = np.array([0.0, 5.0, 5.0, 5.0, 0.0, 0.0])
    seq2 = np.array([1, 1, 1, 2, 2, 2])
    assert step_flags(r2, 1.0, 3).tolist() == [False, False, False, True, False, False]
    assert message_fp_pct(r2, seq2, 1.0, 3) == 50.0
    # a mask restricts the counted steps, the window still sees the masked-out history
    mask = np.array([False, False, False, True, True, True])
    assert message_fp_pct(r2, seq2, 1.0, 3, mask=mask) == 100.0
    assert np.isnan(message_fp_pct(r2, np.zeros(6, int), 1.0, 1))
    np.testing.assert_array_equal(message_scores(r, seq, 1), [0.0, 5.0, 0.0])


def _benign(seed: int, n_msgs: int = 400, steps: int = 10) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    r = np.abs(rng.normal(0.0, 0.2, n_msgs * steps))
    seq = np.repeat(np.arange(1, n_msgs + 1), steps)
    return r, seq


@pytest.mark.parametrize("persistence", [1, 3, 5])
@pytest.mark.parametrize("target", [0.0, 0.5, 2.0, 10.0])
def test_calibration_meets_the_target_and_is_tight(persistence: int, target: float) -> None:
    r, seq = _benign(1)
    thr = calibrate_threshold(r, seq, target, persistence)
    assert thr > 0 and np.isfinite(thr)
    assert message_fp_pct(r, seq, thr, persistence) <= target
    base = calibrate_threshold(r, seq, target, persistence, margin=1.0)
    assert thr == pytest.approx(base * SAFETY_MARGIN)
    # base is the smallest admissible threshold: just below it, the target is missed
    assert message_fp_pct(r, seq, base, persistence) <= target
    below = np.nextafter(base, 0.0)
    assert message_fp_pct(r, seq, below, persistence) > target


def test_calibration_is_monotone() -> None:
    r, seq = _benign(2)
    thr_by_target = [calibrate_threshold(r, seq, t, 3) for t in (0.0, 0.25, 0.5, 1, 2, 5, 20)]
    assert all(a >= b for a, b in zip(thr_by_target, thr_by_target[1:], strict=False))
    thr_by_m = [calibrate_threshold(r, seq, 0.5, m) for m in (1, 2, 3, 5, 8)]
    assert all(a >= b for a, b in zip(thr_by_m, thr_by_m[1:], strict=False))
    fp = [message_fp_pct(r, seq, t, 3) for t in np.linspace(0.0, 1.0, 41)]
    assert all(a >= b for a, b in zip(fp, fp[1:], strict=False))


def test_calibration_edge_cases() -> None:
    r, seq = _benign(3)
    assert calibrate_threshold(np.zeros_like(r), seq, 0.5, 3) == MIN_THRESHOLD_MPS2
    with pytest.raises(ValueError, match="no held V2V message"):
        calibrate_threshold(r, np.zeros_like(seq), 0.5, 3)
    with pytest.raises(ValueError, match="target_fp_pct"):
        calibrate_threshold(r, seq, 100.0, 3)
    with pytest.raises(ValueError, match="persistence"):
        step_flags(r, 1.0, 0)
    with pytest.raises(ValueError, match="one entry per residual"):
        message_fp_pct(r, seq[:-1], 1.0, 1)
