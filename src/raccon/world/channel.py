"""The V2V channel's kernels: sending, injection, latency, queueing, delivery, logging.

Each follower ``j`` receives the messages of ``j - 1`` through a bounded queue
(``Q[b, j]``); :func:`_send` broadcasts a vehicle's message (and applies the attacker's
mutations, drops and flooding on the ego's link), :func:`_inject` puts fabricated, replayed
or spoofed messages on that link, :func:`_deliver` hands arrived messages to the receiver's
checks and sequence window, and :func:`_log` records everything addressed to the ego.

Its kernels are inlined across module boundaries; :mod:`raccon.world.kernel_constants`
says why numba's cache stays right.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from raccon.world.attack_kernels import _message_hit, forge, stage_window
from raccon.world.kernel_constants import FASTMATH
from raccon.world.layout import (
    A_ACTION,
    A_BURST,
    A_DELAY,
    A_DROP_CODE,
    A_END,
    A_FIELD,
    A_FREQ,
    A_INJ_IDX,
    A_LOOP,
    A_PERIOD,
    A_PHASE,
    A_RATE,
    A_SENDER,
    A_SEQ_JUMP,
    A_SOURCE,
    A_SPOOF,
    A_START,
    ACT_DROP,
    ACT_FLOOD,
    ACT_INJECT,
    ACT_MUTATE,
    ACT_REPLAY,
    FREQ_DISCRETE,
    K_ACCEPTED,
    K_DROPPED,
    K_FAB_SEQ,
    K_FLOOD_PKTS,
    K_LOG_N,
    K_LOG_OVERFLOW,
    K_REJECTED,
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
    P_CAPACITY,
    P_LAT_MAX,
    P_LAT_MIN,
    P_LOSS,
    P_REP_A_NOISE,
    P_REP_A_OFFSET,
    P_STALE,
    QUEUE_SLOTS,
    R_ACCEL,
    R_SEND,
    R_SPEED,
    REPLAY_SLOTS,
    ST_ACCEPTED,
    ST_CROWDED_OUT,
    ST_LOST,
    ST_NONFINITE,
    ST_OLD_SEQ,
    ST_SEQ_JUMP,
    ST_STALE,
    ST_WRONG_SENDER,
    V_A,
    V_HELD_A,
    V_HELD_ID,
    V_HELD_SEND_T,
    V_HELD_SEQ,
    V_HELD_TAMPERED,
    V_HELD_TRUE_A,
    V_HELD_V,
    V_MSG_NEW,
    V_NEXT_ARRIVAL,
    V_SEQ,
    V_SEQ_CAND,
    V_SEQ_RUN,
    V_V,
)
from raccon.world.rng import S_CROWD, S_LATENCY, S_LOSS, S_REPORT, rand_n, rand_u

# the receiver's sequence window (see _deliver)
#: messages a sender may be ahead of the time bound: jitter, clock offsets, a modest jump
SEQ_SLACK = 8.0
#: consecutive plausible rejected messages after which the receiver adopts the newest
RESYNC_RUN = 3.0
#: the V2V rate the receiver assumes when its caller does not pass one (WorldConfig's)
DEFAULT_V2V_RATE_HZ = 10.0


@nb.njit(cache=True, error_model="numpy", fastmath=FASTMATH, inline="always")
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


@nb.njit(cache=True, error_model="numpy", fastmath=FASTMATH, inline="always")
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


@nb.njit(cache=True, error_model="numpy", fastmath=FASTMATH, inline="always")
def _latency(P: np.ndarray, b: int, key: np.uint64, veh: int, counter: int) -> float:
    lo = P[b, P_LAT_MIN]
    return lo + (P[b, P_LAT_MAX] - lo) * rand_u(key, S_LATENCY, veh, counter)


@nb.njit(cache=True, error_model="numpy", fastmath=FASTMATH, inline="always")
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


@nb.njit(cache=True, error_model="numpy", fastmath=FASTMATH, inline="always")
def _inject(P: np.ndarray, A: np.ndarray, V: np.ndarray, Q: np.ndarray, R: np.ndarray,
            K: np.ndarray, keys: np.ndarray, b: int, k: int, t: float, dt: float, ego: int,
            v2v_period_s: float) -> None:
    """Fabricated messages on the ego's link: fabrication, masquerade, replay, flooding."""
    for s in range(N_STAGES):
        o = s * N_STAGE
        action = A[b, o + A_ACTION]
        if action == ACT_INJECT or action == ACT_REPLAY or action == ACT_FLOOD:
            _inject_stage(P, A, V, Q, R, K, keys, b, o, k, t, dt, ego, v2v_period_s)


@nb.njit(cache=True, error_model="numpy", fastmath=FASTMATH, inline="always")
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


@nb.njit(cache=True, error_model="numpy", fastmath=FASTMATH, inline="always")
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
