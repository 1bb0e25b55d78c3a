"""The world's stepping engine: sensors, the ACM, integration, online metrics, traces.

Everything here works on the batch arrays named in :mod:`raccon.world.layout`, one row per
scenario. :func:`advance` runs a step in two halves: sensing (the leader moves along its
trace, vehicles send and receive V2V messages through :mod:`raccon.world.channel`, the
attacker acts on the ego's link, the radar samples, metrics are updated from the true state)
and actuation (COMP of the non-ego followers, the ACM of every follower, integration). The
ego's desired acceleration comes in between, either from a numba law (fused runs,
``PHASE_BOTH``) or from a Python strategy (``PHASE_SENSE``, then ``PHASE_ACT``); with
``P_DRIVE_ALL`` every follower's does, each from its own observation row
(``OBS[b * (n - 1) + j - 1]``; otherwise ``OBS[b]`` is the ego's).

Its kernels are inlined across module boundaries; :mod:`raccon.world.kernel_constants`
says why numba's cache stays right.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from raccon.world.attack_kernels import _triggers, attack_window
from raccon.world.borrow import borrow
from raccon.world.channel import _deliver, _inject, _send
from raccon.world.control import G_MIN_M, T_GAP_CACC_S, acc_accel, cacc_accel, g_safe_m
from raccon.world.kernel_constants import AIR_DENSITY, FASTMATH, GRAVITY, MIN_SPEED_FOR_THW_MPS
from raccon.world.layout import (
    A_ACTION,
    A_STOP,
    A_TRIG,
    ACT_FLOOD,
    ACT_INJECT,
    ACT_NONE,
    ACT_REPLAY,
    K_A_BELOW,
    K_A_LOW,
    K_A_THW_MAX,
    K_A_THW_MIN,
    K_A_THW_SUM,
    K_ACC_SQ,
    K_AN_THW,
    K_ATTACK_STEPS,
    K_BELOW,
    K_CA_MODE,
    K_COLLIDED,
    K_COLLIDED_VEH,
    K_COLLISION_T,
    K_HELD_TAMPERED,
    K_JERK_SQ,
    K_MIN_GAP,
    K_MIN_TTC,
    K_N_LOW,
    K_N_THW,
    K_NO_COMM,
    K_PEAK_DECEL,
    K_STEPS,
    K_THW_MAX,
    K_THW_MIN,
    K_THW_SUM,
    N_STAGE,
    N_STAGES,
    O_AE,
    O_ALIVE,
    O_D_MAX,
    O_ENV,
    O_GAP,
    O_MSG_NEW,
    O_NO_COMM,
    O_RADAR_NEW,
    O_T,
    O_V2V_A,
    O_V2V_AGE,
    O_V2V_SEND_T,
    O_V2V_SEQ,
    O_V2V_V,
    O_VE,
    O_VP,
    P_AR1,
    P_BRAKE_LAG,
    P_CDA,
    P_CRR,
    P_D_MAX,
    P_DRIVE_ACC,
    P_DRIVE_ALL,
    P_EGO,
    P_EGO_A_NOISE,
    P_EGO_V_NOISE,
    P_ENV,
    P_FF_CDA,
    P_FF_MASS,
    P_GAP_NOISE,
    P_GAP_OFFSET,
    P_INV_MASS,
    P_LAG,
    P_LENGTH,
    P_MASS,
    P_N_VEH,
    P_POWER,
    P_RADAR_MAX_STEPS,
    P_RADAR_STEPS,
    P_RHO,
    P_SPEED_NOISE,
    P_SPEED_OFFSET,
    P_STALE,
    P_T_END,
    P_TRACE,
    P_V2V_STEPS,
    S_ABOVE,
    S_ACC_SQ,
    S_BELOW,
    S_N_THW,
    S_SPACING_ERR_SQ,
    S_SPEED_ERR_SQ,
    S_THW_MIN,
    T_A_DES,
    T_AE,
    T_AE_MEAS,
    T_AP_TRUE,
    T_ATTACK,
    T_GAP_MEAS,
    T_GAP_TRUE,
    T_HELD_SEQ,
    T_HELD_TAMPERED,
    T_NO_COMM,
    T_RADAR_NEW,
    T_T,
    T_THW,
    T_V2V_A,
    T_V2V_AGE,
    T_VE,
    T_VE_MEAS,
    T_VP_MEAS,
    T_VP_TRUE,
    TRIG_NONE,
    V_A,
    V_A_DES,
    V_A_PREV,
    V_FB,
    V_FD,
    V_GAP_MEAS,
    V_HELD_A,
    V_HELD_SEND_T,
    V_HELD_SEQ,
    V_HELD_TAMPERED,
    V_HELD_V,
    V_LAST_RADAR,
    V_MSG_NEW,
    V_NEXT_ARRIVAL,
    V_NEXT_SEND,
    V_NG,
    V_NV,
    V_RADAR_FAST,
    V_RADAR_NEW,
    V_V,
    V_VP_MEAS,
    V_X,
)
from raccon.world.rng import S_EGO_V, S_RADAR_GAP, rand_n2

THW_LOW_S = T_GAP_CACC_S
THW_HIGH_S = 0.75

# The engine's own compiled entry points to the COMP laws, with its fast-math flags. numba
# compiles a callee that is not inlined with the flags of its first caller and keeps that
# variant for every later caller, in the process and in its on-disk cache (numba issue
# #7168): the engine calling ``cacc_accel`` made it fast for everyone after it, so that a
# standalone call (the training's COMP mapping) differed in its last bits from one in a
# process that had not compiled the engine first. These are the same functions compiled
# again, uncached (the engine's cache holds them), so ``cacc_accel`` and ``acc_accel``
# keep their own flags.
_cacc_world = nb.njit(error_model="numpy", fastmath=FASTMATH)(cacc_accel.py_func)
_acc_world = nb.njit(error_model="numpy", fastmath=FASTMATH)(acc_accel.py_func)

# the built-in law of fused runs (``advance``'s ``law``)
LAW_CACC = 0
LAW_ACC = 1
# what a call to ``advance`` runs (its ``phase``)
PHASE_BOTH = 0
PHASE_SENSE = 1
PHASE_ACT = 2


@nb.njit(cache=True, error_model="numpy", fastmath=FASTMATH)
def thw_band(thw: float) -> int:
    """0 below 0.55 s, 1 in 0.55-0.75 s, 2 above."""
    if thw < THW_LOW_S:
        return 0
    if thw <= THW_HIGH_S:
        return 1
    return 2


@nb.njit(cache=True, error_model="numpy", fastmath=FASTMATH)
def acm_accel(v: float, a_des: float, fd: float, fb: float, mass: float, inv_mass: float,
              cda: float, crr: float, power: float, drive_acc: float, d_max: float,
              alpha_drive: float, alpha_brake: float, mass_ff: float, cda_ff: float
              ) -> tuple[float, float, float]:
    """ACM: desired acceleration -> throttle/brake -> lagged forces -> actual acceleration.

    The feed-forward inverts the longitudinal model (aerodynamic drag, rolling resistance,
    power- and traction-limited drive force, friction-limited brake force) with the mass and
    drag area the controller assumes (``mass_ff``, ``cda_ff``: the true ones unless a load or
    a roof box makes them differ); the drive and brake forces then follow their commands
    through first-order lags (``alpha = 1 - exp(-dt / tau)``) and move the true vehicle.
    Returns the acceleration and the new drive and brake forces (N).
    """
    f_res = 0.5 * AIR_DENSITY * cda * v * v
    f_res_ff = 0.5 * AIR_DENSITY * cda_ff * v * v
    if v > 0.01:
        f_res += crr * mass * GRAVITY
        f_res_ff += crr * mass_ff * GRAVITY
    f_req = mass_ff * a_des + f_res_ff
    f_dmax = min(mass * drive_acc, power / max(v, 1.0))
    f_bmax = mass * d_max
    throttle = min(1.0, max(0.0, f_req / f_dmax))
    brake = min(1.0, max(0.0, -f_req / f_bmax))
    fd = fd + (throttle * f_dmax - fd) * alpha_drive
    fb = fb + (brake * f_bmax - fb) * alpha_brake
    a = (fd - fb - f_res) * inv_mass
    if a < -d_max:
        a = -d_max
    if v <= 0.0 and a < 0.0:
        a = 0.0
    return a, fd, fb


@nb.njit(cache=True, error_model="numpy", fastmath=FASTMATH)
def advance(P: np.ndarray, A: np.ndarray, V: np.ndarray, Q: np.ndarray, L: np.ndarray,
            R: np.ndarray, K: np.ndarray, S: np.ndarray, keys: np.ndarray, lead: np.ndarray,
            T: np.ndarray, OBS: np.ndarray, a_ext: np.ndarray, radar_fast: np.ndarray,
            k0: int, k1: int, dt: float, decim: int, law: int, phase: int) -> None:
    """Advance every scenario through control steps ``k0 .. k1-1``.

    ``phase`` selects what runs: ``PHASE_BOTH`` runs whole steps with the ego driven by the
    built-in ``law`` (fused runs: each scenario runs its whole span before the next, which
    is cache friendly and gives the same result as stepping them side by side);
    ``PHASE_SENSE`` runs the first half of step ``k0`` and fills ``OBS``; ``PHASE_ACT``
    runs the second half with the ego commanded by ``a_ext`` (Python strategies). With
    ``P_DRIVE_ALL`` the law or ``a_ext`` drives every follower, one row each.

    The step's first half: the leader moves along its trace, collisions are checked,
    vehicles send and receive V2V messages, the attacker acts on the ego's link, radars
    sample, and the online metrics are updated from the true state. The second half: COMP
    of the other followers, the ACM of every follower, integration, comfort metrics.
    numba reference-counts array arguments at every call, inlined or not, and that cost
    more than the physics: the arrays are borrowed on entry (:mod:`raccon.world.borrow`),
    so the helpers that take them are not counted.
    """
    P, A, V, Q, L, R, K, S = (borrow(P), borrow(A), borrow(V), borrow(Q), borrow(L),
                              borrow(R), borrow(K), borrow(S))
    keys, lead, T, OBS = borrow(keys), borrow(lead), borrow(T), borrow(OBS)
    a_ext, radar_fast = borrow(a_ext), borrow(radar_fast)
    for b in range(P.shape[0]):
        n = int(P[b, P_N_VEH])
        ego = int(P[b, P_EGO])
        # observation rows: one per scenario (the ego's), or one per follower
        drive_all = P[b, P_DRIVE_ALL] != 0.0
        m = n - 1 if drive_all else 1
        r0 = b * m
        length = P[b, P_LENGTH]
        tr = int(P[b, P_TRACE])
        d = P[b, P_D_MAX]
        wkey = keys[b, 0]
        period = P[b, P_V2V_STEPS]
        v2v_period_s = period * dt
        stale = P[b, P_STALE]
        t_end = P[b, P_T_END]
        rho = P[b, P_RHO]
        ar1 = P[b, P_AR1] != 0.0
        innov = math.sqrt(1.0 - rho * rho) if ar1 else 1.0
        sig_g = P[b, P_GAP_NOISE]
        sig_v = P[b, P_SPEED_NOISE]
        injects = False
        triggered = False
        for s in range(N_STAGES):
            action = A[b, s * N_STAGE + A_ACTION]
            if action == ACT_INJECT or action == ACT_REPLAY or action == ACT_FLOOD:
                injects = True
            if action != ACT_NONE and (A[b, s * N_STAGE + A_TRIG] != TRIG_NONE
                                       or A[b, s * N_STAGE + A_STOP] != TRIG_NONE):
                triggered = True
        mass = P[b, P_MASS]
        inv_mass = P[b, P_INV_MASS]
        cda = P[b, P_CDA]
        mass_ff = P[b, P_FF_MASS]
        cda_ff = P[b, P_FF_CDA]
        crr = P[b, P_CRR]
        power = P[b, P_POWER]
        drive_acc = P[b, P_DRIVE_ACC]
        alpha_d = P[b, P_LAG]
        alpha_b = P[b, P_BRAKE_LAG]
        inv_dt = 1.0 / dt
        v2v_rate_hz = 1.0 / v2v_period_s
        for k in range(k0, k1):
            t = k * dt
            if phase != PHASE_ACT:
                # ---------------------------------------------------------- sense
                alive = K[b, K_COLLIDED] == 0.0 and t < t_end
                if alive:
                    V[b, 0, V_X] = lead[tr, 0, k]
                    V[b, 0, V_V] = lead[tr, 1, k]
                    V[b, 0, V_A] = lead[tr, 2, k]
                    for j in range(1, n):
                        if V[b, j - 1, V_X] - V[b, j, V_X] - length <= 0.0:
                            K[b, K_COLLIDED] = 1.0
                            K[b, K_COLLISION_T] = t
                            K[b, K_COLLIDED_VEH] = j
                            alive = False
                            break
                if not alive:
                    if phase == PHASE_SENSE:
                        for r in range(r0, r0 + m):
                            OBS[r, O_ALIVE] = 0.0
                    break
                if triggered:
                    _triggers(A, V, b, t, ego, length)
                for j in range(n - 1):
                    if k >= V[b, j, V_NEXT_SEND]:
                        V[b, j, V_NEXT_SEND] += period
                        _send(P, A, V, Q, L, R, K, keys, b, k, t, j, ego, v2v_period_s)
                if injects:
                    _inject(P, A, V, Q, R, K, keys, b, k, t, dt, ego, v2v_period_s)
                for j in range(1, n):
                    V[b, j, V_MSG_NEW] = 0.0
                    if V[b, j, V_NEXT_ARRIVAL] <= t + 1e-9:
                        _deliver(P, V, Q, L, K, b, j, t, j == ego, v2v_rate_hz)
                    # radar of vehicle j looking at j - 1
                    steps = (P[b, P_RADAR_MAX_STEPS] if V[b, j, V_RADAR_FAST] != 0.0
                             else P[b, P_RADAR_STEPS])
                    V[b, j, V_RADAR_NEW] = 0.0
                    if k - V[b, j, V_LAST_RADAR] >= steps:
                        first = V[b, j, V_LAST_RADAR] < 0.0
                        V[b, j, V_LAST_RADAR] = k
                        zg, zv = rand_n2(wkey, S_RADAR_GAP, j, k)
                        if ar1 and not first:
                            V[b, j, V_NG] = rho * V[b, j, V_NG] + innov * sig_g * zg
                            V[b, j, V_NV] = rho * V[b, j, V_NV] + innov * sig_v * zv
                        else:
                            V[b, j, V_NG] = sig_g * zg
                            V[b, j, V_NV] = sig_v * zv
                        gap_j = V[b, j - 1, V_X] - V[b, j, V_X] - length
                        V[b, j, V_GAP_MEAS] = gap_j + V[b, j, V_NG] + P[b, P_GAP_OFFSET]
                        V[b, j, V_VP_MEAS] = (V[b, j - 1, V_V] + V[b, j, V_NV]
                                              + P[b, P_SPEED_OFFSET])
                        V[b, j, V_RADAR_NEW] = 1.0
                # metrics on the true state of the ego
                gap = V[b, ego - 1, V_X] - V[b, ego, V_X] - length
                v_e = V[b, ego, V_V]
                v_p = V[b, ego - 1, V_V]
                in_attack = attack_window(A, b, t, v2v_period_s)
                K[b, K_STEPS] += 1.0
                if in_attack:
                    K[b, K_ATTACK_STEPS] += 1.0
                if gap < K[b, K_MIN_GAP]:
                    K[b, K_MIN_GAP] = gap
                if v_e > v_p + 1e-6:
                    ttc = gap / (v_e - v_p)
                    if ttc < K[b, K_MIN_TTC]:
                        K[b, K_MIN_TTC] = ttc
                if v_e >= MIN_SPEED_FOR_THW_MPS:
                    thw = gap / v_e
                    band = thw_band(thw)
                    K[b, K_N_THW] += 1.0
                    K[b, K_BELOW + band] += 1.0
                    K[b, K_THW_MIN] = min(K[b, K_THW_MIN], thw)
                    K[b, K_THW_MAX] = max(K[b, K_THW_MAX], thw)
                    K[b, K_THW_SUM] += thw
                    if in_attack:
                        K[b, K_AN_THW] += 1.0
                        K[b, K_A_BELOW + band] += 1.0
                        K[b, K_A_THW_MIN] = min(K[b, K_A_THW_MIN], thw)
                        K[b, K_A_THW_MAX] = max(K[b, K_A_THW_MAX], thw)
                        K[b, K_A_THW_SUM] += thw
                    if V[b, ego, V_GAP_MEAS] <= g_safe_m(v_e, V[b, ego, V_VP_MEAS], d, d):
                        K[b, K_CA_MODE] += 1.0  # counted while moving, like THW
                else:
                    K[b, K_N_LOW] += 1.0
                    if in_attack:
                        K[b, K_A_LOW] += 1.0
                age = t - V[b, ego, V_HELD_SEND_T]
                no_comm = V[b, ego, V_HELD_SEQ] == 0.0 or age > stale
                if no_comm:
                    K[b, K_NO_COMM] += 1.0
                if V[b, ego, V_HELD_TAMPERED] != 0.0:
                    K[b, K_HELD_TAMPERED] += 1.0
                for j in range(1, n):
                    gj = V[b, j - 1, V_X] - V[b, j, V_X] - length
                    ev = V[b, j, V_V] - V[b, j - 1, V_V]
                    es = gj - (G_MIN_M + T_GAP_CACC_S * V[b, j, V_V])
                    S[b, j, S_SPEED_ERR_SQ] += ev * ev
                    S[b, j, S_SPACING_ERR_SQ] += es * es
                # each follower's headway (a loop of its own: fast-math must not regroup
                # the sums above, which stay as they were before these metrics)
                for j in range(1, n):
                    if V[b, j, V_V] >= MIN_SPEED_FOR_THW_MPS:
                        gj = V[b, j - 1, V_X] - V[b, j, V_X] - length
                        thw_j = gj / V[b, j, V_V]
                        band_j = thw_band(thw_j)
                        S[b, j, S_N_THW] += 1.0
                        if band_j == 0:
                            S[b, j, S_BELOW] += 1.0
                        elif band_j == 2:
                            S[b, j, S_ABOVE] += 1.0
                        if thw_j < S[b, j, S_THW_MIN]:
                            S[b, j, S_THW_MIN] = thw_j
            if phase == PHASE_SENSE:
                # ------------------------------------------- the driven followers' inputs
                for r in range(m):
                    j = r + 1 if drive_all else ego
                    o = r0 + r
                    zv, za = rand_n2(wkey, S_EGO_V, j, k)
                    OBS[o, O_T] = t
                    OBS[o, O_GAP] = V[b, j, V_GAP_MEAS]
                    OBS[o, O_VP] = V[b, j, V_VP_MEAS]
                    OBS[o, O_VE] = V[b, j, V_V] + P[b, P_EGO_V_NOISE] * zv
                    OBS[o, O_AE] = V[b, j, V_A] + P[b, P_EGO_A_NOISE] * za
                    OBS[o, O_V2V_A] = V[b, j, V_HELD_A]
                    OBS[o, O_V2V_V] = V[b, j, V_HELD_V]
                    OBS[o, O_V2V_SEND_T] = V[b, j, V_HELD_SEND_T]
                    age = t - V[b, j, V_HELD_SEND_T]
                    OBS[o, O_V2V_AGE] = age
                    OBS[o, O_NO_COMM] = (1.0 if (V[b, j, V_HELD_SEQ] == 0.0 or age > stale)
                                         else 0.0)
                    OBS[o, O_D_MAX] = d
                    OBS[o, O_RADAR_NEW] = V[b, j, V_RADAR_NEW]
                    OBS[o, O_MSG_NEW] = V[b, j, V_MSG_NEW]
                    OBS[o, O_V2V_SEQ] = V[b, j, V_HELD_SEQ]
                    OBS[o, O_ENV] = P[b, P_ENV]
                    OBS[o, O_ALIVE] = 1.0
                continue
            if phase == PHASE_ACT and OBS[r0, O_ALIVE] == 0.0:
                break
            # ---------------------------------------------------------- actuate
            for j in range(1, n):
                if j == ego or drive_all:  # driven: by the strategy, or by the fused law
                    if phase == PHASE_ACT:
                        o = r0 + (j - 1 if drive_all else 0)
                        V[b, j, V_RADAR_FAST] = radar_fast[o]
                        a_des = a_ext[o]
                    else:
                        zv, za = rand_n2(wkey, S_EGO_V, j, k)
                        v_in = V[b, j, V_V] + P[b, P_EGO_V_NOISE] * zv
                        if law == LAW_ACC:
                            a_des = _acc_world(V[b, j, V_HELD_A], V[b, j, V_VP_MEAS], v_in,
                                               V[b, j, V_GAP_MEAS], d, d)
                        else:
                            a_des = _cacc_world(V[b, j, V_HELD_A], V[b, j, V_VP_MEAS], v_in,
                                                V[b, j, V_GAP_MEAS], d, d)
                    if not np.isfinite(a_des):
                        a_des = -d  # fail safe: a non-finite command brakes
                    a_des = min(max(a_des, -d), 10.0)
                else:
                    a_des = _cacc_world(V[b, j, V_HELD_A], V[b, j, V_VP_MEAS], V[b, j, V_V],
                                        V[b, j, V_GAP_MEAS], d, d)
                V[b, j, V_A_DES] = a_des
                V[b, j, V_A_PREV] = V[b, j, V_A]
                a_j, fd, fb = acm_accel(V[b, j, V_V], a_des, V[b, j, V_FD], V[b, j, V_FB], mass,
                                        inv_mass, cda, crr, power, drive_acc, d, alpha_d,
                                        alpha_b, mass_ff, cda_ff)
                V[b, j, V_A] = a_j
                V[b, j, V_FD] = fd
                V[b, j, V_FB] = fb
            if decim > 0 and k % decim == 0 and k // decim < T.shape[1]:
                _record(P, A, V, keys, T, b, k, dt, decim)
            for j in range(1, n):
                a_j = V[b, j, V_A]
                v_j = V[b, j, V_V]
                v_new = v_j + a_j * dt
                if v_new < 0.0:
                    a_j = -v_j * inv_dt
                    v_new = 0.0
                    V[b, j, V_A] = a_j
                V[b, j, V_X] += v_j * dt + 0.5 * a_j * dt * dt
                V[b, j, V_V] = v_new
                S[b, j, S_ACC_SQ] += a_j * a_j
            a_e = V[b, ego, V_A]
            jerk = (a_e - V[b, ego, V_A_PREV]) * inv_dt
            K[b, K_ACC_SQ] += a_e * a_e
            K[b, K_JERK_SQ] += jerk * jerk
            if -a_e > K[b, K_PEAK_DECEL]:
                K[b, K_PEAK_DECEL] = -a_e


@nb.njit(cache=True, error_model="numpy", fastmath=FASTMATH, inline="always")
def ego_inputs(P: np.ndarray, V: np.ndarray, keys: np.ndarray, b: int, k: int
               ) -> tuple[float, float, float, float, float]:
    """What the ego's COMP sees: held V2V accel, radar v_P, own speed, radar gap, own accel.

    The same draws as in :func:`advance` (counter-based), for the trace recorder.
    """
    ego = int(P[b, P_EGO])
    zv, za = rand_n2(keys[b, 0], S_EGO_V, ego, k)
    v_e = V[b, ego, V_V] + P[b, P_EGO_V_NOISE] * zv
    a_e = V[b, ego, V_A_PREV] + P[b, P_EGO_A_NOISE] * za
    return V[b, ego, V_HELD_A], V[b, ego, V_VP_MEAS], v_e, V[b, ego, V_GAP_MEAS], a_e


@nb.njit(cache=True, error_model="numpy", fastmath=FASTMATH)
def _record(P: np.ndarray, A: np.ndarray, V: np.ndarray, keys: np.ndarray, T: np.ndarray,
            b: int, k: int, dt: float, decim: int) -> None:
    ego = int(P[b, P_EGO])
    t = k * dt
    row = T[b, k // decim]
    gap = V[b, ego - 1, V_X] - V[b, ego, V_X] - P[b, P_LENGTH]
    _, vp_meas, ve_meas, gap_meas, ae_meas = ego_inputs(P, V, keys, b, k)
    row[T_T] = t
    row[T_GAP_TRUE] = gap
    row[T_GAP_MEAS] = gap_meas
    row[T_VP_TRUE] = V[b, ego - 1, V_V]
    row[T_VP_MEAS] = vp_meas
    row[T_AP_TRUE] = V[b, ego - 1, V_A]
    row[T_VE] = V[b, ego, V_V]
    row[T_VE_MEAS] = ve_meas
    row[T_AE] = V[b, ego, V_A]
    row[T_AE_MEAS] = ae_meas
    row[T_A_DES] = V[b, ego, V_A_DES]
    row[T_V2V_A] = V[b, ego, V_HELD_A]
    age = t - V[b, ego, V_HELD_SEND_T]
    row[T_V2V_AGE] = age
    row[T_NO_COMM] = 1.0 if (V[b, ego, V_HELD_SEQ] == 0.0 or age > P[b, P_STALE]) else 0.0
    row[T_HELD_TAMPERED] = V[b, ego, V_HELD_TAMPERED]
    row[T_ATTACK] = 1.0 if attack_window(A, b, t, P[b, P_V2V_STEPS] * dt) else 0.0
    row[T_THW] = gap / V[b, ego, V_V] if V[b, ego, V_V] >= MIN_SPEED_FOR_THW_MPS else np.nan
    row[T_RADAR_NEW] = V[b, ego, V_RADAR_NEW]
    row[T_HELD_SEQ] = V[b, ego, V_HELD_SEQ]
