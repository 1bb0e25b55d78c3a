"""The Message Checker (RACCON v2, beyond the paper): is what a message claims possible, and
does it agree with what the radar measures?

The Comparator judges a message through COMP: it compares the command the message would give
with the command a Predictor expects. Where COMP saturates (a large gap, a lag other than the
training one) both commands are clipped to A_max and a forgery, however absurd, is invisible.
The Message Checker judges the message in its own terms, in the spirit of the plausibility and
consistency checks of ETSI TS 103 759 and of F2MD's detectors:

* **range (friction):** no vehicle accelerates or brakes harder than the road lets its tyres:
  a reported acceleration beyond ``D_max + accel_margin_mps2`` (either sign) is impossible.
* **speed consistency:** over about ``tau_s`` seconds the reported acceleration, integrated,
  must agree with the change of P's speed that the radar filter measures. The statistic is a
  leaky integral of the disagreement, ``e_k = lam * e_{k-1} + dt * a_msg - (v_kf,k -
  v_kf,k-1)`` with ``lam = 1 - dt / tau_s``; a constant bias ``b`` drives it towards
  ``b * tau_s``, so the check sees a bias above ``consistency_mps / tau_s`` whether it comes
  in every message or in four of five (it integrates; no persistence rule to dodge). While
  the radar gives no valid reading the filter dead-reckons on the messages themselves: the
  statistic takes no evidence then and decays, and it does not count the filter's catch-up
  when the radar returns (an honest braking that ended in the blackout would look like a
  forgery); a forgery sent only during a blackout is judged by the range check alone. A new
  radar target (the filter's restart) starts it afresh.

A message that fails either check raises the Comparator's flag (an anomaly; the Mitigator
then drives on the trusted estimate). The statistic and the reason are in the step's output
(``msg_check``: 0 none, 1 range, 2 consistency). A payload no vehicle can send (beyond
+-30 m/s^2, or not a number) is dropped as no message by the step and flagged as range.

The defaults (``tau_s`` 2 s, ``consistency_mps`` 3 m/s) were set from benign drives: behind
the 40 real leaders of CARMA and NGSIM I-80 (lags 0.3 and 0.6 s, radar noise x1 and x2) the
statistic exceeds 3 m/s on at most 0.73 % of steps (NGSIM lane 4, whose recorded
accelerations disagree with its own speed), over the 24 synthetic environments it stays
below 0.74 m/s (lags 0.1-0.6 s, noise x2). A constant bias ``b`` is then flagged after
``-tau_s ln(1 - 3 / (2 b))`` s: never below 1.5 m/s^2, 1.8 s at 2.5, 0.7 s at 5, 0.3 s at 10.

:func:`message_check` is the compiled step; :class:`MessageChecker` holds the settings.
"""

from __future__ import annotations

import numba as nb

from raccon.onboard._params import Params

CHECK_NONE, CHECK_RANGE, CHECK_CONSISTENCY = 0, 1, 2


@nb.njit(cache=True, error_model="numpy", inline="always")
def message_check(s, v2v: float, fresh: bool, radar_ok: bool, v_p_kf: float, epoch: float,
                  d: float, dt: float, margin: float, lam: float, limit: float) -> int:
    """Update row state ``s`` (``msg_e``, ``msg_vp_prev``, ``msg_epoch``: the filter epoch
    and radar validity of the previous step) with this step; the failed check
    (:data:`CHECK_RANGE`, :data:`CHECK_CONSISTENCY`) or :data:`CHECK_NONE`.

    ``epoch`` counts the radar filter's starts and restarts: a new target (or the first one)
    starts the statistic afresh, and so does the radar's return after a blackout (the
    filter's catch-up then is no evidence about the messages)."""
    e = s.msg_e * lam
    if epoch != s.msg_epoch:  # a new target: its messages start with a clean slate
        e = 0.0
    elif fresh and radar_ok and s.msg_radar_prev != 0.0:
        e += dt * v2v - (v_p_kf - s.msg_vp_prev)
    s.msg_e = e
    s.msg_vp_prev = v_p_kf
    s.msg_epoch = epoch
    s.msg_radar_prev = 1.0 if radar_ok else 0.0
    if not fresh:
        return CHECK_NONE
    if abs(v2v) > d + margin:
        return CHECK_RANGE
    if abs(e) > limit:
        return CHECK_CONSISTENCY
    return CHECK_NONE


class MessageChecker(Params):
    """Settings of the message checks (see the module).

    ``accel_margin_mps2``: beyond the road's limit ``D_max`` a reported acceleration may go by
    this much (noise); ``tau_s``: the consistency statistic's memory; ``consistency_mps``: its
    threshold (m/s); ``enabled``: off gives the Comparator alone (the earlier design: an
    absurd payload is then dropped as no message, unflagged).
    """

    def __init__(self, accel_margin_mps2: float = 0.5, tau_s: float = 2.0,
                 consistency_mps: float = 3.0, enabled: bool = True) -> None:
        self.accel_margin_mps2 = accel_margin_mps2
        self.tau_s = tau_s
        self.consistency_mps = consistency_mps
        self.enabled = enabled
