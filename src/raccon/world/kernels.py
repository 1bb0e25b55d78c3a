"""Numba kernels of the closed-loop world: V2V channel, attacks, sensors, ACM, metrics.

Everything here works on the batch arrays named in :mod:`raccon.world.layout`, one row per
scenario. A step has two halves: :func:`sense_one` (the leader moves along its trace,
vehicles send and receive V2V messages, the attacker acts on the ego's link, the radar
samples, metrics are updated from the true state) and :func:`actuate_one` (COMP of the
non-ego followers, the ACM of every follower, integration). The ego's desired acceleration
comes in between, either from a numba law (fused runs) or from a Python strategy; with
``P_DRIVE_ALL`` every follower's does, each from its own observation row
(``OBS[b * (n - 1) + j - 1]``; otherwise ``OBS[b]`` is the ego's).

Random numbers come from a counter-based generator (a SplitMix64 hash of the scenario's key,
a stream id, the vehicle and a counter), so every draw is a pure function of the run's seed
and never of the batch it shares, the chunking, or the order of evaluation.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from raccon.world.control import G_MIN_M, T_GAP_CACC_S, acc_accel, cacc_accel, g_safe_m
from raccon.world.layout import (
    A_ACTION,
    A_ARM,
    A_B,
    A_BIAS,
    A_BURST,
    A_DELAY,
    A_DISC_IDX,
    A_DROP_CODE,
    A_DURATION,
    A_END,
    A_F,
    A_FIELD,
    A_FREQ,
    A_HIGH,
    A_HOLD,
    A_INJ_IDX,
    A_KNOT_B,
    A_KNOT_T,
    A_LOOP,
    A_LOW,
    A_NKNOTS,
    A_PERIOD,
    A_PHASE,
    A_RATE,
    A_SENDER,
    A_SEQ_JUMP,
    A_SOURCE,
    A_SPOOF,
    A_START,
    A_STOP,
    A_STOP_V,
    A_TRIG,
    A_TRIG_V,
    ACT_DROP,
    ACT_FLOOD,
    ACT_INJECT,
    ACT_MUTATE,
    ACT_NONE,
    ACT_REPLAY,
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
    K_A_BELOW,
    K_A_LOW,
    K_A_THW_MAX,
    K_A_THW_MIN,
    K_A_THW_SUM,
    K_ACC_SQ,
    K_ACCEPTED,
    K_AN_THW,
    K_ATTACK_STEPS,
    K_BELOW,
    K_CA_MODE,
    K_COLLIDED,
    K_COLLIDED_VEH,
    K_COLLISION_T,
    K_DROPPED,
    K_FAB_SEQ,
    K_FLOOD_PKTS,
    K_HELD_TAMPERED,
    K_JERK_SQ,
    K_LOG_N,
    K_LOG_OVERFLOW,
    K_MIN_GAP,
    K_MIN_TTC,
    K_N_LOW,
    K_N_THW,
    K_NO_COMM,
    K_PEAK_DECEL,
    K_REJECTED,
    K_STEPS,
    K_THW_MAX,
    K_THW_MIN,
    K_THW_SUM,
    L_ACCEL,
    L_ATTACK,
    L_FABRICATED,
    L_SEND,
    L_SENDER,
    L_SEQ,
    L_SPEED,
    L_STATUS,
    L_T,
    L_TAMPERED,
    L_TRUE_A,
    L_TRUE_V,
    M_ACCEL,
    M_ACTIVE,
    M_ARRIVE,
    M_ATTACK,
    M_FABRICATED,
    M_SEND,
    M_SENDER,
    M_SEQ,
    M_SPEED,
    M_TAMPERED,
    M_TRUE_A,
    M_TRUE_V,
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
    P_CAPACITY,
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
    P_LAT_MAX,
    P_LAT_MIN,
    P_LENGTH,
    P_LOSS,
    P_MASS,
    P_N_VEH,
    P_POWER,
    P_RADAR_MAX_STEPS,
    P_RADAR_STEPS,
    P_REP_A_NOISE,
    P_REP_A_OFFSET,
    P_RHO,
    P_SPEED_NOISE,
    P_SPEED_OFFSET,
    P_STALE,
    P_T_END,
    P_TRACE,
    P_V2V_STEPS,
    QUEUE_SLOTS,
    R_ACCEL,
    R_SEND,
    R_SPEED,
    REPLAY_SLOTS,
    S_ABOVE,
    S_ACC_SQ,
    S_BELOW,
    S_N_THW,
    S_SPACING_ERR_SQ,
    S_SPEED_ERR_SQ,
    S_THW_MIN,
    ST_ACCEPTED,
    ST_CROWDED_OUT,
    ST_LOST,
    ST_NONFINITE,
    ST_OLD_SEQ,
    ST_SEQ_JUMP,
    ST_STALE,
    ST_WRONG_SENDER,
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
    TRIG_BRAKE,
    TRIG_GAP,
    TRIG_MESSAGES,
    TRIG_NONE,
    TRIG_THW,
    V_A,
    V_A_DES,
    V_A_PREV,
    V_FB,
    V_FD,
    V_GAP_MEAS,
    V_HELD_A,
    V_HELD_ID,
    V_HELD_SEND_T,
    V_HELD_SEQ,
    V_HELD_TAMPERED,
    V_HELD_TRUE_A,
    V_HELD_V,
    V_LAST_RADAR,
    V_MSG_NEW,
    V_NEXT_ARRIVAL,
    V_NEXT_SEND,
    V_NG,
    V_NV,
    V_RADAR_FAST,
    V_RADAR_NEW,
    V_SEQ,
    V_SEQ_CAND,
    V_SEQ_RUN,
    V_V,
    V_VP_MEAS,
    V_X,
)

#: fast-math flags without ``nnan``/``ninf``: the receiver's finiteness checks must survive
_FM = {"contract", "arcp", "afn", "nsz", "reassoc"}
GRAVITY = 9.81
AIR_DENSITY = 1.225
THW_LOW_S = T_GAP_CACC_S
THW_HIGH_S = 0.75
MIN_SPEED_FOR_THW_MPS = 1.0

# random streams
S_RADAR_GAP = 1
S_RADAR_SPEED = 2
S_EGO_V = 3
S_EGO_A = 4
S_LATENCY = 5
S_LOSS = 6
S_REPORT = 7
S_ATTACK = 8
S_CROWD = 9

# the receiver's sequence window (see _deliver)
#: messages a sender may be ahead of the time bound: jitter, clock offsets, a modest jump
SEQ_SLACK = 8.0
#: consecutive plausible rejected messages after which the receiver adopts the newest
RESYNC_RUN = 3.0
#: the V2V rate the receiver assumes when its caller does not pass one (WorldConfig's)
DEFAULT_V2V_RATE_HZ = 10.0

_C1 = np.uint64(0x9E3779B97F4A7C15)
_C2 = np.uint64(0xD1B54A32D192ED03)
_C3 = np.uint64(0x8CB92BA72F3D8DD7)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_S30 = np.uint64(30)
_S27 = np.uint64(27)
_S31 = np.uint64(31)
_S11 = np.uint64(11)
_INV53 = 1.0 / 9007199254740992.0


@nb.njit(cache=True, error_model="numpy", fastmath=_FM, inline="always")
def _mix(z: np.uint64) -> np.uint64:
    z = (z ^ (z >> _S30)) * _M1
    z = (z ^ (z >> _S27)) * _M2
    return z ^ (z >> _S31)


@nb.njit(cache=True, error_model="numpy", fastmath=_FM, inline="always")
def rand_u(key: np.uint64, stream: int, veh: int, counter: int) -> float:
    """Uniform draw in (0, 1), a pure function of its arguments."""
    z = key + np.uint64(stream) * _C1 + np.uint64(veh) * _C2 + np.uint64(counter) * _C3
    z = _mix(_mix(z))
    return (float(z >> _S11) + 0.5) * _INV53


@nb.njit(cache=True, error_model="numpy", fastmath=_FM, inline="always")
def rand_n2(key: np.uint64, stream: int, veh: int, counter: int) -> tuple[float, float]:
    """Two independent standard normal draws (Marsaglia's polar method).

    Rejected pairs move on to the next sub-counter, so the result stays a pure function of
    the arguments.
    """
    base = np.uint64(key + np.uint64(stream) * _C1 + np.uint64(veh) * _C2
                     + np.uint64(counter) * _C3)
    i = np.uint64(0)
    while True:
        z = _mix(_mix(base + i * _C1))
        x = float(z >> np.uint64(40)) * (2.0 / 16777216.0) - 1.0
        y = float((z >> np.uint64(16)) & np.uint64(0xFFFFFF)) * (2.0 / 16777216.0) - 1.0
        r2 = x * x + y * y
        if 0.0 < r2 < 1.0:
            f = math.sqrt(-2.0 * math.log(r2) / r2)
            return x * f, y * f
        i += np.uint64(1)


@nb.njit(cache=True, error_model="numpy", fastmath=_FM, inline="always")
def rand_n(key: np.uint64, stream: int, veh: int, counter: int) -> float:
    """Standard normal draw (Box-Muller on two counter-based uniforms)."""
    u1 = rand_u(key, stream, veh, 2 * counter)
    u2 = rand_u(key, stream, veh, 2 * counter + 1)
    return math.sqrt(-2.0 * math.log(u1)) * math.cos(6.283185307179586 * u2)


# ------------------------------------------------------------------------- attacks
@nb.njit(cache=True, error_model="numpy", fastmath=_FM)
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


@nb.njit(cache=True, error_model="numpy", fastmath=_FM)
def window_series(A: np.ndarray, b: int, n_steps: int, dt: float, v2v_period_s: float
                  ) -> np.ndarray:
    """The attack-window indicator of scenario ``b`` at every control step (after a run,
    the rows hold the windows triggered stages really had)."""
    out = np.zeros(n_steps, np.bool_)
    for k in range(n_steps):
        out[k] = attack_window(A, b, k * dt, v2v_period_s)
    return out


@nb.njit(cache=True, error_model="numpy", fastmath=_FM, inline="always")
def stage_window(A: np.ndarray, b: int, o: int, t: float, v2v_period_s: float) -> bool:
    """:func:`window_open` for the stage of scenario ``b``'s attack at offset ``o``."""
    return window_open(A[b, o + A_ACTION], A[b, o + A_FREQ], A[b, o + A_START],
                       A[b, o + A_END], A[b, o + A_PERIOD], A[b, o + A_DURATION], t,
                       v2v_period_s)


@nb.njit(cache=True, error_model="numpy", fastmath=_FM, inline="always")
def attack_window(A: np.ndarray, b: int, t: float, v2v_period_s: float) -> bool:
    """Is any stage of scenario ``b``'s attack open at ``t``?"""
    for s in range(N_STAGES):
        if stage_window(A, b, s * N_STAGE, t, v2v_period_s):
            return True
    return False


@nb.njit(cache=True, error_model="numpy", fastmath=_FM, inline="always")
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


@nb.njit(cache=True, error_model="numpy", fastmath=_FM, inline="always")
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


@nb.njit(cache=True, error_model="numpy", fastmath=_FM, inline="always")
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


@nb.njit(cache=True, error_model="numpy", fastmath=_FM, inline="always")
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


# ------------------------------------------------------------------------- channel
@nb.njit(cache=True, error_model="numpy", fastmath=_FM, inline="always")
def _log(L: np.ndarray, K: np.ndarray, b: int, t: float, send: float, seq: float,
         sender: float, accel: float, speed: float, true_a: float, true_v: float,
         tampered: float, fabricated: float, status: int, attack: float) -> int:
    n = int(K[b, K_LOG_N])
    if n >= L.shape[1]:
        if L.shape[1] > 0:
            K[b, K_LOG_OVERFLOW] = 1.0
        return -1
    L[b, n, L_T] = t
    L[b, n, L_SEND] = send
    L[b, n, L_SEQ] = seq
    L[b, n, L_SENDER] = sender
    L[b, n, L_ACCEL] = accel
    L[b, n, L_SPEED] = speed
    L[b, n, L_TRUE_A] = true_a
    L[b, n, L_TRUE_V] = true_v
    L[b, n, L_TAMPERED] = tampered
    L[b, n, L_FABRICATED] = fabricated
    L[b, n, L_STATUS] = status
    L[b, n, L_ATTACK] = attack
    K[b, K_LOG_N] = n + 1
    return n


@nb.njit(cache=True, error_model="numpy", fastmath=_FM, inline="always")
def _enqueue(Q: np.ndarray, V: np.ndarray, b: int, j: int, arrive: float, send: float,
             seq: float,
             sender: float, accel: float, speed: float, true_a: float, true_v: float,
             tampered: float, fabricated: float, attack: float) -> bool:
    for s in range(QUEUE_SLOTS):
        if Q[b, j, s, M_ACTIVE] == 0.0:
            Q[b, j, s, M_ACTIVE] = 1.0
            Q[b, j, s, M_ARRIVE] = arrive
            Q[b, j, s, M_SEND] = send
            Q[b, j, s, M_SEQ] = seq
            Q[b, j, s, M_SENDER] = sender
            Q[b, j, s, M_ACCEL] = accel
            Q[b, j, s, M_SPEED] = speed
            Q[b, j, s, M_TRUE_A] = true_a
            Q[b, j, s, M_TRUE_V] = true_v
            Q[b, j, s, M_TAMPERED] = tampered
            Q[b, j, s, M_FABRICATED] = fabricated
            Q[b, j, s, M_ATTACK] = attack
            if arrive < V[b, j, V_NEXT_ARRIVAL]:
                V[b, j, V_NEXT_ARRIVAL] = arrive
            return True
    return False


@nb.njit(cache=True, error_model="numpy", fastmath=_FM, inline="always")
def _latency(P: np.ndarray, b: int, key: np.uint64, veh: int, counter: int) -> float:
    lo = P[b, P_LAT_MIN]
    return lo + (P[b, P_LAT_MAX] - lo) * rand_u(key, S_LATENCY, veh, counter)


@nb.njit(cache=True, error_model="numpy", fastmath=_FM, inline="always")
def _deliver(P: np.ndarray, V: np.ndarray, Q: np.ndarray, L: np.ndarray, K: np.ndarray,
             b: int, j: int, t: float, is_ego: bool,
             v2v_rate_hz: float = DEFAULT_V2V_RATE_HZ) -> None:
    """Hand every message that has arrived to receiver ``j``'s acceptance checks.

    In order: the sender must be ``j - 1`` (``ST_WRONG_SENDER``), every field finite
    (``ST_NONFINITE``), the sequence number inside the window (below), the send time at
    most ``P_STALE`` old and not in the future (``ST_STALE``).

    Sequence window: with ``h`` the held number and ``t_h`` its send time, a message is
    accepted only if ``h < seq <= h + (t - t_h) * v2v_rate_hz + SEQ_SLACK``; the sender
    cannot have counted further since. Not above ``h``: ``ST_OLD_SEQ``; above the bound:
    ``ST_SEQ_JUMP`` (one forged number such as ``2**63 - 1`` no longer locks the receiver
    out). Before the first message ``h = 0`` and ``t_h = 0``, the start of the drive.

    Resynchronisation: a fresh, finite, right-sender message with ``seq >= 1`` that the
    window rejects as jumped, or as old by more than ``SEQ_SLACK`` (``seq < h -
    SEQ_SLACK``: another counter, not a late or shadowed message, which the sender's own
    counting catches up with), is a candidate. A candidate 1 to ``SEQ_SLACK`` above the
    previous candidate extends the run, any other starts a run of one, and every
    acceptance ends the run. The ``RESYNC_RUN``-th candidate of a run is accepted and
    becomes the new base: a sender that restarts its counter (or really jumps) is followed
    again from its ``RESYNC_RUN``-th message, and a base an attacker managed to plant is
    shaken off by the genuine stream as soon as the attacker stops. An attacker's forged
    counter gets in this way only while no message of the held stream is accepted for
    ``RESYNC_RUN`` of its messages in a row (jamming, a burst of losses, a burst of
    forged messages), and it is then no stronger than a masquerade with a small jump.
    Comparisons and subtractions only, in float64: no number, however large (``2**63``,
    ``1e308``), is converted to an integer, and since the held number is 0 or above and
    candidates are 1 or above, no difference of finite numbers here can overflow.
    """
    if V[b, j, V_NEXT_ARRIVAL] > t + 1e-9:
        return
    stale = P[b, P_STALE]
    while True:
        best = -1
        best_t = t + 1e-9
        nxt = np.inf
        for s in range(QUEUE_SLOTS):
            if Q[b, j, s, M_ACTIVE] != 0.0:
                arr = Q[b, j, s, M_ARRIVE]
                if arr <= best_t:
                    if best >= 0 and Q[b, j, best, M_ARRIVE] < nxt:
                        nxt = Q[b, j, best, M_ARRIVE]
                    best = s
                    best_t = arr
                elif arr < nxt:
                    nxt = arr
        if best < 0:
            V[b, j, V_NEXT_ARRIVAL] = nxt
            return
        q = Q[b, j, best]
        q[M_ACTIVE] = 0.0
        accel = q[M_ACCEL]
        speed = q[M_SPEED]
        seq = q[M_SEQ]
        send = q[M_SEND]
        if q[M_SENDER] != j - 1:
            status = ST_WRONG_SENDER
        elif not (np.isfinite(accel) and np.isfinite(speed) and np.isfinite(send)
                  and np.isfinite(seq)):
            status = ST_NONFINITE
        else:
            fresh = t - send <= stale and send <= t + 1e-9
            held = V[b, j, V_HELD_SEQ]
            if seq <= held:
                status = ST_OLD_SEQ
            elif seq - held > (t - V[b, j, V_HELD_SEND_T]) * v2v_rate_hz + SEQ_SLACK:
                status = ST_SEQ_JUMP
            elif not fresh:
                status = ST_STALE
            else:
                status = ST_ACCEPTED
            if fresh and seq >= 1.0 and (status == ST_SEQ_JUMP or seq < held - SEQ_SLACK):
                step = seq - V[b, j, V_SEQ_CAND]
                if V[b, j, V_SEQ_RUN] > 0.0 and step >= 1.0 and step <= SEQ_SLACK:
                    V[b, j, V_SEQ_RUN] += 1.0
                else:
                    V[b, j, V_SEQ_RUN] = 1.0
                V[b, j, V_SEQ_CAND] = seq
                if V[b, j, V_SEQ_RUN] >= RESYNC_RUN:
                    status = ST_ACCEPTED
        idx = -1
        if is_ego:
            idx = _log(L, K, b, t, send, seq, q[M_SENDER], accel, speed,
                       q[M_TRUE_A], q[M_TRUE_V], q[M_TAMPERED], q[M_FABRICATED], status,
                       q[M_ATTACK])
            if status == ST_ACCEPTED:
                K[b, K_ACCEPTED] += 1.0
            else:
                K[b, K_REJECTED] += 1.0
        if status == ST_ACCEPTED:
            V[b, j, V_HELD_A] = accel
            V[b, j, V_HELD_V] = speed
            V[b, j, V_HELD_SEND_T] = send
            V[b, j, V_HELD_SEQ] = seq
            V[b, j, V_HELD_TAMPERED] = q[M_TAMPERED]
            V[b, j, V_HELD_TRUE_A] = q[M_TRUE_A]
            V[b, j, V_HELD_ID] = idx
            V[b, j, V_MSG_NEW] = 1.0
            V[b, j, V_SEQ_RUN] = 0.0


@nb.njit(cache=True, error_model="numpy", fastmath=_FM, inline="always")
def _inject(P: np.ndarray, A: np.ndarray, V: np.ndarray, Q: np.ndarray, R: np.ndarray,
            K: np.ndarray, keys: np.ndarray, b: int, k: int, t: float, dt: float, ego: int,
            v2v_period_s: float) -> None:
    """Fabricated messages on the ego's link: fabrication, masquerade, replay, flooding."""
    for s in range(N_STAGES):
        o = s * N_STAGE
        action = A[b, o + A_ACTION]
        if action == ACT_INJECT or action == ACT_REPLAY or action == ACT_FLOOD:
            _inject_stage(P, A, V, Q, R, K, keys, b, o, k, t, dt, ego, v2v_period_s)


@nb.njit(cache=True, error_model="numpy", fastmath=_FM, inline="always")
def _inject_stage(P: np.ndarray, A: np.ndarray, V: np.ndarray, Q: np.ndarray, R: np.ndarray,
                  K: np.ndarray, keys: np.ndarray, b: int, o: int, k: int, t: float,
                  dt: float, ego: int, v2v_period_s: float) -> None:
    action = A[b, o + A_ACTION]
    pred = ego - 1
    if action == ACT_FLOOD:
        if not stage_window(A, b, o, t, v2v_period_s):
            return
        K[b, K_FLOOD_PKTS] += A[b, o + A_BURST] * dt
        if A[b, o + A_SPOOF] == 0.0:
            return
    elif A[b, o + A_FREQ] == FREQ_DISCRETE:
        start = A[b, o + A_START] + A[b, o + A_PHASE]
        if t < start or t >= A[b, o + A_END]:
            return
        idx = math.floor((t - start) / A[b, o + A_PERIOD])
        if idx <= A[b, o + A_INJ_IDX]:
            return
        A[b, o + A_INJ_IDX] = idx
    else:
        if not stage_window(A, b, o, t, v2v_period_s):
            return
        interval = max(1, int(round(1.0 / (A[b, o + A_RATE] * dt))))
        k0 = int(round((A[b, o + A_START] + A[b, o + A_PHASE]) / dt))
        if k < k0 or (k - k0) % interval != 0:
            return
    akey = keys[b, 1]
    true_a = V[b, pred, V_A]
    true_v = V[b, pred, V_V]
    accel = true_a
    speed = true_v
    if action == ACT_FLOOD:
        # a burst repeats the same forged message: one sequence number per genuine one
        seq = V[b, pred, V_SEQ] + A[b, o + A_SEQ_JUMP]
    else:
        # ahead of the genuine stream, never reusing a number the attacker already sent
        seq = max(V[b, pred, V_SEQ] + A[b, o + A_SEQ_JUMP], K[b, K_FAB_SEQ] + 1.0)
        K[b, K_FAB_SEQ] = seq
    if action == ACT_REPLAY:
        if A[b, o + A_SOURCE] >= 0.0:
            # a chosen earlier window: from A_SOURCE on, again and again with A_LOOP
            since = t - A[b, o + A_START]
            if A[b, o + A_LOOP] > 0.0:
                since = since % A[b, o + A_LOOP]
            age = t - (A[b, o + A_SOURCE] + since)
        else:
            age = A[b, o + A_DELAY]
        old_seq = int(V[b, pred, V_SEQ] - round(age / v2v_period_s))
        if old_seq < 1 or V[b, pred, V_SEQ] - old_seq >= REPLAY_SLOTS:
            return
        slot = old_seq % REPLAY_SLOTS
        accel = R[b, slot, R_ACCEL]
        speed = R[b, slot, R_SPEED]
    else:
        if A[b, o + A_FIELD] == 0.0:
            accel = forge(A, b, o, t, akey, k, true_a)
        else:
            speed = forge(A, b, o, t, akey, k, true_v)
    sender = float(pred) if A[b, o + A_SENDER] < 0 else A[b, o + A_SENDER]
    arrive = t + _latency(P, b, keys[b, 0], 50 + ego, k)
    if not _enqueue(Q, V, b, ego, arrive, t, seq, sender, accel, speed, true_a, true_v,
                    1.0, 1.0, 1.0):
        K[b, K_DROPPED] += 1.0


@nb.njit(cache=True, error_model="numpy", fastmath=_FM, inline="always")
def _send(P: np.ndarray, A: np.ndarray, V: np.ndarray, Q: np.ndarray, L: np.ndarray,
          R: np.ndarray, K: np.ndarray, keys: np.ndarray, b: int, k: int, t: float, j: int,
          ego: int, v2v_period_s: float) -> None:
    """Vehicle ``j`` broadcasts its BSM to ``j + 1`` (the caller checks its send slot)."""
    wkey = keys[b, 0]
    seq = V[b, j, V_SEQ] + 1.0
    V[b, j, V_SEQ] = seq
    true_a = V[b, j, V_A]
    true_v = V[b, j, V_V]
    accel = true_a + P[b, P_REP_A_OFFSET] + P[b, P_REP_A_NOISE] * rand_n(
        wkey, S_REPORT, j, int(seq))
    speed = true_v
    receiver = j + 1
    status = -1
    tampered = 0.0
    attacked = 0.0
    if receiver == ego:
        slot = int(seq) % REPLAY_SLOTS
        R[b, slot, R_SEND] = t
        R[b, slot, R_ACCEL] = accel
        R[b, slot, R_SPEED] = speed
        # the stages in order: each mutation changes what the one before left; the first
        # that drops or crowds the message out decides its fate
        for s in range(N_STAGES):
            o = s * N_STAGE
            action = A[b, o + A_ACTION]
            if action != ACT_MUTATE and action != ACT_DROP and action != ACT_FLOOD:
                continue
            # every stage counts its own instants, whatever an earlier stage did
            if not _message_hit(A, b, o, t, v2v_period_s) or status >= 0:
                continue
            attacked = 1.0
            if action == ACT_MUTATE:
                if A[b, o + A_FIELD] == 0.0:
                    new = forge(A, b, o, t, keys[b, 1], int(seq), accel)
                    if new != accel:
                        tampered = 1.0
                    accel = new
                else:
                    new = forge(A, b, o, t, keys[b, 1], int(seq), speed)
                    if new != speed:
                        tampered = 1.0
                    speed = new
            elif action == ACT_DROP:
                status = int(A[b, o + A_DROP_CODE])
            else:
                load = A[b, o + A_BURST] + 1.0 / v2v_period_s
                p_crowd = max(0.0, 1.0 - P[b, P_CAPACITY] / load)
                if rand_u(keys[b, 1], S_CROWD, o, int(seq)) < p_crowd:
                    status = ST_CROWDED_OUT
    if status < 0 and rand_u(wkey, S_LOSS, j, int(seq)) < P[b, P_LOSS]:
        status = ST_LOST
    if status >= 0:
        if receiver == ego:
            _log(L, K, b, t, t, seq, float(j), accel, speed, true_a, true_v, tampered, 0.0,
                 status, attacked)
            K[b, K_DROPPED] += 1.0
        return
    arrive = t + _latency(P, b, wkey, j, int(seq))
    if not _enqueue(Q, V, b, receiver, arrive, t, seq, float(j), accel, speed, true_a, true_v,
                    tampered, 0.0, attacked):
        if receiver == ego:
            K[b, K_DROPPED] += 1.0


# ------------------------------------------------------------------------- stepping
@nb.njit(cache=True, error_model="numpy", fastmath=_FM)
def thw_band(thw: float) -> int:
    """0 below 0.55 s, 1 in 0.55-0.75 s, 2 above."""
    if thw < THW_LOW_S:
        return 0
    if thw <= THW_HIGH_S:
        return 1
    return 2


@nb.njit(cache=True, error_model="numpy", fastmath=_FM)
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


@nb.njit(cache=True, error_model="numpy", fastmath=_FM)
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
    The body is written out here, not split into helpers that take arrays, because numba
    reference-counts array arguments at every call and that costs more than the physics.
    """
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
                            a_des = acc_accel(V[b, j, V_HELD_A], V[b, j, V_VP_MEAS], v_in,
                                              V[b, j, V_GAP_MEAS], d, d)
                        else:
                            a_des = cacc_accel(V[b, j, V_HELD_A], V[b, j, V_VP_MEAS], v_in,
                                               V[b, j, V_GAP_MEAS], d, d)
                    if not np.isfinite(a_des):
                        a_des = -d  # fail safe: a non-finite command brakes
                    a_des = min(max(a_des, -d), 10.0)
                else:
                    a_des = cacc_accel(V[b, j, V_HELD_A], V[b, j, V_VP_MEAS], V[b, j, V_V],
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


@nb.njit(cache=True, error_model="numpy", fastmath=_FM, inline="always")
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


@nb.njit(cache=True, error_model="numpy", fastmath=_FM)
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


LAW_CACC = 0
LAW_ACC = 1
PHASE_BOTH = 0
PHASE_SENSE = 1
PHASE_ACT = 2
