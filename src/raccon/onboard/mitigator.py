"""Comparator, Mitigator (Response Estimator + Plausibility Checker) and the fallback to ACC.

Algorithm 2 of the paper, as built here (deviations are marked):

1. Enter mitigation when the Comparator flags an anomaly or ``no_comm`` is raised; switch
   the radar to F_max.
2. Discard the V2V acceleration; estimate ``a_P`` from the radar with the Kalman filter
   (*deviation*: the paper differences the preceding speed over one step, which with radar
   noise has a standard deviation of several m/s^2).
3. Candidates: the corrected CACC output (the CACC law on the estimated ``a_P``), the
   Response Estimator's ``a_E^est`` (trusted inputs only), and RACCON's smooth ACC fallback.
4. Plausibility Checker: ``GetTGap`` is the time headway after a horizon ``h`` (0.3 s, about
   the actuator lag: the time before the next decision can act) if the preceding vehicle
   brakes at its maximum deceleration from now on and the ego applies the candidate
   (*definition*: the paper leaves ``GetTGap`` unspecified). The first candidate, in the order
   above (most efficient first), whose worst-case headway is at least ``T_gap^C`` is applied;
   the ACC fallback is checked like the others; when none is safe the ego brakes at its
   maximum (*addition*: in a benign emergency stop the filtered estimate lags the real
   braking, and a choice among three mild commands collided where naive CACC did not).
   The corrected CACC uses the lower of the filtered ``a_P`` and a fresh V2V value (*addition*:
   a V2V message may be trusted when it reports harder braking than the radar shows; an
   attacker gains only an efficiency loss from that).
5. Leave mitigation only after ``hold_s`` seconds without an anomaly or ``no_comm`` and
   ``clean_messages`` fresh messages in a row that the Comparator accepts (no flapping).

The smooth ACC fallback ramps the time gap from 0.55 s to 1.2 s (and fades in the paper's
``-K_a D_P`` term) over ``ramp_s`` seconds, with a bounded rise of the command (jerk), instead
of the literal switch to the paper's ACC law, which at a CACC gap asks for about -70 m/s^2 at
25 m/s; the literal switch is the ``degrade_acc`` baseline.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from raccon.world.control import (
    A_MAX_MPS2,
    G_MIN_M,
    K_A,
    K_G_PER_S2,
    K_V_PER_S,
    T_GAP_ACC_S,
    T_GAP_CACC_S,
)

MODE_NORMAL = 0
MODE_MITIGATION = 1
CHOICE_CACC = 0
CHOICE_CORRECTED = 1
CHOICE_ESTIMATOR = 2
CHOICE_ACC = 3


def _law_np(a_p: np.ndarray, v_p: np.ndarray, v_e: np.ndarray, gap: np.ndarray,
            d_max: np.ndarray, t_gap: float | np.ndarray, acc_term: float | np.ndarray
            ) -> np.ndarray:
    """COMP's gap-control law plus ``acc_term``, with collision avoidance and limits."""
    a = (acc_term + K_A * a_p + K_V_PER_S * (v_p - v_e)
         + K_G_PER_S2 * (gap - v_e * t_gap - G_MIN_M))
    g_safe = 0.1 * v_e + (v_e * v_e - v_p * v_p) / (2.0 * d_max) + G_MIN_M
    a = np.minimum(np.maximum(a, -d_max), A_MAX_MPS2)
    return np.where(gap <= g_safe, -d_max, a)


def cacc_np(a_p: np.ndarray, v_p: np.ndarray, v_e: np.ndarray, gap: np.ndarray,
            d_max: np.ndarray, t_gap: float | np.ndarray = T_GAP_CACC_S) -> np.ndarray:
    """COMP (the paper's CACC law with collision avoidance and limits) in numpy."""
    return _law_np(a_p, v_p, v_e, gap, d_max, t_gap, 0.0)


def acc_np(v_p: np.ndarray, v_e: np.ndarray, gap: np.ndarray, d_max: np.ndarray
           ) -> np.ndarray:
    """The paper's ACC law (literal), with collision avoidance and limits."""
    return _law_np(np.zeros_like(v_p), v_p, v_e, gap, d_max, T_GAP_ACC_S, -K_A * d_max)


def smooth_acc_np(v_p: np.ndarray, v_e: np.ndarray, gap: np.ndarray, d_max: np.ndarray,
                  s: np.ndarray) -> np.ndarray:
    """ACC with the time gap ramped by ``s`` in [0, 1] from T_gap^C to T_gap^A (and the
    paper's ``-K_a D_P`` term faded in)."""
    t_gap = T_GAP_CACC_S + (T_GAP_ACC_S - T_GAP_CACC_S) * s
    return _law_np(np.zeros_like(v_p), v_p, v_e, gap, d_max, t_gap, -s * K_A * d_max)


def worst_case_thw(a_e: np.ndarray, gap: np.ndarray, v_e: np.ndarray, v_p: np.ndarray,
                   d_p_max: np.ndarray, horizon_s: float) -> np.ndarray:
    """``GetTGap``: headway after ``horizon_s`` if P brakes at ``d_p_max`` and E applies ``a_e``.

    Both vehicles stop rather than reverse. The headway uses the ego's speed at the horizon,
    floored at 1 m/s (as the THW metric leaves out slower samples); a negative gap (a
    collision within the horizon) gives a negative headway, over the current speed so that
    the score is monotone in the command.
    """
    h = horizon_s
    t_p = np.minimum(h, v_p / np.maximum(d_p_max, 1e-6))
    dist_p = v_p * t_p - 0.5 * d_p_max * t_p * t_p
    stop_e = np.where(a_e < 0.0, v_e / np.maximum(-a_e, 1e-6), np.inf)
    t_e = np.minimum(h, stop_e)
    dist_e = v_e * t_e + 0.5 * a_e * t_e * t_e
    v_e_h = np.maximum(v_e + a_e * t_e, 0.0)
    gap_h = gap + dist_p - dist_e
    # a negative gap is divided by today's speed, so that harder braking always scores better
    return np.where(gap_h >= 0.0, gap_h / np.maximum(v_e_h, 1.0), gap_h / np.maximum(v_e, 1.0))


def plausibility_check(candidates: np.ndarray, gap: np.ndarray, v_e: np.ndarray,
                       v_p: np.ndarray, d_p_max: np.ndarray, horizon_s: float = 0.3,
                       min_thw_s: float = T_GAP_CACC_S) -> tuple[np.ndarray, np.ndarray]:
    """Choose per row the first safe candidate (columns in order of preference).

    Returns the chosen acceleration and the chosen column. When no candidate is safe, the
    ego brakes at its maximum (column ``n_candidates``): under the worst case, braking harder
    always leaves a longer headway, so that is the most conservative command there is.
    """
    thw = np.stack([worst_case_thw(candidates[:, i], gap, v_e, v_p, d_p_max, horizon_s)
                    for i in range(candidates.shape[1])], axis=1)
    safe = thw >= min_thw_s
    any_safe = safe.any(axis=1)
    first = np.argmax(safe, axis=1)
    rows = np.arange(candidates.shape[0])
    choice = np.where(any_safe, first, candidates.shape[1])
    chosen = np.where(any_safe, candidates[rows, first], -d_p_max)
    return chosen, choice


def stop_margin_m(a_e: np.ndarray, gap: np.ndarray, v_e: np.ndarray, v_p: np.ndarray,
                  d_max: np.ndarray, reaction_s: float) -> np.ndarray:
    """Distance left (m, beyond G_min) if P brakes at ``d_max`` now and the ego applies
    ``a_e`` for ``reaction_s`` (its actuator lag plus a decision step) and then brakes at
    ``d_max``. With a first-order lag ``tau`` this matches the exact stopping distance to
    first order when ``reaction_s >= tau``."""
    t = reaction_s
    t_e = np.where(a_e < 0.0, np.minimum(t, v_e / np.maximum(-a_e, 1e-6)), t)
    dist = v_e * t_e + 0.5 * a_e * t_e * t_e
    v1 = np.maximum(v_e + a_e * t_e, 0.0)
    s_e = dist + v1 * v1 / (2.0 * d_max)
    s_p = v_p * v_p / (2.0 * d_max)
    return gap + s_p - s_e - G_MIN_M


def stopping_guard(cmd: np.ndarray, gap: np.ndarray, v_e: np.ndarray, v_p: np.ndarray,
                   d_max: np.ndarray, reaction_s: float, iters: int = 12) -> np.ndarray:
    """The largest command not above ``cmd`` that keeps :func:`stop_margin_m` >= 0.

    RACCON's last line in every mode (*addition*, beyond the paper): the paper's CACC law,
    closing a large gap at full throttle, can leave no room for the leader's emergency stop
    once the actuator lag is 0.3 s or more; when even full braking does not restore the
    margin, full braking is applied.
    """
    ok = stop_margin_m(cmd, gap, v_e, v_p, d_max, reaction_s) >= 0.0
    if ok.all():
        return cmd
    lo = -d_max.astype(float)
    hi = cmd.astype(float)
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        good = stop_margin_m(mid, gap, v_e, v_p, d_max, reaction_s) >= 0.0
        lo = np.where(good, mid, lo)
        hi = np.where(good, hi, mid)
    return np.where(ok, cmd, lo)


@dataclass
class MitigatorConfig:
    hold_s: float = 1.0
    clean_messages: int = 5
    ramp_s: float = 6.0
    max_jerk_mps3: float = 5.0
    horizon_s: float = 0.3
    guard_extra_s: float = 0.2  # the guard's reaction time is the actuator lag plus this


class ModeTracker:
    """Entry and exit of mitigation mode, with the anti-flapping rule."""

    def __init__(self, batch_size: int, dt_s: float, cfg: MitigatorConfig) -> None:
        self.cfg = cfg
        self.dt_s = dt_s
        self.mode_ = np.zeros(batch_size, np.int8)
        self.since_alarm_s_ = np.full(batch_size, np.inf)
        self.clean_ = np.zeros(batch_size, np.int64)
        self.entries_ = np.zeros(batch_size, np.int64)

    def step(self, alarm: np.ndarray, msg_new: np.ndarray) -> np.ndarray:
        """Update with this step's alarm (anomaly or no_comm); returns the mode."""
        dt = self.dt_s
        self.since_alarm_s_ = np.where(alarm, 0.0, self.since_alarm_s_ + dt)
        self.clean_ = np.where(alarm, 0, self.clean_ + (msg_new & ~alarm))
        entering = alarm & (self.mode_ == MODE_NORMAL)
        self.entries_ += entering
        leaving = ((self.mode_ == MODE_MITIGATION) & (self.since_alarm_s_ >= self.cfg.hold_s)
                   & (self.clean_ >= self.cfg.clean_messages))
        self.mode_ = np.where(alarm, MODE_MITIGATION,
                              np.where(leaving, MODE_NORMAL, self.mode_)).astype(np.int8)
        return self.mode_
