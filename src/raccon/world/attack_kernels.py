"""The attacker's kernels: attack windows, triggers, and the values forged messages carry.

An attack row ``A[b]`` (:mod:`raccon.world.layout`, ``A_*``) holds up to ``N_STAGES`` stages;
these kernels say when a stage's window is open (:func:`window_open`, :func:`attack_window`),
open and close triggered stages as the drive runs (:func:`_triggers`), pick the genuine
messages a discrete stage touches (:func:`_message_hit`) and compute a forged value
(:func:`forge`). What the attacker does on the link with them (mutating, dropping,
injecting, flooding, replaying) is in :mod:`raccon.world.channel`.

Its kernels are inlined across module boundaries; :mod:`raccon.world.kernel_constants`
says why numba's cache stays right.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from raccon.world.kernel_constants import FASTMATH, MIN_SPEED_FOR_THW_MPS
from raccon.world.layout import (
    A_ACTION,
    A_ARM,
    A_B,
    A_BIAS,
    A_DISC_IDX,
    A_DURATION,
    A_END,
    A_F,
    A_FREQ,
    A_HIGH,
    A_HOLD,
    A_KNOT_B,
    A_KNOT_T,
    A_LOW,
    A_NKNOTS,
    A_PERIOD,
    A_START,
    A_STOP,
    A_STOP_V,
    A_TRIG,
    A_TRIG_V,
    ACT_NONE,
    BIAS_CONSTANT,
    BIAS_FLOOR,
    BIAS_LINEAR,
    BIAS_PIECEWISE,
    BIAS_RANDOM,
    BIAS_SCALE,
    BIAS_SINUSOIDAL,
    FREQ_CLUSTER,
    FREQ_CONTINUOUS,
    FREQ_DISCRETE,
    N_STAGE,
    N_STAGES,
    TRIG_BRAKE,
    TRIG_GAP,
    TRIG_MESSAGES,
    TRIG_NONE,
    TRIG_THW,
    V_A,
    V_SEQ,
    V_V,
    V_X,
)
from raccon.world.rng import S_ATTACK, rand_u


@nb.njit(cache=True, error_model="numpy", fastmath=FASTMATH)
def window_open(action: float, freq: float, start: float, end: float, period: float,
                duration: float, t: float, v2v_period_s: float) -> bool:
    """Is an attack's window open at ``t``? Discrete windows last one V2V period."""
    if action == ACT_NONE or t < start or t >= end:
        return False
    if freq == FREQ_CONTINUOUS:
        return True
    phase = (t - start) % period
    if freq == FREQ_CLUSTER:
        return phase < duration
    return phase < max(duration, v2v_period_s)


@nb.njit(cache=True, error_model="numpy", fastmath=FASTMATH)
def window_series(A: np.ndarray, b: int, n_steps: int, dt: float, v2v_period_s: float
                  ) -> np.ndarray:
    """The attack-window indicator of scenario ``b`` at every control step (after a run,
    the rows hold the windows triggered stages really had)."""
    out = np.zeros(n_steps, np.bool_)
    for k in range(n_steps):
        out[k] = attack_window(A, b, k * dt, v2v_period_s)
    return out


@nb.njit(cache=True, error_model="numpy", fastmath=FASTMATH, inline="always")
def stage_window(A: np.ndarray, b: int, o: int, t: float, v2v_period_s: float) -> bool:
    """:func:`window_open` for the stage of scenario ``b``'s attack at offset ``o``."""
    return window_open(A[b, o + A_ACTION], A[b, o + A_FREQ], A[b, o + A_START],
                       A[b, o + A_END], A[b, o + A_PERIOD], A[b, o + A_DURATION], t,
                       v2v_period_s)


@nb.njit(cache=True, error_model="numpy", fastmath=FASTMATH, inline="always")
def attack_window(A: np.ndarray, b: int, t: float, v2v_period_s: float) -> bool:
    """Is any stage of scenario ``b``'s attack open at ``t``?"""
    for s in range(N_STAGES):
        if stage_window(A, b, s * N_STAGE, t, v2v_period_s):
            return True
    return False


@nb.njit(cache=True, error_model="numpy", fastmath=FASTMATH, inline="always")
def _condition(kind: float, value: float, V: np.ndarray, b: int, ego: int, length: float
               ) -> bool:
    """Does a trigger's condition hold now? It reads what an attacker beside the road sees:
    the preceding vehicle's acceleration and message count, the gap and the ego's speed."""
    if kind == TRIG_BRAKE:
        return V[b, ego - 1, V_A] < -value
    if kind == TRIG_MESSAGES:
        return V[b, ego - 1, V_SEQ] >= value
    gap = V[b, ego - 1, V_X] - V[b, ego, V_X] - length
    if kind == TRIG_GAP:
        return gap < value
    if kind == TRIG_THW:
        v_e = V[b, ego, V_V]
        return v_e >= MIN_SPEED_FOR_THW_MPS and gap < value * v_e
    return False


@nb.njit(cache=True, error_model="numpy", fastmath=FASTMATH, inline="always")
def _triggers(A: np.ndarray, V: np.ndarray, b: int, t: float, ego: int, length: float
              ) -> None:
    """Open and close triggered stages: a start trigger fires once, from ``A_ARM`` on, and
    the window opens then (``hold_s`` later it closes); a stop trigger closes an open window
    for good, from the step after it opened."""
    for s in range(N_STAGES):
        o = s * N_STAGE
        if A[b, o + A_ACTION] == ACT_NONE:
            continue
        if A[b, o + A_TRIG] != TRIG_NONE and A[b, o + A_START] == np.inf:
            if t >= A[b, o + A_ARM] and t < A[b, o + A_END] and _condition(
                    A[b, o + A_TRIG], A[b, o + A_TRIG_V], V, b, ego, length):
                A[b, o + A_START] = t
                A[b, o + A_END] = min(A[b, o + A_END], t + A[b, o + A_HOLD])
        # from the step after the window opened: a condition that already held then does
        # not close it at once
        if (A[b, o + A_STOP] != TRIG_NONE and A[b, o + A_START] < t < A[b, o + A_END]
                and _condition(A[b, o + A_STOP], A[b, o + A_STOP_V], V, b, ego, length)):
            A[b, o + A_END] = t


@nb.njit(cache=True, error_model="numpy", fastmath=FASTMATH, inline="always")
def _message_hit(A: np.ndarray, b: int, o: int, t: float, v2v_period_s: float) -> bool:
    """Does stage ``o`` touch a genuine message sent at ``t``? Discrete: one per period."""
    if A[b, o + A_FREQ] == FREQ_DISCRETE:
        start = A[b, o + A_START]
        if t < start or t >= A[b, o + A_END]:
            return False
        idx = math.floor((t - start) / A[b, o + A_PERIOD])
        if idx > A[b, o + A_DISC_IDX]:
            A[b, o + A_DISC_IDX] = idx
            return True
        return False
    return stage_window(A, b, o, t, v2v_period_s)


@nb.njit(cache=True, error_model="numpy", fastmath=FASTMATH, inline="always")
def forge(A: np.ndarray, b: int, o: int, t: float, key: np.uint64, counter: int, x: float
          ) -> float:
    """The value stage ``o`` puts in place of ``x`` at ``t`` (``t`` counts from its start).

    Additive biases give ``x + bias``; ``floor`` gives ``max(x, b)`` (hides braking harder
    than ``b``: it acts only while the preceding vehicle brakes, so it is timed to its
    manoeuvres); ``scale`` gives ``b * x`` (0 hides every manoeuvre, 2 exaggerates them);
    ``piecewise`` adds the value interpolated between its knots (held before the first and
    after the last).
    """
    kind = A[b, o + A_BIAS]
    tau = t - A[b, o + A_START]
    if kind == BIAS_CONSTANT:
        return x + A[b, o + A_B]
    if kind == BIAS_LINEAR:
        return x + A[b, o + A_B] * tau
    if kind == BIAS_SINUSOIDAL:
        return x + A[b, o + A_B] * math.sin(A[b, o + A_F] * tau)
    if kind == BIAS_RANDOM:
        lo = A[b, o + A_LOW]
        return x + lo + (A[b, o + A_HIGH] - lo) * rand_u(key, S_ATTACK, o, counter)
    if kind == BIAS_FLOOR:
        return max(x, A[b, o + A_B])
    if kind == BIAS_SCALE:
        return x * A[b, o + A_B]
    if kind == BIAS_PIECEWISE:
        n = int(A[b, o + A_NKNOTS])
        kt = o + A_KNOT_T
        kb = o + A_KNOT_B
        if tau <= A[b, kt]:
            return x + A[b, kb]
        for i in range(1, n):
            t1 = A[b, kt + i]
            if tau < t1:
                t0 = A[b, kt + i - 1]
                w = (tau - t0) / (t1 - t0)
                return x + A[b, kb + i - 1] + w * (A[b, kb + i] - A[b, kb + i - 1])
        return x + A[b, kb + n - 1]
    return x
