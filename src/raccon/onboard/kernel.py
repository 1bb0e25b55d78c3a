"""The on-board step (Algorithm 1), compiled: the components' kernels, composed once.

Per row and control step: the sensors are checked (:func:`~raccon.onboard.features.
sanitize_sensors`), the feature kernel advances the radar filter
(:func:`~raccon.onboard.features.features_step`), COMP computes ``a_E^C`` on the received
message (:func:`raccon.world.control.comp_law`), the Predictor's network gives ``a_E^pred``
(:func:`~raccon.onboard.mlp.mlp_forward`), the Comparator flags
(:func:`~raccon.onboard.comparator.comparator_step`), and so does the Message Checker when a
message is impossible or disagrees with the radar
(:func:`~raccon.onboard.message_checks.message_check`), the Mitigator's mode logic and candidates
decide (:mod:`raccon.onboard.mitigator`), and the Plausibility Checker chooses and guards
(:mod:`raccon.onboard.plausibility`).

State has names: one record per row (:data:`STATE_DTYPE`), one configuration record
(:data:`CONFIG_DTYPE`) and one output record per row (:data:`OUT_DTYPE`), so a reader sees
``s.gap_kf_m``, not ``S[b, 0]``. :func:`onboard_step` runs the whole step with the Predictor
and Response Estimator compiled in; :func:`features_kernel` and :func:`decide_kernel` are the
same step cut in two, for a Predictor the compiler cannot run (an experiment's own model),
which is then called from Python in between.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from raccon.onboard.comparator import comparator_step
from raccon.onboard.features import (
    ACCEL_ABS_MAX_MPS2,
    FEATURE_FIELDS,
    HISTORY_STEPS,
    NOISE_SETTLE_S,
    features_step,
    sanitize_sensors,
)
from raccon.onboard.lag_id import N_LAG, lag_identify
from raccon.onboard.message_checks import CHECK_NONE, CHECK_RANGE, message_check
from raccon.onboard.mitigator import (
    CHOICE_ACC,
    CHOICE_CACC,
    FAULT_BRAKE_SHORTFALL_MPS2,
    limit_estimate,
    literal_acc,
    mode_step,
    smooth_acc,
    trusted_accel_p,
)
from raccon.onboard.mlp import mlp_forward
from raccon.onboard.plausibility import (
    brake_shortfall_m,
    choose_fallback,
    stopping_guard,
    worst_case_thw,
)
from raccon.world.borrow import borrow
from raccon.world.control import T_GAP_CACC_S, comp_law
from raccon.world.layout import (
    O_AE,
    O_D_MAX,
    O_GAP,
    O_MSG_NEW,
    O_NO_COMM,
    O_RADAR_NEW,
    O_V2V_A,
    O_VE,
    O_VP,
)

#: one record per row: the feature pipeline's, the Comparator's and the Mitigator's state,
#: the step's sanitized inputs (``in_*``: what the step used; the split step reads them, the
#: Data Collector logs them), and counters
STATE_DTYPE = np.dtype([
    *FEATURE_FIELDS,
    ("threshold", "f8"), ("run", "f8"), ("noise_ref", "f8"), ("jerk_ref", "f8"),  # Comparator
    ("mode", "f8"), ("since_alarm_s", "f8"), ("clean", "f8"), ("entries", "f8"),  # Mitigator
    ("ramp", "f8"), ("prev_cmd", "f8"), ("radar_fault_s", "f8"), ("d_valid_mps2", "f8"),
    ("since_msg_s", "f8"), ("msg_gap_s", "f8"),  # message arrivals (local clock)
    ("msg_e", "f8"), ("msg_vp_prev", "f8"), ("msg_epoch", "f8"),  # Message Checker
    ("msg_radar_prev", "f8"),
    ("lag_a", "f8", (N_LAG,)), ("lag_j", "f8", (N_LAG,)), ("lag_n_s", "f8"),  # lag bank
    ("lag_est_s", "f8"), ("lag_gain", "f8"), ("lag_share", "f8"), ("lag_r2", "f8"),
    ("lag_used_s", "f8"), ("lag_started", "f8"), ("lag_run", "f8"),
    ("lag_sxx", "f8", (N_LAG,)), ("lag_sxy", "f8", (N_LAG,)), ("lag_sx", "f8", (N_LAG,)),
    ("lag_sy", "f8"), ("lag_syy", "f8"), ("lag_sn", "f8"),
    ("allow_vp_mps", "f8"),  # the guard's noise allowance on P's speed
    ("in_bad_msg", "f8"),
    ("in_gap_m", "f8"), ("in_speed_p_mps", "f8"), ("in_speed_e_mps", "f8"),
    ("in_accel_e_mps2", "f8"), ("in_v2v_mps2", "f8"), ("in_d_mps2", "f8"),
    ("in_radar_new", "f8"), ("in_no_comm", "f8"), ("in_fault", "f8"),
    ("anomaly_steps", "f8"), ("mitigation_steps", "f8"), ("sensor_fault_steps", "f8"),
], align=True)

#: the runtime's settings, one record
CONFIG_DTYPE = np.dtype([
    ("dt_s", "f8"), ("persistence", "f8"), ("noise_max", "f8"), ("jerk_gain", "f8"),
    ("allowance_max", "f8"),
    ("hold_s", "f8"),
    ("clean_messages", "f8"),
    ("ramp_s", "f8"), ("max_jerk_mps3", "f8"), ("horizon_s", "f8"), ("min_thw_s", "f8"),
    ("lag_s", "f8"), ("guard_hold_s", "f8"), ("sensor_fault_s", "f8"),
    ("sensor_fault_decel_mps2", "f8"),
    ("pred_trusted", "f8"), ("pred_v2v", "f8"), ("est_v2v", "f8"), ("degrade", "f8"),
    ("msg_enabled", "f8"), ("msg_margin", "f8"), ("msg_lam", "f8"), ("msg_limit", "f8"),
    ("lag_alpha", "f8", (N_LAG,)), ("lag_enabled", "f8"), ("lag_lam", "f8"),
    ("lag_min_s", "f8"), ("lag_margin_s", "f8"), ("drive_accel_mps2", "f8"),
    ("power_per_kg", "f8"), ("drag_per_kg", "f8"), ("rolling_mps2", "f8"),
    ("allow_ve_mps", "f8"), ("guard_enabled", "f8"),
    ("hist_pos", "i8"),
], align=True)

#: one record per row: what the step decided
OUT_DTYPE = np.dtype([
    ("cmd_mps2", "f8"), ("flag", "f8"), ("no_comm", "f8"), ("mode", "f8"), ("choice", "f8"),
    ("pred_mps2", "f8"), ("comp_mps2", "f8"), ("sensor_fault", "f8"), ("msg_check", "f8"),
], align=True)

#: the road limit assumed until a valid one is observed (m/s^2)
D_FALLBACK_MPS2 = 4.0
#: the radar and the own speed both in fault this long (s): brake at the road's limit
BLIND_S = 0.05
#: the guard ages a radar sample by at most this much (s; beyond it the reading is stale,
#: a sensor fault that the fault braking answers)
RADAR_AGE_CAP_S = 0.25
_EMPTY = np.zeros(0)


@nb.njit(cache=True, error_model="numpy", inline="always")
def _sense(obs: np.ndarray, b: int, s, c, G: np.ndarray, H: np.ndarray,
           pos: int, xt: np.ndarray, xp: np.ndarray) -> None:
    """Inputs checked, features advanced; the sanitized inputs left in ``s.in_*``."""
    v2v = obs[b, O_V2V_A]
    # a payload no vehicle can produce is no message: like a non-finite one, it raises no_comm
    bad_v2v = not (np.isfinite(v2v) and abs(v2v) <= ACCEL_ABS_MAX_MPS2)
    if bad_v2v:
        v2v = 0.0
    d = obs[b, O_D_MAX]
    if np.isfinite(d) and 0.5 <= d <= 15.0:
        s.d_valid_mps2 = d
    elif s.d_valid_mps2 > 0.0:
        d = s.d_valid_mps2
    else:
        d = D_FALLBACK_MPS2
    radar_new = obs[b, O_RADAR_NEW] > 0.5
    # the ego's own-speed fault braking (below) is commanded: its speed falls at least about
    # so (0.5 m/s^2 less, for the actuator's lag: a carried speed too high is the safe error)
    cap = np.inf
    if s.own_fault_s >= c.sensor_fault_s:
        cap = -min(c.sensor_fault_decel_mps2, d) + FAULT_BRAKE_SHORTFALL_MPS2
    gap, v_p, v_e, a_e, radar_ok, own_ok = sanitize_sensors(
        s, obs[b, O_GAP], obs[b, O_VP], obs[b, O_VE], obs[b, O_AE], radar_new, c.dt_s, cap)
    radar_new = radar_new and radar_ok
    no_comm = obs[b, O_NO_COMM] > 0.5 or bad_v2v
    # a message was held but no vehicle can report what it says: dropped, and an anomaly
    s.in_bad_msg = 1.0 if (bad_v2v and obs[b, O_NO_COMM] <= 0.5) else 0.0
    s.radar_fault_s = 0.0 if radar_ok else s.radar_fault_s + c.dt_s
    # message arrivals on the local clock: a new message's braking may have begun as early
    # as the arrival of the one before (which did not report it)
    onset = 0.0  # only a new message is new information (a held one was back-dated once)
    if obs[b, O_MSG_NEW] > 0.5:
        s.msg_gap_s = s.since_msg_s + c.dt_s
        s.since_msg_s = 0.0
        onset = s.msg_gap_s
    else:
        s.since_msg_s += c.dt_s
    features_step(s, G[b], H, pos, b, gap, v_p, v_e, a_e, v2v, radar_new, radar_ok,
                  not no_comm, d, c.dt_s, xt, xp, onset)
    s.in_gap_m = gap
    s.in_speed_p_mps = v_p
    s.in_speed_e_mps = v_e
    s.in_accel_e_mps2 = a_e
    s.in_radar_new = 1.0 if radar_new else 0.0
    s.in_v2v_mps2 = v2v
    s.in_d_mps2 = d
    s.in_no_comm = 1.0 if no_comm else 0.0
    s.in_fault = 0.0 if (radar_ok and own_ok) else 1.0


@nb.njit(cache=True, error_model="numpy", inline="always")
def _decide(obs: np.ndarray, b: int, s, c, o, pred: float, xt: np.ndarray,
            em: np.ndarray, est_given: float, have_est: bool, hb: np.ndarray) -> None:
    """Comparator, Mitigator and Plausibility Checker for row ``b``; writes ``o``."""
    gap = s.in_gap_m
    v_p = s.in_speed_p_mps
    v_e = s.in_speed_e_mps
    v2v = s.in_v2v_mps2
    d = s.in_d_mps2
    no_comm = s.in_no_comm > 0.5
    fault = s.in_fault > 0.5
    a_c = comp_law(v2v, v_p, v_e, gap, d, d, T_GAP_CACC_S, 0.0)
    if c.pred_v2v != 0.0:
        pred = comp_law(pred, v_p, v_e, gap, d, d, T_GAP_CACC_S, 0.0)
    # a Predictor that gives no number cannot vouch for the message: an alarm, not a pass
    blind = not np.isfinite(pred)
    settled = s.settle_s >= NOISE_SETTLE_S  # the radar filter has tracked P long enough
    # the manoeuvre allowance reads P's jerk as the radar filter sees it (features 2 and 3:
    # its acceleration estimate now and HISTORY_JERK_STEPS ago), once the filter has settled
    change = xt[2] - xt[3] if settled else 0.0
    anomalous = comparator_step(s, a_c, pred, c.persistence, c.noise_max, c.jerk_gain,
                                c.allowance_max, change)
    check = CHECK_NONE
    if c.msg_enabled != 0.0:  # the message in its own terms: possible, and as the radar saw
        check = message_check(s, v2v, not no_comm, s.radar_fault_s == 0.0, s.speed_p_kf_mps,
                              s.kf_epoch, d, c.dt_s, c.msg_margin, c.msg_lam, c.msg_limit)
        if s.in_bad_msg != 0.0:
            check = CHECK_RANGE
    flag = (anomalous or blind or check != CHECK_NONE) and (not no_comm or check != CHECK_NONE)
    alarm = flag or no_comm or fault or blind
    mit = mode_step(s, alarm, obs[b, O_MSG_NEW] > 0.5, c.dt_s, c.hold_s, c.clean_messages)
    cmd = a_c
    choice = CHOICE_CACC
    if c.degrade != 0.0:
        if mit:
            cmd = literal_acc(v_p, v_e, gap, d)
            choice = CHOICE_ACC
    else:
        step = c.dt_s / c.ramp_s
        s.ramp = min(1.0, s.ramp + step) if mit else max(0.0, s.ramp - step)
        if mit:
            g_kf = s.gap_kf_m
            vp_kf = s.speed_p_kf_mps
            a_p = trusted_accel_p(s.accel_p_kf_mps2, v2v, not no_comm, d, settled)
            c0 = comp_law(a_p, vp_kf, v_e, g_kf, d, d, T_GAP_CACC_S, 0.0)
            if worst_case_thw(c0, g_kf, v_e, vp_kf, d, c.horizon_s) >= c.min_thw_s:
                chosen, col = c0, 0  # choose()'s first pick: the others are not needed
            else:
                est = est_given if have_est else mlp_forward(em, xt, hb)
                if c.est_v2v != 0.0:
                    est = comp_law(est, vp_kf, v_e, g_kf, d, d, T_GAP_CACC_S, 0.0)
                c1 = limit_estimate(est, d) if np.isfinite(est) else -d
                c2 = smooth_acc(vp_kf, v_e, g_kf, d, s.ramp)
                chosen, col = choose_fallback(c1, c2, g_kf, v_e, vp_kf, d, c.horizon_s,
                                              c.min_thw_s)
            # the fallbacks' rise is bounded; the corrected CACC follows P as CACC does
            cmd = chosen if col == 0 else min(chosen, s.prev_cmd + c.max_jerk_mps3 * c.dt_s)
            choice = col + 1
        lag = c.lag_s
        share = 1.0  # the share of a braking command the brakes deliver
        s.lag_used_s = lag if c.guard_enabled != 0.0 else 0.0  # 0: no guard ran
        if c.lag_enabled != 0.0 and c.guard_enabled != 0.0:  # the own lag, identified from
            # the last command's response (for the guard: without one, nothing uses it)
            res = c.drag_per_kg * v_e * v_e + c.rolling_mps2
            drive = min(c.drive_accel_mps2, c.power_per_kg / max(v_e, 1.0)) - res
            lag = lag_identify(s, c.lag_alpha, s.prev_cmd, s.in_accel_e_mps2, v_e,
                               s.own_fault_s == 0.0, d, drive, res, c.lag_lam, c.dt_s,
                               c.lag_s, c.lag_min_s, c.lag_margin_s)
            share = s.lag_share
        # the radar's last sample is up to a period old: P may have braked at d since (a
        # refused reading is already the filter's estimate of now: not aged again)
        age = min(s.radar_age_s, RADAR_AGE_CAP_S) if s.radar_fault_s == 0.0 else 0.0
        vp_now = max(v_p - d * age, 0.0)
        gap_now = gap + (v_p + vp_now) * 0.5 * age - v_e * age
        if c.guard_enabled != 0.0:
            v_g = v_e + c.allow_ve_mps
            short = brake_shortfall_m(v_g, d, lag, c.drag_per_kg)  # the brakes' lag on drag
            cmd = stopping_guard(cmd, min(gap_now, s.gap_kf_m) - short, v_g,
                                 max(min(vp_now, s.speed_p_kf_mps) - s.allow_vp_mps, 0.0),
                                 d, c.guard_hold_s, lag, s.in_accel_e_mps2, share)
    if s.radar_fault_s >= c.sensor_fault_s or s.own_fault_s >= c.sensor_fault_s:
        cmd = min(cmd, -min(c.sensor_fault_decel_mps2, d))
    if s.speed_doubt != 0.0:  # own speed not known: no acceleration on a guess
        cmd = min(cmd, 0.0)
    if s.radar_fault_s >= BLIND_S and s.own_fault_s >= BLIND_S:
        cmd = -d  # neither the gap nor the own speed is known: every input is a guess
    if not np.isfinite(cmd):
        cmd = -d
    s.fast = 1.0 if mit else 0.0
    s.prev_cmd = cmd
    if flag:
        s.anomaly_steps += 1.0
    if mit:
        s.mitigation_steps += 1.0
    if fault:
        s.sensor_fault_steps += 1.0
    o.cmd_mps2 = cmd
    o.flag = 1.0 if flag else 0.0
    o.no_comm = 1.0 if no_comm else 0.0
    o.mode = s.mode
    o.choice = choice
    o.pred_mps2 = pred
    o.comp_mps2 = a_c
    o.sensor_fault = 1.0 if fault else 0.0
    o.msg_check = check


@nb.njit(cache=True, error_model="numpy", inline="always")
def _next_pos(c) -> int:
    pos = (c.hist_pos + 1) % HISTORY_STEPS
    c.hist_pos = pos
    return pos


@nb.njit(cache=True, error_model="numpy")
def onboard_step(obs: np.ndarray, S: np.ndarray, C: np.ndarray, G: np.ndarray, H: np.ndarray,
                 pm: np.ndarray, em: np.ndarray, OUT: np.ndarray, XT: np.ndarray,
                 XP: np.ndarray, HB: np.ndarray) -> None:
    """One control step for every row, with both networks compiled in.

    ``obs`` (B, N_O) observations; ``S`` (B,) state records; ``C`` (1,) configuration; ``G``
    (B, N_GAINS) filter gains; ``H`` (HISTORY_STEPS, B) filtered-acceleration ring; ``pm``/``em``
    the packed Predictor and Response Estimator; ``OUT`` (B,) output records; ``XT``/``XP``
    (B, N_TRUSTED)/(B, N_PAPER) the features (left as the step computed them); ``HB`` the
    networks' hidden-layer scratch (:func:`~raccon.onboard.mlp.hidden_width`). The arrays
    are borrowed (:mod:`raccon.world.borrow`): the rows' views and the inlined components
    are not reference-counted.
    """
    obs, S, C, G, H = borrow(obs), borrow(S), borrow(C), borrow(G), borrow(H)
    pm, em, OUT, XT, XP, HB = (borrow(pm), borrow(em), borrow(OUT), borrow(XT), borrow(XP),
                               borrow(HB))
    c = C[0]
    pos = _next_pos(c)
    for b in range(obs.shape[0]):
        s = S[b]
        xt = XT[b]
        xp = XP[b]
        _sense(obs, b, s, c, G, H, pos, xt, xp)
        pred = mlp_forward(pm, xt, HB) if c.pred_trusted != 0.0 else mlp_forward(pm, xp, HB)
        _decide(obs, b, s, c, OUT[b], pred, xt, em, 0.0, False, HB)


@nb.njit(cache=True, error_model="numpy")
def features_kernel(obs: np.ndarray, S: np.ndarray, C: np.ndarray, G: np.ndarray,
                    H: np.ndarray, XT: np.ndarray, XP: np.ndarray) -> None:
    """The first half of :func:`onboard_step`: features of every row into ``XT``/``XP``."""
    obs, S, C, G, H, XT, XP = (borrow(obs), borrow(S), borrow(C), borrow(G), borrow(H),
                               borrow(XT), borrow(XP))
    c = C[0]
    pos = _next_pos(c)
    for b in range(obs.shape[0]):
        _sense(obs, b, S[b], c, G, H, pos, XT[b], XP[b])


@nb.njit(cache=True, error_model="numpy")
def decide_kernel(obs: np.ndarray, S: np.ndarray, C: np.ndarray, XT: np.ndarray,
                  pred: np.ndarray, est: np.ndarray, em: np.ndarray, have_est: bool,
                  OUT: np.ndarray, HB: np.ndarray) -> None:
    """The second half: ``pred`` (B,) from the Predictor; ``est`` (B,) from the Response
    Estimator when ``have_est``, else the packed ``em`` runs (``HB`` its scratch)."""
    obs, S, C, XT, pred, est, em, OUT, HB = (borrow(obs), borrow(S), borrow(C), borrow(XT),
                                             borrow(pred), borrow(est), borrow(em),
                                             borrow(OUT), borrow(HB))
    c = C[0]
    for b in range(obs.shape[0]):
        e = est[b] if have_est else 0.0
        _decide(obs, b, S[b], c, OUT[b], pred[b], XT[b], em, e, have_est, HB)
