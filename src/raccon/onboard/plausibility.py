"""The Plausibility Checker (paper Algorithm 2): is a candidate command safe to apply?

``GetTGap`` (:func:`worst_case_thw`) is the time headway after a horizon ``h`` (0.3 s, about
the actuator lag: the time before the next decision can act) if the preceding vehicle brakes
at its maximum deceleration from now on and the ego applies the candidate (*definition*: the
paper leaves ``GetTGap`` unspecified). :func:`choose` applies the first candidate, in order of
preference (most efficient first), whose worst-case headway is at least ``T_gap^C``, and
brakes at the maximum when none is (*addition*).

The stopping guard (:func:`stopping_guard`, *addition*, beyond the paper) is RACCON's last
line in every mode: the largest command not above the chosen one that still leaves room to
stop if P made an emergency stop now, the ego holding the command for ``guard_extra_s`` and
then braking at its maximum (what its brakes deliver of it: all of ``D`` but in a car
heavier than its feed-forward believes, whose share is identified on board), through its
actuator's first-order lag (identified on board too, :mod:`raccon.onboard.lag_id`) from the
acceleration it has now; the paper's CACC law, closing a large gap at full throttle,
otherwise collides in such a stop once the lag is 0.3 s or more. Its inputs are the smaller
of the reading (aged to now as if P had braked since the sample) and the filter's estimate;
the speeds can be moved ``noise_sigmas`` nominal noise sigmas further to the unsafe side
(P's down, the ego's up; 0 by default), and the gap is shortened by what the ego's brakes
lose to the fading drag in the stop (:func:`brake_shortfall_m`). The gap's own noise
(0.05-0.1 m) is left to ``G_min``, the metre the guard keeps at the stop: an allowance on it
left CACC no margin at its standstill gap. The induction of docs/safety.md needs a hold of
at least a control period, and the aged inputs already cover the sample's age: without
sensor noise a hold of 0.01 s keeps the whole standstill distance, as 0.2 s does. The hold's
0.2 s (:data:`GUARD_HOLD_S`) is a buffer against the radar's noise, which the default
allowance does not cover (docs/safety.md, with what each setting keeps and costs, and why a
shorter hold with an allowance was not made the default).

The scalar functions are compiled kernels; :class:`PlausibilityChecker` holds the settings
and evaluates them over a batch (the same functions), for tests and analysis.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from raccon.onboard._params import Params
from raccon.world.control import G_MIN_M, T_GAP_CACC_S

#: the stopping guard's hold (s). The induction needs at least a control period; without
#: sensor noise a longer hold keeps nothing more (docs/safety.md, tested), so what it adds
#: is a buffer against the radar's noise, which :data:`GUARD_NOISE_SIGMAS` does not cover
GUARD_HOLD_S = 0.2
#: the guard's noise allowance on the speeds, in nominal sigmas of the radar's speed (times
#: the environment's factor) and of the own speed sensor (0: none; docs/safety.md says what
#: 2 keeps and costs)
GUARD_NOISE_SIGMAS = 0.0


@nb.njit(cache=True, error_model="numpy", inline="always")
def worst_case_thw(a_e: float, gap: float, v_e: float, v_p: float, d_p: float, h: float
                   ) -> float:
    """``GetTGap``: headway (s) after ``h`` s if P brakes at ``d_p`` and E applies ``a_e``.

    Both vehicles stop rather than reverse. The headway uses the ego's speed at the horizon,
    floored at 1 m/s; a negative gap (a collision within the horizon) gives a negative
    headway over today's speed, so that harder braking always scores better.
    """
    t_p = min(h, v_p / max(d_p, 1e-6))
    dist_p = v_p * t_p - 0.5 * d_p * t_p * t_p
    t_e = h if a_e >= 0.0 else min(h, v_e / max(-a_e, 1e-6))
    dist_e = v_e * t_e + 0.5 * a_e * t_e * t_e
    v_h = max(v_e + a_e * t_e, 0.0)
    gap_h = gap + dist_p - dist_e
    if gap_h >= 0.0:
        return gap_h / max(v_h, 1.0)
    return gap_h / max(v_e, 1.0)


@nb.njit(cache=True, error_model="numpy", inline="always")
def choose(c0: float, c1: float, c2: float, gap: float, v_e: float, v_p: float, d: float,
           h: float, min_thw: float) -> tuple[float, int]:
    """The first of three candidates whose worst-case headway is at least ``min_thw``, and
    its column; ``(-d, 3)`` (brake at the maximum) when none is."""
    if worst_case_thw(c0, gap, v_e, v_p, d, h) >= min_thw:
        return c0, 0
    return choose_fallback(c1, c2, gap, v_e, v_p, d, h, min_thw)


@nb.njit(cache=True, error_model="numpy", inline="always")
def choose_fallback(c1: float, c2: float, gap: float, v_e: float, v_p: float, d: float,
                    h: float, min_thw: float) -> tuple[float, int]:
    """:func:`choose` once its first candidate has failed: the on-board step computes the
    other two only then."""
    if worst_case_thw(c1, gap, v_e, v_p, d, h) >= min_thw:
        return c1, 1
    if worst_case_thw(c2, gap, v_e, v_p, d, h) >= min_thw:
        return c2, 2
    return -d, 3


@nb.njit(cache=True, error_model="numpy", inline="always")
def stop_margin_m(c: float, gap: float, v_e: float, v_p: float, d: float, hold_s: float,
                  lag_s: float, a_now: float, share: float = 1.0) -> float:
    """Distance left (m, beyond G_min) if P brakes at ``d`` now, the ego commands ``c`` for
    ``hold_s`` s (until it can react) and then ``-d``, and its actuator follows the commands
    with the first-order lag ``lag_s`` from the acceleration ``a_now`` it has now, its brakes
    delivering ``share`` of a braking command (``share * d`` is written ``d_e`` below). The
    share is 1 but in a car heavier than its feed-forward believes
    (:func:`raccon.onboard.lag_id.brake_share`); a command to accelerate is taken whole,
    which such a car falls short of.

    With ``u`` the command, ``a' = (u - a) / lag``: during the hold ``a(t) = c + (a_now - c)
    e^{-t/lag}``; then ``a`` tends to ``-d`` the same way, and the ego stops when its speed
    reaches 0 (after about ``(v_1 + (a_1 + d) lag) / d`` s, ``v_1``, ``a_1`` at the end of
    the hold; ``d_e`` in place of ``d`` there; a few Newton steps find it). The margin is
    continuous and non-increasing in ``c``, so the guard's answer moves smoothly with the state
    (an acceleration under way is reckoned with, not assumed to hold)."""
    tau = max(lag_s, 1e-3)
    return _margin(c, gap, v_e, v_p, d, hold_s, tau, np.exp(-hold_s / tau), a_now, share)


@nb.njit(cache=True, error_model="numpy", inline="always")
def _margin(c: float, gap: float, v_e: float, v_p: float, d: float, hold_s: float,
            tau: float, k: float, a_now: float, share: float) -> float:
    """:func:`stop_margin_m` with its lag ``tau`` already floored and ``k =
    exp(-hold_s / tau)`` given (the guard evaluates many commands at one lag). The Newton
    steps end once one leaves the stop time as it was (each further step would repeat it,
    so the result is the four steps' to the bit) and reuse its exponential."""
    v0 = max(v_e, 0.0)  # a reading a little below 0 is a standing ego
    c = c if c >= 0.0 else share * c  # a braking command, as the brakes deliver it
    v1 = v0 + c * hold_s + (a_now - c) * tau * (1.0 - k)
    if v1 <= 0.0:  # stopped within the hold: where its speed reaches 0 (bisection)
        lo_t, hi_t = 0.0, hold_s
        for _ in range(30):
            mid = 0.5 * (lo_t + hi_t)
            if v0 + c * mid + (a_now - c) * tau * (1.0 - np.exp(-mid / tau)) > 0.0:
                lo_t = mid
            else:
                hi_t = mid
        t = hi_t
        x = max(v0 * t + 0.5 * c * t * t
                + (a_now - c) * tau * (t - tau * (1.0 - np.exp(-t / tau))), 0.0)
    else:
        x1 = max(v0 * hold_s + 0.5 * c * hold_s * hold_s
                 + (a_now - c) * tau * (hold_s - tau * (1.0 - k)), 0.0)
        de = share * d  # what the ego's brakes deliver
        b = c + (a_now - c) * k + de
        t = max((v1 + b * tau) / de, 0.0)  # the stop, once the lag has settled
        e = np.exp(-t / tau)
        for _ in range(4):  # Newton on v(t) = 0, from there (it stops earlier at low speed)
            slope = -de + b * e
            if not slope < -1e-9:
                break
            t_next = max(t - (v1 - de * t + b * tau * (1.0 - e)) / slope, 0.0)
            if t_next == t:
                break
            t = t_next
            e = np.exp(-t / tau)
        x = x1 + max(v1 * t - 0.5 * de * t * t + b * tau * (t - tau * (1.0 - e)), 0.0)
    return gap + v_p * v_p / (2.0 * d) - x - G_MIN_M


@nb.njit(cache=True, error_model="numpy", inline="always")
def brake_shortfall_m(v_e: float, d: float, lag_s: float, drag_per_kg: float) -> float:
    """Stopping distance (m) the ego's brakes lose to the drag in a stop from ``v_e`` at ``d``.

    The actuator lags forces: braking at ``d`` asks for ``m d`` less the drag, a demand that
    rises as the drag fades with the speed, and the brake force follows it ``lag_s`` late, so
    the ego brakes about ``lag_s x 2 drag_per_kg x v x d`` short of ``d`` (``drag_per_kg`` =
    ``rho C_d A / 2m``, the feed-forward's own). Over the stop (``v = v_e - d t``) that costs
    ``2 drag_per_kg lag_s v_e^3 / (3 d)``: 1.7 m from 35 m/s on snow at a 0.6 s lag, 0.12 m from
    25 m/s on a dry road at 0.35 s (docs/safety.md, A2). (Brakes that deliver less than
    ``d`` are :func:`stop_margin_m`'s ``share``.)"""
    v = max(v_e, 0.0)
    return 2.0 * drag_per_kg * lag_s * v * v * v / (3.0 * max(d, 0.1))


#: the guard's answer is within this share of ``[-d, cmd]`` below the largest safe command
GUARD_TOL_SHARE = 1.0 / 4096.0
#: margins evaluated at most, past the first two: the bracket at least halves every three
#: steps (a bisection when two steps did not halve it), so 36 reach the tolerance; the smooth
#: margin needs 3 to 4 on average
GUARD_MAX_STEPS = 36


@nb.njit(cache=True, error_model="numpy", inline="always")
def stopping_guard(cmd: float, gap: float, v_e: float, v_p: float, d: float, hold_s: float,
                   lag_s: float, a_now: float, share: float = 1.0) -> float:
    """The largest command not above ``cmd`` that keeps :func:`stop_margin_m` >= 0, to
    :data:`GUARD_TOL_SHARE` of ``cmd + d``; full braking when even that does not restore the
    margin. ``share``: the share of a braking command the ego's brakes deliver
    (:func:`stop_margin_m`).

    The margin is continuous and non-increasing in the command (flat where the ego stays
    stopped through the hold whatever it commands), so the answer is bracketed by ``-d``
    (margin >= 0) and ``cmd`` (margin < 0). The Illinois variant of regula falsi narrows the
    bracket (the secant through its ends, the end kept twice in a row halving the other's
    margin; each point a quarter of the tolerance inside the bracket); where two steps did
    not halve the bracket (a flat stretch), the next step bisects it. It ends when the
    bracket is no wider than the tolerance. The answer is the bracket's safe end: its margin
    was evaluated and is >= 0.

    ``a_now`` is the ego's measured acceleration (its noise, 0.05 m/s^2 nominal, is left
    alone: an allowance subtracted from it would shorten the predicted stop): the actuator's
    lag means a command cannot undo at once an acceleration already under way, and the
    margin counts with that.
    """
    a0 = a_now
    tau = max(lag_s, 1e-3)
    k = np.exp(-hold_s / tau)  # the same for every command: once
    m_hi = _margin(cmd, gap, v_e, v_p, d, hold_s, tau, k, a0, share)
    if m_hi >= 0.0:
        return cmd
    m_lo = _margin(-d, gap, v_e, v_p, d, hold_s, tau, k, a0, share)
    if m_lo < 0.0:
        return -d
    lo = -d
    hi = cmd
    tol = (cmd + d) * GUARD_TOL_SHARE
    kept = 0  # the end the last step moved: 1 the safe one, -1 the other
    w_prev = hi - lo  # the bracket's width one and two steps ago
    w_prev2 = 2.0 * w_prev
    for _ in range(GUARD_MAX_STEPS):
        w = hi - lo
        if w <= tol:
            break
        if w > 0.5 * w_prev2:
            x = lo + 0.5 * w
        else:
            x = lo + w * (m_lo / (m_lo - m_hi))
            x = min(max(x, lo + 0.25 * tol), hi - 0.25 * tol)
        w_prev2 = w_prev
        w_prev = w
        m = _margin(x, gap, v_e, v_p, d, hold_s, tau, k, a0, share)
        if m >= 0.0:
            lo = x
            m_lo = m
            if kept == 1:
                m_hi *= 0.5
            kept = 1
        else:
            hi = x
            m_hi = m
            if kept == -1:
                m_lo *= 0.5
            kept = -1
    return lo


@nb.njit(cache=True, error_model="numpy")
def _batch_thw(a, gap, v_e, v_p, d, h):
    out = np.empty(a.shape[0])
    for i in range(a.shape[0]):
        out[i] = worst_case_thw(a[i], gap[i], v_e[i], v_p[i], d[i], h)
    return out


@nb.njit(cache=True, error_model="numpy")
def _batch_choose(c, gap, v_e, v_p, d, h, min_thw):
    chosen = np.empty(c.shape[0])
    col = np.empty(c.shape[0], np.int64)
    for i in range(c.shape[0]):
        chosen[i], col[i] = choose(c[i, 0], c[i, 1], c[i, 2], gap[i], v_e[i], v_p[i], d[i],
                                   h, min_thw)
    return chosen, col


@nb.njit(cache=True, error_model="numpy")
def _batch_guard(cmd, gap, v_e, v_p, d, hold, lag, a_now, drag, share):
    out = np.empty(cmd.shape[0])
    margin = np.empty(cmd.shape[0])
    for i in range(cmd.shape[0]):
        g = gap[i] - brake_shortfall_m(v_e[i], d[i], lag, drag)  # as the on-board step
        out[i] = stopping_guard(cmd[i], g, v_e[i], v_p[i], d[i], hold, lag, a_now[i], share)
        margin[i] = stop_margin_m(out[i], g, v_e[i], v_p[i], d[i], hold, lag, a_now[i], share)
    return out, margin


def _arrays(*xs: np.ndarray | float) -> list[np.ndarray]:
    return [np.ascontiguousarray(x, np.float64) for x in np.broadcast_arrays(
        *[np.atleast_1d(np.asarray(x, np.float64)) for x in xs])]


class PlausibilityChecker(Params):
    """Settings of the check and the guard; the batch methods run the compiled kernels.

    ``horizon_s``: the ``GetTGap`` horizon; ``min_thw_s``: the headway a candidate must keep;
    ``guard_extra_s``: how long the stopping guard takes a command to hold before the ego
    can brake (beyond the actuator lag, which the guard models itself; at least the control
    period, which the runtime checks); ``noise_sigmas``: the guard's speed inputs are moved
    this many nominal noise sigmas to the unsafe side (P's speed down, the own speed up);
    ``guard_enabled``: off leaves the candidate check alone (the paper's design, which has no
    stopping guard).
    """

    def __init__(self, horizon_s: float = 0.3, min_thw_s: float = T_GAP_CACC_S,
                 guard_extra_s: float = GUARD_HOLD_S, noise_sigmas: float = GUARD_NOISE_SIGMAS,
                 guard_enabled: bool = True) -> None:
        self.horizon_s = horizon_s
        self.min_thw_s = min_thw_s
        self.guard_extra_s = guard_extra_s
        self.noise_sigmas = noise_sigmas
        self.guard_enabled = guard_enabled

    def worst_case_thw(self, a_e: np.ndarray, gap_m: np.ndarray, speed_e_mps: np.ndarray,
                       speed_p_mps: np.ndarray, d_max_mps2: np.ndarray | float) -> np.ndarray:
        a, gap, ve, vp, d = _arrays(a_e, gap_m, speed_e_mps, speed_p_mps, d_max_mps2)
        return np.asarray(_batch_thw(a, gap, ve, vp, d, self.horizon_s))

    def choose(self, candidates: np.ndarray, gap_m: np.ndarray, speed_e_mps: np.ndarray,
               speed_p_mps: np.ndarray, d_max_mps2: np.ndarray | float
               ) -> tuple[np.ndarray, np.ndarray]:
        """Per row, the first safe candidate of (B, 3) and its column (3: full braking)."""
        cands = np.ascontiguousarray(candidates, np.float64)
        gap, ve, vp, d = _arrays(gap_m, speed_e_mps, speed_p_mps, d_max_mps2)
        if cands.ndim != 2 or cands.shape[1] != 3 or cands.shape[0] != gap.shape[0]:
            raise ValueError(f"candidates must be (B, 3) for B = {gap.shape[0]}, "
                             f"got {cands.shape}")
        chosen, col = _batch_choose(cands, gap, ve, vp, d, self.horizon_s, self.min_thw_s)
        return np.asarray(chosen), np.asarray(col)

    def guard(self, cmd: np.ndarray, gap_m: np.ndarray, speed_e_mps: np.ndarray,
              speed_p_mps: np.ndarray, d_max_mps2: np.ndarray | float, lag_s: float,
              accel_e_mps2: np.ndarray | float | None = None, drag_per_kg: float = 0.0,
              brake_share: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """The guarded commands and the stopping margin (m) they leave; ``accel_e_mps2`` is
        the ego's measured acceleration now (by default: the command, as if the actuator
        were there already); ``drag_per_kg`` (``rho C_d A / 2m``) takes the brakes' shortfall
        to the drag (:func:`brake_shortfall_m`) off the gap, and ``brake_share`` is the share
        of ``d`` the ego's brakes deliver (:func:`raccon.onboard.lag_id.brake_share`), as
        the on-board step does (0 and 1: none)."""
        if not 0.0 < brake_share <= 1.0:
            raise ValueError(f"PlausibilityChecker.guard brake_share: got {brake_share}; "
                             "expected within (0, 1]")
        c, gap, ve, vp, d = _arrays(cmd, gap_m, speed_e_mps, speed_p_mps, d_max_mps2)
        if accel_e_mps2 is None:
            a = c
        else:
            a = _arrays(accel_e_mps2, c)[0]
        out, margin = _batch_guard(c, gap, ve, vp, d, self.guard_extra_s, lag_s, a,
                                   float(drag_per_kg), float(brake_share))
        return np.asarray(out), np.asarray(margin)
