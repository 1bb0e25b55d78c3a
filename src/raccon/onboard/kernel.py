"""The compiled on-board step: the same algorithm as :mod:`raccon.onboard.runtime`'s numpy
reference, in one numba function over the batch, so that one vehicle's step fits the
control period with a wide margin (numpy's per-call overhead on batch-1 arrays costs more
than the arithmetic).

Everything is packed into a few arrays to keep the call cheap: the per-row state ``S``
(columns ``S_*``), the filter gains ``G`` (normal then fast, row-major 3x2 each), the acceleration
history ``H``, two flat parameter vectors for the single-hidden-layer networks (see
:func:`pack_mlp`), a configuration vector ``C`` (``C_*``), and the outputs ``OUT``
(``OUT_*``). Tests check that it decides exactly like the numpy reference.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from raccon.onboard.mlp import MLP
from raccon.world.control import (
    A_MAX_MPS2,
    G_MIN_M,
    K_A,
    T_GAP_ACC_S,
    T_GAP_CACC_S,
    cacc_gap_control,
    g_safe_m,
)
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

# per-row state S[b, :]
S_G, S_V, S_A = 0, 1, 2  # Kalman state
S_P0, S_P1, S_P2, S_P3 = 3, 4, 5, 6  # previous COMP inputs (paper features)
S_RUN = 7
S_MODE = 8
S_SINCE = 9
S_CLEAN = 10
S_ENTRIES = 11
S_RAMP = 12
S_PREV_CMD = 13
S_FAST = 14
S_THR = 15
S_STARTED = 16
S_ANOM_STEPS = 17
S_MIT_STEPS = 18
N_S = 19
# configuration C[:]
C_DT, C_PERSIST, C_HOLD, C_CLEAN, C_RAMP, C_JERK, C_HORIZON = 0, 1, 2, 3, 4, 5, 6
C_PRED_TRUSTED, C_PRED_V2V, C_EST_V2V, C_DEGRADE = 7, 8, 9, 10
C_HIST_POS = 11  # mutable: position in the history ring
C_REACTION = 12  # the stopping guard's reaction time (s)
N_C = 13
# outputs OUT[b, :]
OUT_CMD, OUT_FLAG, OUT_NO_COMM, OUT_MODE, OUT_CHOICE, OUT_PRED, OUT_AC = 0, 1, 2, 3, 4, 5, 6
N_OUT = 7
N_TRUSTED = 8
N_PAPER = 4
HIST = 21


def pack_mlp(m: MLP) -> np.ndarray:
    """[n_in, n_hidden, act, x_mean, x_std, W1 (in x h), b1, W2 (h), b2, y_mean, y_std]."""
    if len(m.weights) != 2:
        raise ValueError("the compiled runtime takes single-hidden-layer networks")
    w1, w2 = m.weights
    n_in, n_h = w1.shape
    act = 0.0 if m.activation == "tanh" else 1.0
    return np.concatenate([[n_in, n_h, act], m.x_mean, m.x_std, w1.ravel(), m.biases[0],
                           w2[:, 0], m.biases[1], [m.y_mean, m.y_std]]).astype(np.float64)


@nb.njit(cache=True, error_model="numpy")
def _mlp(p: np.ndarray, x: np.ndarray) -> float:
    n_in = int(p[0])
    n_h = int(p[1])
    relu = p[2] != 0.0
    o_xm = 3
    o_xs = o_xm + n_in
    o_w1 = o_xs + n_in
    o_b1 = o_w1 + n_in * n_h
    o_w2 = o_b1 + n_h
    o_b2 = o_w2 + n_h
    y = p[o_b2]
    for j in range(n_h):
        h = p[o_b1 + j]
        for i in range(n_in):
            h += (x[i] - p[o_xm + i]) / p[o_xs + i] * p[o_w1 + i * n_h + j]
        h = max(h, 0.0) if relu else math.tanh(h)
        y += h * p[o_w2 + j]
    return y * p[o_b2 + 2] + p[o_b2 + 1]


@nb.njit(cache=True, error_model="numpy")
def _law(a_p: float, v_p: float, v_e: float, gap: float, d: float, t_gap: float,
         acc_term: float) -> float:
    """COMP's gap-control law with time gap ``t_gap`` plus ``acc_term``, with collision
    avoidance and limits (CACC: ``t_gap = T_gap^C``, ``acc_term = 0``)."""
    if gap <= g_safe_m(v_e, v_p, d, d):
        return -d
    a = acc_term + cacc_gap_control(a_p, v_p, v_e, gap, t_gap)
    return min(max(a, -d), A_MAX_MPS2)


@nb.njit(cache=True, error_model="numpy")
def _worst_thw(a_e: float, gap: float, v_e: float, v_p: float, d_p: float, h: float) -> float:
    t_p = min(h, v_p / max(d_p, 1e-6))
    dist_p = v_p * t_p - 0.5 * d_p * t_p * t_p
    t_e = h if a_e >= 0.0 else min(h, v_e / max(-a_e, 1e-6))
    dist_e = v_e * t_e + 0.5 * a_e * t_e * t_e
    v_h = max(v_e + a_e * t_e, 0.0)
    gap_h = gap + dist_p - dist_e
    if gap_h >= 0.0:
        return gap_h / max(v_h, 1.0)
    return gap_h / max(v_e, 1.0)


@nb.njit(cache=True, error_model="numpy")
def _stop_margin(a_e: float, gap: float, v_e: float, v_p: float, d: float, t: float) -> float:
    t_e = t if a_e >= 0.0 else min(t, v_e / max(-a_e, 1e-6))
    dist = v_e * t_e + 0.5 * a_e * t_e * t_e
    v1 = max(v_e + a_e * t_e, 0.0)
    return gap + v_p * v_p / (2.0 * d) - dist - v1 * v1 / (2.0 * d) - G_MIN_M


@nb.njit(cache=True, error_model="numpy")
def _guard(cmd: float, gap: float, v_e: float, v_p: float, d: float, t: float) -> float:
    """The stopping guard of the numpy reference (same bisection)."""
    if _stop_margin(cmd, gap, v_e, v_p, d, t) >= 0.0:
        return cmd
    lo = -d
    hi = cmd
    for _ in range(12):
        mid = 0.5 * (lo + hi)
        if _stop_margin(mid, gap, v_e, v_p, d, t) >= 0.0:
            lo = mid
        else:
            hi = mid
    return lo


@nb.njit(cache=True, error_model="numpy")
def onboard_step(obs: np.ndarray, S: np.ndarray, G: np.ndarray, H: np.ndarray,
                 pm: np.ndarray, em: np.ndarray, C: np.ndarray, OUT: np.ndarray) -> None:
    """One control step for every row (see the numpy reference for the algorithm)."""
    dt = C[C_DT]
    pos = (int(C[C_HIST_POS]) + 1) % HIST
    C[C_HIST_POS] = pos
    xt = np.empty(N_TRUSTED)
    xp = np.empty(N_PAPER)
    for b in range(obs.shape[0]):
        gap = obs[b, O_GAP]
        v_p = obs[b, O_VP]
        v_e = obs[b, O_VE]
        a_e = obs[b, O_AE]
        d = obs[b, O_D_MAX]
        v2v = obs[b, O_V2V_A]
        bad_v2v = not np.isfinite(v2v)
        if bad_v2v:
            v2v = 0.0
        sane = np.isfinite(gap) and np.isfinite(v_p) and np.isfinite(v_e)
        if not sane:
            gap = 0.0
            v_p = 0.0
            v_e = 0.0
        if not np.isfinite(a_e):
            a_e = 0.0
        no_comm = obs[b, O_NO_COMM] > 0.5 or bad_v2v
        radar_new = obs[b, O_RADAR_NEW] > 0.5 and sane
        # ---- features: Kalman filter and histories
        if S[b, S_STARTED] == 0.0:
            S[b, S_G] = gap
            S[b, S_V] = v_p
            S[b, S_A] = 0.0
            S[b, S_P0] = v2v
            S[b, S_P1] = v_p
            S[b, S_P2] = v_e
            S[b, S_P3] = gap
            S[b, S_STARTED] = 1.0
        else:
            S[b, S_G] += (S[b, S_V] - v_e) * dt + 0.5 * S[b, S_A] * dt * dt
            S[b, S_V] += S[b, S_A] * dt
        if radar_new:
            o = 6 if S[b, S_FAST] > 0.5 else 0
            ig = gap - S[b, S_G]
            iv = v_p - S[b, S_V]
            S[b, S_G] += G[b, o + 0] * ig + G[b, o + 1] * iv
            S[b, S_V] += G[b, o + 2] * ig + G[b, o + 3] * iv
            S[b, S_A] += G[b, o + 4] * ig + G[b, o + 5] * iv
        H[pos, b] = S[b, S_A]
        xt[0] = S[b, S_G]
        xt[1] = S[b, S_V]
        xt[2] = S[b, S_A]
        xt[3] = H[(pos - 10) % HIST, b]
        xt[4] = H[(pos - 20) % HIST, b]
        xt[5] = v_e
        xt[6] = a_e
        xt[7] = S[b, S_V] - v_e
        xp[0] = S[b, S_P0]
        xp[1] = S[b, S_P1]
        xp[2] = S[b, S_P2]
        xp[3] = S[b, S_P3]
        S[b, S_P0] = v2v
        S[b, S_P1] = v_p
        S[b, S_P2] = v_e
        S[b, S_P3] = gap
        # ---- Predictor and Comparator
        a_c = _law(v2v, v_p, v_e, gap, d, T_GAP_CACC_S, 0.0)
        pred = _mlp(pm, xt) if C[C_PRED_TRUSTED] != 0.0 else _mlp(pm, xp)
        if C[C_PRED_V2V] != 0.0:
            pred = _law(pred, v_p, v_e, gap, d, T_GAP_CACC_S, 0.0)
        if abs(a_c - pred) > S[b, S_THR]:
            S[b, S_RUN] += 1.0
        else:
            S[b, S_RUN] = 0.0
        flag = S[b, S_RUN] >= C[C_PERSIST] and not no_comm
        alarm = flag or no_comm or not sane
        # ---- mode tracker (enter on alarm; leave after hold and clean messages)
        if alarm:
            S[b, S_SINCE] = 0.0
            S[b, S_CLEAN] = 0.0
        else:
            S[b, S_SINCE] += dt
            if obs[b, O_MSG_NEW] > 0.5:
                S[b, S_CLEAN] += 1.0
        if alarm:
            if S[b, S_MODE] == 0.0:
                S[b, S_ENTRIES] += 1.0
            S[b, S_MODE] = 1.0
        elif (S[b, S_MODE] == 1.0 and S[b, S_SINCE] >= C[C_HOLD]
              and S[b, S_CLEAN] >= C[C_CLEAN]):
            S[b, S_MODE] = 0.0
        mit = S[b, S_MODE] == 1.0
        cmd = a_c
        choice = 0
        if C[C_DEGRADE] != 0.0:
            if mit:
                cmd = _law(0.0, v_p, v_e, gap, d, T_GAP_ACC_S, -K_A * d)
                choice = 3
        else:
            step = dt / C[C_RAMP]
            S[b, S_RAMP] = min(1.0, S[b, S_RAMP] + step) if mit else max(0.0,
                                                                          S[b, S_RAMP] - step)
            if mit:
                g_kf = S[b, S_G]
                vp_kf = S[b, S_V]
                a_p_est = S[b, S_A]
                if not no_comm and v2v < a_p_est:
                    a_p_est = v2v  # trust a V2V value that reports harder braking
                c0 = _law(a_p_est, vp_kf, v_e, g_kf, d, T_GAP_CACC_S, 0.0)
                est = _mlp(em, xt)
                if C[C_EST_V2V] != 0.0:
                    est = _law(est, vp_kf, v_e, g_kf, d, T_GAP_CACC_S, 0.0)
                c1 = min(max(est, -d), 2.5)
                s = S[b, S_RAMP]
                c2 = _law(0.0, vp_kf, v_e, g_kf, d,
                          T_GAP_CACC_S + (T_GAP_ACC_S - T_GAP_CACC_S) * s, -s * K_A * d)
                h = C[C_HORIZON]
                w0 = _worst_thw(c0, g_kf, v_e, vp_kf, d, h)
                w1 = _worst_thw(c1, g_kf, v_e, vp_kf, d, h)
                w2 = _worst_thw(c2, g_kf, v_e, vp_kf, d, h)
                if w0 >= T_GAP_CACC_S:
                    chosen, col = c0, 0
                elif w1 >= T_GAP_CACC_S:
                    chosen, col = c1, 1
                elif w2 >= T_GAP_CACC_S:
                    chosen, col = c2, 2
                else:
                    chosen, col = -d, 3  # nothing is safe: brake at the maximum
                cmd = min(chosen, S[b, S_PREV_CMD] + C[C_JERK] * dt)
                choice = col + 1
        if C[C_DEGRADE] == 0.0:
            cmd = _guard(cmd, min(gap, S[b, S_G]), v_e, min(v_p, S[b, S_V]), d,
                         C[C_REACTION])
        if not np.isfinite(cmd):
            cmd = -d
        S[b, S_FAST] = 1.0 if mit else 0.0
        S[b, S_PREV_CMD] = cmd
        if flag:
            S[b, S_ANOM_STEPS] += 1.0
        if mit:
            S[b, S_MIT_STEPS] += 1.0
        OUT[b, OUT_CMD] = cmd
        OUT[b, OUT_FLAG] = 1.0 if flag else 0.0
        OUT[b, OUT_NO_COMM] = 1.0 if no_comm else 0.0
        OUT[b, OUT_MODE] = S[b, S_MODE]
        OUT[b, OUT_CHOICE] = choice
        OUT[b, OUT_PRED] = pred
        OUT[b, OUT_AC] = a_c
