"""The Mitigator (paper Algorithm 2): when to distrust V2V, and what to drive with instead.

1. Enter mitigation when the Comparator flags an anomaly, ``no_comm`` is raised or a sensor
   reading is invalid; the radar switches to F_max.
2. Discard the V2V acceleration; estimate ``a_P`` from the radar with the Kalman filter
   (*deviation*: the paper differences the preceding speed over one step, which with radar
   noise has a standard deviation of several m/s^2).
3. Candidates: the corrected CACC output (COMP on the estimated ``a_P``), the Response
   Estimator's ``a_E^est`` (trusted inputs only), and RACCON's smooth ACC fallback; the
   Plausibility Checker applies the first safe one (:mod:`raccon.onboard.plausibility`).
   Once the radar filter has settled on P (``NOISE_SETTLE_S`` of tracking after a start, a
   new target or a refused reading), no message content reaches the corrected CACC, not
   even one reporting harder braking than the radar shows: an earlier version drove on the
   lower of the two (bounded by ``-D_max``) throughout, and a forger reporting phantom
   braking, or zero-mean noise whose negative half the minimum kept, then cost RACCON as
   much time above 0.75 s as naive CACC (70 of 720 attacked taxonomy runs more than 2
   points above RACCON's own benign run; 1 without it, README). P's real braking reaches
   the ego through the radar and the stopping guard, whose margin assumes no message at all
   (docs/safety.md). Before the filter has settled its estimate of ``a_P`` starts at 0 and
   lags: a drive starts in mitigation (no message yet), and behind a leader braking then the
   filter alone let the ego come 9 cm closer (behind a CARMA leader on snow); there a fresh
   message's harder braking is still believed, down to ``-D_max``
   (:func:`trusted_accel_p`). While the radar is blind the filter's dead reckoning takes
   such a message too (:func:`raccon.onboard.features.features_step`).
4. Leave mitigation only after ``hold_s`` seconds without an alarm and ``clean_messages``
   fresh messages in a row that the Comparator accepts (no flapping).
5. A radar that has given no valid reading for ``sensor_fault_s`` seconds makes the ego
   decelerate at ``sensor_fault_decel_mps2`` at least until it recovers (*addition*: the filter
   can bridge a short outage, not a long one).

The smooth ACC fallback ramps the time gap from 0.55 s to 1.2 s (and fades in the paper's
``-K_a D_P`` term) over ``ramp_s`` seconds, with a bounded rise of the command (jerk), instead
of the literal switch to the paper's ACC law, which at a CACC gap asks for about -70 m/s^2 at
25 m/s; the literal switch is the ``degrade_acc`` baseline (``Mitigator(degrade=True)``).
The bound (``max_jerk_mps3``) holds for the fallbacks (the Response Estimator and the smooth
ACC), not for the corrected CACC, which follows P as CACC does: an earlier version bounded
every command in mitigation, and the ego then fell behind each of P's accelerations and
caught up later. Measured over the built-in suites in all 24 environments (3-minute
drives, one bundle): attacked runs more than 2 points above RACCON's own benign run in time
above 0.75 s 260 -> 8 of 1,944, and the jerk RMS fell there (mean 1.89 -> 1.76 m/s^3, p95
4.01 -> 3.36; README); in the other suites it rose by 1-4 % (behind NGSIM leaders single
runs by up to 1 m/s^3). The paper's design (``raccon_paper``) shares this step.
"""

from __future__ import annotations

import numba as nb

from raccon.onboard._params import Params
from raccon.world.control import A_MAX_MPS2, K_A, T_GAP_ACC_S, T_GAP_CACC_S, comp_law

#: how much less braking than commanded the ego's fault braking may achieve at first (m/s^2,
#: for its actuator's lag): the carried own speed falls at least at the command less this
FAULT_BRAKE_SHORTFALL_MPS2 = 0.5

MODE_NORMAL = 0
MODE_MITIGATION = 1
#: what the command came from (the Data Collector's ``choice`` column)
CHOICES = ("cacc", "corrected_cacc", "response_estimator", "acc", "emergency_brake")
CHOICE_CACC, CHOICE_CORRECTED, CHOICE_ESTIMATOR, CHOICE_ACC, CHOICE_BRAKE = range(5)


@nb.njit(cache=True, error_model="numpy", inline="always")
def mode_step(s, alarm: bool, msg_new: bool, dt: float, hold_s: float,
              clean_messages: float) -> bool:
    """Enter mitigation on an alarm; leave after ``hold_s`` and ``clean_messages``; returns
    whether row state ``s`` is in mitigation this step."""
    if alarm:
        s.since_alarm_s = 0.0
        s.clean = 0.0
        if s.mode == 0.0:
            s.entries += 1.0
        s.mode = 1.0
    else:
        s.since_alarm_s += dt
        if msg_new:
            s.clean += 1.0
        if s.mode == 1.0 and s.since_alarm_s >= hold_s and s.clean >= clean_messages:
            s.mode = 0.0
    return s.mode == 1.0


@nb.njit(cache=True, error_model="numpy", inline="always")
def smooth_acc(v_p: float, v_e: float, gap: float, d: float, ramp: float) -> float:
    """ACC with the time gap ramped by ``ramp`` in [0, 1] from T_gap^C to T_gap^A (and the
    paper's ``-K_a D_P`` term faded in)."""
    return comp_law(0.0, v_p, v_e, gap, d, d, T_GAP_CACC_S + (T_GAP_ACC_S - T_GAP_CACC_S) * ramp,
                    -ramp * K_A * d)


@nb.njit(cache=True, error_model="numpy", inline="always")
def trusted_accel_p(a_p_kf: float, v2v: float, fresh: bool, d: float, settled: bool) -> float:
    """The preceding acceleration the corrected CACC drives on: the filter's; until the
    filter has ``settled``, a fresh V2V value that reports harder braking, never below the
    road's limit ``-d``."""
    if fresh and not settled and v2v < a_p_kf:
        return min(a_p_kf, max(v2v, -d))
    return a_p_kf


@nb.njit(cache=True, error_model="numpy", inline="always")
def literal_acc(v_p: float, v_e: float, gap: float, d: float) -> float:
    """The paper's ACC law, as degrade-to-ACC switches to it."""
    return comp_law(0.0, v_p, v_e, gap, d, d, T_GAP_ACC_S, -K_A * d)


@nb.njit(cache=True, error_model="numpy", inline="always")
def limit_estimate(est: float, d: float) -> float:
    return min(max(est, -d), A_MAX_MPS2)


class Mitigator(Params):
    """Mode logic and fallback settings (``degrade=True``: the literal switch to ACC;
    ``max_jerk_mps3``: the fallbacks' bounded rise)."""

    def __init__(self, hold_s: float = 1.0, clean_messages: int = 5, ramp_s: float = 6.0,
                 max_jerk_mps3: float = 5.0, sensor_fault_s: float = 0.5,
                 sensor_fault_decel_mps2: float = 2.0, degrade: bool = False) -> None:
        self.hold_s = hold_s
        self.clean_messages = clean_messages
        self.ramp_s = ramp_s
        self.max_jerk_mps3 = max_jerk_mps3
        self.sensor_fault_s = sensor_fault_s
        self.sensor_fault_decel_mps2 = sensor_fault_decel_mps2
        self.degrade = degrade

    def __repr__(self) -> str:
        return (f"Mitigator(hold_s={self.hold_s}, clean_messages={self.clean_messages}, "
                f"ramp_s={self.ramp_s}, max_jerk_mps3={self.max_jerk_mps3}, "
                f"degrade={self.degrade})")
