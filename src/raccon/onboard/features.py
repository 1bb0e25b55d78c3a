"""The Predictor's inputs, computed by one kernel on board and when training.

Two feature sets, for the two Predictors evaluated side by side:

* ``PAPER_FEATURES``: the paper-faithful Predictor takes the COMP inputs of the previous
  control step (held V2V acceleration, radar preceding speed, own speed, radar gap). After the
  onset of a sustained bias those inputs are biased too, so it flags only onsets; it is kept
  for comparison.
* ``TRUSTED_FEATURES``: the project's Predictor rests on evidence the attacker cannot forge in
  the same message: the radar history, summarised by a Kalman filter (gap, preceding speed and
  acceleration, and the acceleration estimate 0.1 s and 0.2 s ago, since a V2V value is the
  sender's acceleration at its send time), and the ego's own speed and acceleration. A
  bundle's trusted network reads only the track's part of them (:data:`TRACK_FEATURES`,
  which says why).

Sensor input is checked before it reaches the filter (:func:`sanitize_sensors`): a reading
that is not finite or physically absurd (a gap outside the radar's range of 0.2 m to 1 km,
a speed below -1 m/s or above 100 m/s, an acceleration beyond 30 m/s^2) is a *sensor fault*
(so is an own speed that jumps, and one in doubt before agreeing readings confirm it): the filter
only predicts, the last valid own speed and acceleration stand in, and the fault is reported
so that the Mitigator degrades safely. No such value ever enters the filter state.

:func:`features_step` advances one row; :func:`replay_features` runs recorded drives through
the same function for training, so the features a model was trained on are exactly those it
sees on board (around a sensor fault, see its caveats).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numba as nb
import numpy as np

from raccon.onboard.filters import N_GAINS

PAPER_FEATURES = ("v2v_accel_prev_mps2", "speed_p_prev_mps", "speed_e_prev_mps", "gap_prev_m")
TRUSTED_FEATURES = (
    "gap_kf_m", "speed_p_kf_mps", "accel_p_kf_mps2", "accel_p_kf_lag10_mps2",
    "accel_p_kf_lag20_mps2", "speed_e_mps", "accel_e_mps2", "rel_speed_kf_mps",
)
#: the trusted features that describe the preceding vehicle's own motion as the radar tracks
#: it (its speed, its acceleration now, 0.1 s and 0.2 s ago). The others (the gap, the own
#: speed and acceleration, the relative speed) follow how the ego drives: behind a car on
#: CACC's law, whose own acceleration answers the message, they tell a network what the
#: message said (so a forged one drags the prediction along), and a car that drives
#: otherwise (through the stopping guard, in degrade-to-ACC, after a mitigation) meets inputs
#: its training drives never had. The bundle's trusted Predictor reads only these by default
TRACK_FEATURES = ("speed_p_kf_mps", "accel_p_kf_mps2", "accel_p_kf_lag10_mps2",
                  "accel_p_kf_lag20_mps2")
assert set(TRACK_FEATURES) <= set(TRUSTED_FEATURES)
N_PAPER = len(PAPER_FEATURES)
N_TRUSTED = len(TRUSTED_FEATURES)
#: steps of filtered preceding acceleration kept (the lag-10 and lag-20 features)
HISTORY_STEPS = 21
#: the lag-10 feature: the change of the filtered acceleration over these steps is P's jerk as
#: the radar sees it (the Comparator's manoeuvre allowance)
HISTORY_JERK_STEPS = 10
#: plausible sensor readings; anything else is a sensor fault
RADAR_RANGE_M = 1000.0  # beyond any automotive radar (about 250 m): not a reading
#: below its minimum range (0.2 m for long-range automotive radars) a radar measures nothing:
#: a "stopped object at 0 m" is not a reading (three in a row would stop the ego as a cut-in)
RADAR_MIN_RANGE_M = 0.2
SPEED_MIN_MPS = -1.0
SPEED_MAX_MPS = 100.0
ACCEL_ABS_MAX_MPS2 = 30.0
#: consistency: a radar sample this far from the filter's estimate is an outlier, unless
#: GATE_RUN samples in a row are (a cut-in: the filter then restarts on the new target)
GATE_GAP_M = 3.0
GATE_GAP_FRACTION = 0.2
GATE_SPEED_MPS = 3.0
GATE_RUN = 3
#: consistency: own speed may differ from the last valid one carried on by the measured
#: acceleration by this much (m/s), plus SPEED_JUMP_GROWTH_MPS per second since it was valid
SPEED_JUMP_MPS = 1.0
SPEED_JUMP_GROWTH_MPS = 0.5
#: ... and may fall below it by only this much: in one 10 ms step no road lets the ego lose
#: 0.25 m/s (25 m/s^2), and the speed sensor's noise is 0.02 m/s (a sensor intermittently
#: reading 0 would otherwise drag a slow ego's speed to 0 while it accelerates)
SPEED_DROP_MPS = 0.25
#: own speed is known once this many plausible readings agree, each within SPEED_JUMP_MPS of
#: the one before carried on by the measured acceleration (implausible readings between them
#: are skipped); the first reading alone proves nothing (a sensor reading 0 at 29 m/s would
#: be believed for good)
SPEED_CONFIRM_RUN = 10
#: a radar that has sent no new sample for this long (s) is stale: its held reading is not one
RADAR_STALE_S = 0.25
#: the longest a message's harder braking is back-dated (s) when the radar is blind
ONSET_MAX_S = 0.5
#: the noise ratio (``noise_ratio``): the time constant (s) of its running mean of the
#: squared normalised radar innovations, and the most one sample adds (a cut-in, a restart
#: of the filter or one hard manoeuvre moves it little; a noisier radar or a jerkier leader,
#: sustained, moves it fully)
NOISE_TAU_S = 30.0
NOISE_NIS_CLIP = 9.0
#: ... it counts a radar sample only once the filter has tracked the radar this long without a
#: refused reading (s): a filter that has just started, restarted on a new target or come
#: back from dead reckoning (which fresh messages steer) is not converged, and its
#: innovations say nothing of the noise; the Comparator's manoeuvre allowance waits as long.
#: Three time constants of the steady-state filter's slowest mode (1.0 s): an error the
#: messages put into the dead reckoning is down to 5 % when samples count again
NOISE_SETTLE_S = 3.0
#: ... and weighs a sample by at most this much time (s; the default radar's period, 25 Hz): a
#: sample after a gap stands for itself, not for the gap (with a slower radar the running
#: mean's time constant grows in proportion). Samples at F_max (in mitigation, which the
#: training drives never are) count for their shorter period; the radar's correlated noise
#: makes the ratio there about 10 % higher than at the normal rate (measured), which widens
#: the thresholds as much during a long mitigation (left out, a vehicle mitigating from its
#: start would never measure its noise)
NOISE_SAMPLE_MAX_S = 0.04

#: per-row feature state (a field of the on-board state record; see kernel.STATE_DTYPE)
FEATURE_FIELDS = (
    ("gap_kf_m", "f8"), ("speed_p_kf_mps", "f8"), ("accel_p_kf_mps2", "f8"),
    ("v2v_prev_mps2", "f8"), ("speed_p_prev_mps", "f8"), ("speed_e_prev_mps", "f8"),
    ("gap_prev_m", "f8"), ("started", "f8"), ("fast", "f8"),
    ("speed_e_valid_mps", "f8"), ("accel_e_valid_mps2", "f8"),
    ("gate_run", "f8"), ("radar_gated", "f8"), ("own_fault_s", "f8"),
    ("cand_gap_m", "f8"), ("cand_speed_p_mps", "f8"), ("speed_seen", "f8"),
    ("radar_age_s", "f8"), ("speed_run", "f8"), ("speed_doubt", "f8"),
    ("kf_epoch", "f8"),  # counts the filter's starts and restarts (a new target)
    ("noise_nis", "f8"), ("noise_age_s", "f8"), ("noise_n", "f8"),  # the noise ratio
    ("settle_s", "f8"),  # time the filter has tracked the radar without a refused reading
)
FEATURE_DTYPE = np.dtype(list(FEATURE_FIELDS), align=True)


@nb.njit(cache=True, error_model="numpy", inline="always")
def _plausible(x: float, lo: float, hi: float) -> bool:
    return np.isfinite(x) and lo <= x <= hi


@nb.njit(cache=True, error_model="numpy", inline="always")
def sanitize_sensors(s, gap: float, v_p: float, v_e: float, a_e: float, radar_new: bool,
                     dt: float, accel_cap: float = np.inf
                     ) -> tuple[float, float, float, float, bool, bool]:
    """The readings to use and whether the radar and the own speed are valid.

    Beyond range checks, readings must be fresh (a radar silent for more than
    :data:`RADAR_STALE_S` is stale) and consistent with what came before: a new radar
    sample far from the filter's estimate (:data:`GATE_GAP_M` plus :data:`GATE_GAP_FRACTION`
    of the gap, or :data:`GATE_SPEED_MPS`) is an outlier, held until the next sample, unless
    :data:`GATE_RUN` samples in a row are (a cut-in: the filter restarts on the new target);
    own speed must follow the last valid one carried on by the measured acceleration, and is
    believed only after :data:`SPEED_CONFIRM_RUN` agreeing readings (until then a reading that
    disagrees, or none, puts it in doubt: ``s.speed_doubt``, and the step does not accelerate;
    the very first plausible reading is used for its own step, unverified).
    An invalid radar reading is replaced by the filter's estimate; an invalid own speed by
    the carried-on one; an invalid acceleration by the last valid one. ``accel_cap`` bounds
    the acceleration the carried-on speed assumes: once the ego's own fault braking is
    commanded, an accelerometer showing less braking than that is not believed (the same
    fault may hold it), so the carried speed falls as the ego does and the true reading is
    believed again when it returns (else a stopped ego would wait, braking, for the
    tolerance to grow).
    """
    s.radar_age_s = 0.0 if radar_new else s.radar_age_s + dt
    radar_ok = (_plausible(gap, RADAR_MIN_RANGE_M, RADAR_RANGE_M)
                and _plausible(v_p, SPEED_MIN_MPS, SPEED_MAX_MPS)
                and s.radar_age_s <= RADAR_STALE_S)
    if radar_ok and s.started != 0.0:
        if radar_new:
            outlier = (abs(gap - s.gap_kf_m) > GATE_GAP_M + GATE_GAP_FRACTION * abs(s.gap_kf_m)
                       or abs(v_p - s.speed_p_kf_mps) > GATE_SPEED_MPS)
            if not outlier:
                s.gate_run = 0.0
                s.radar_gated = 0.0
            else:
                # a run grows only while the outliers agree with each other (a new target)
                agree = (s.gate_run > 0.0
                         and abs(gap - s.cand_gap_m) <= GATE_GAP_M + GATE_GAP_FRACTION
                         * abs(s.cand_gap_m)
                         and abs(v_p - s.cand_speed_p_mps) <= GATE_SPEED_MPS)
                run = s.gate_run + 1.0 if agree else 1.0
                s.cand_gap_m = gap
                s.cand_speed_p_mps = v_p
                if run >= GATE_RUN:  # the filter restarts on the new target
                    s.gate_run = 0.0
                    s.radar_gated = 0.0
                    s.kf_epoch += 1.0
                    s.settle_s = 0.0
                    s.gap_kf_m = gap
                    s.speed_p_kf_mps = v_p
                    s.accel_p_kf_mps2 = 0.0
                else:
                    s.gate_run = run
                    s.radar_gated = 1.0
        if s.radar_gated != 0.0:
            radar_ok = False
    if not radar_ok:
        gap = s.gap_kf_m
        v_p = s.speed_p_kf_mps
    if _plausible(a_e, -ACCEL_ABS_MAX_MPS2, ACCEL_ABS_MAX_MPS2):
        s.accel_e_valid_mps2 = a_e
        accel_ok = True
    else:
        a_e = s.accel_e_valid_mps2
        accel_ok = False
    speed_ok = _plausible(v_e, SPEED_MIN_MPS, SPEED_MAX_MPS)
    if s.speed_seen != 0.0:
        carried = max(s.speed_e_valid_mps + min(s.accel_e_valid_mps2, accel_cap) * dt, 0.0)
        grow = SPEED_JUMP_GROWTH_MPS * s.own_fault_s
        if speed_ok and (v_e - carried > SPEED_JUMP_MPS + grow
                         or carried - v_e > SPEED_DROP_MPS + grow):
            speed_ok = False
        if not speed_ok:
            v_e = carried
    else:
        # not yet confirmed: SPEED_CONFIRM_RUN plausible readings, each agreeing with the one
        # before (implausible ones in between are skipped, not counted), confirm it; a reading
        # that breaks the run, or one that is no reading, puts it in doubt until then. A
        # plausible reading is used meanwhile (a clean start behaves as if confirmed).
        carried = max(s.speed_e_valid_mps + min(s.accel_e_valid_mps2, accel_cap) * dt, 0.0)
        if speed_ok:
            if s.speed_run > 0.0 and abs(v_e - carried) > SPEED_JUMP_MPS:
                s.speed_doubt = 1.0
                s.speed_run = 0.0
            s.speed_run += 1.0
            if s.speed_run >= SPEED_CONFIRM_RUN:
                s.speed_seen = 1.0
                s.speed_doubt = 0.0
            speed_ok = s.speed_doubt == 0.0
        else:
            s.speed_doubt = 1.0  # no reading (yet): the carried speed is a guess
            v_e = carried
    if speed_ok:
        s.own_fault_s = 0.0
    else:
        s.own_fault_s += dt
    s.speed_e_valid_mps = v_e
    return gap, v_p, v_e, a_e, radar_ok, speed_ok and accel_ok


@nb.njit(cache=True, error_model="numpy", inline="always")
def features_step(s, gains: np.ndarray, hist: np.ndarray, pos: int, b: int,
                  gap: float, v_p: float, v_e: float, a_e: float, v2v: float,
                  radar_new: bool, radar_ok: bool, v2v_fresh: bool, d: float, dt: float,
                  xt: np.ndarray, xp: np.ndarray, onset_s: float = 0.0) -> None:
    """Advance row ``b``'s Kalman filter and histories by one control step.

    ``s`` is the row's state record (fields of :data:`FEATURE_FIELDS`), ``gains`` its filter
    gains (normal then fast radar rate, row-major 3x2 each), ``hist`` the (HISTORY_STEPS, B)
    ring of filtered accelerations at position ``pos``. The inputs must already be sanitized.
    While the radar gives no valid reading (``radar_ok`` false) the filter dead-reckons, and a
    fresh message reporting harder braking than it assumes (down to the road's limit ``d``)
    is taken into the prediction: with the radar blind, P's braking is known only from there.
    It is back-dated by ``onset_s``: the message before reported no such braking, so P may
    have braked so since then (the time since that message arrived, at most
    :data:`ONSET_MAX_S`), and the dead-reckoned speed and gap are lowered accordingly.
    Writes the trusted features into ``xt`` and the paper's into ``xp``.

    Each new radar sample also updates ``s.noise_nis``, the running mean (time constant
    :data:`NOISE_TAU_S`) of its squared innovations, each divided by the variance the filter
    expects at the rate it came at (``gains[12:16]``) and averaged over gap and speed (at most
    :data:`NOISE_NIS_CLIP` a sample), once the filter has tracked the radar for
    :data:`NOISE_SETTLE_S` (``s.settle_s``). Its square root, the noise ratio, is the
    Comparator's measure of how much noisier than nominal its trusted inputs are: the radar's
    noise, and the preceding car's own manoeuvres (which its sender could make jerkier on
    purpose: the Comparator bounds what that buys).
    """
    if not radar_ok and v2v_fresh and s.started != 0.0 and v2v < s.accel_p_kf_mps2:
        a_new = max(v2v, -d)
        if a_new < s.accel_p_kf_mps2:
            da = s.accel_p_kf_mps2 - a_new
            w = min(max(onset_s, 0.0), ONSET_MAX_S)
            s.speed_p_kf_mps = max(s.speed_p_kf_mps - da * w, 0.0)
            s.gap_kf_m -= 0.5 * da * w * w
            s.accel_p_kf_mps2 = a_new
    if s.started == 0.0:
        if radar_ok:  # the filter starts on the first valid radar reading
            s.gap_kf_m = gap
            s.speed_p_kf_mps = v_p
            s.accel_p_kf_mps2 = 0.0
            s.v2v_prev_mps2 = v2v
            s.speed_p_prev_mps = v_p
            s.speed_e_prev_mps = v_e
            s.gap_prev_m = gap
            s.started = 1.0
            s.kf_epoch += 1.0
            s.settle_s = 0.0
    else:
        s.gap_kf_m += (s.speed_p_kf_mps - v_e) * dt + 0.5 * s.accel_p_kf_mps2 * dt * dt
        s.speed_p_kf_mps += s.accel_p_kf_mps2 * dt
        if not radar_ok and s.speed_p_kf_mps < 0.0:  # dead reckoning: P stops, never reverses
            s.speed_p_kf_mps = 0.0
            s.accel_p_kf_mps2 = max(s.accel_p_kf_mps2, 0.0)
    s.settle_s = s.settle_s + dt if (radar_ok and s.started != 0.0) else 0.0
    s.noise_age_s += dt
    if radar_new:
        o = 6 if s.fast > 0.5 else 0
        ig = gap - s.gap_kf_m
        iv = v_p - s.speed_p_kf_mps
        if s.settle_s >= NOISE_SETTLE_S:  # the innovations against their nominal variances
            # at this rate, in a running mean over NOISE_TAU_S (a plain mean until there are
            # that many)
            nis = min(0.5 * (ig * ig * gains[12 + o // 3] + iv * iv * gains[13 + o // 3]),
                      NOISE_NIS_CLIP)
            s.noise_n += 1.0
            w = max(min(s.noise_age_s, NOISE_SAMPLE_MAX_S) / NOISE_TAU_S, 1.0 / s.noise_n)
            s.noise_nis += w * (nis - s.noise_nis)
        s.noise_age_s = 0.0
        s.gap_kf_m += gains[o + 0] * ig + gains[o + 1] * iv
        s.speed_p_kf_mps += gains[o + 2] * ig + gains[o + 3] * iv
        s.accel_p_kf_mps2 += gains[o + 4] * ig + gains[o + 5] * iv
    hist[pos, b] = s.accel_p_kf_mps2
    xt[0] = s.gap_kf_m
    xt[1] = s.speed_p_kf_mps
    xt[2] = s.accel_p_kf_mps2
    xt[3] = hist[(pos - HISTORY_JERK_STEPS) % HISTORY_STEPS, b]
    xt[4] = hist[(pos - 20) % HISTORY_STEPS, b]
    xt[5] = v_e
    xt[6] = a_e
    xt[7] = s.speed_p_kf_mps - v_e
    xp[0] = s.v2v_prev_mps2
    xp[1] = s.speed_p_prev_mps
    xp[2] = s.speed_e_prev_mps
    xp[3] = s.gap_prev_m
    s.v2v_prev_mps2 = v2v
    s.speed_p_prev_mps = v_p
    s.speed_e_prev_mps = v_e
    s.gap_prev_m = gap


@nb.njit(cache=True, error_model="numpy")
def _replay(S: np.ndarray, G: np.ndarray, gap: np.ndarray, v_p: np.ndarray, v_e: np.ndarray,
            a_e: np.ndarray, v2v: np.ndarray, radar_new: np.ndarray, fast: np.ndarray,
            no_comm: np.ndarray, radar_fault: np.ndarray, d_max: np.ndarray, dt: float,
            paper: np.ndarray, trusted: np.ndarray, nis: np.ndarray,
            settled: np.ndarray) -> None:
    n_steps, batch = gap.shape
    hist = np.zeros((HISTORY_STEPS, batch))
    xt = np.empty(N_TRUSTED)
    xp = np.empty(N_PAPER)
    for t in range(n_steps):
        pos = (t + 1) % HISTORY_STEPS
        for b in range(batch):
            s = S[b]
            s.fast = fast[t, b]
            g, vp, ve, ae, radar_ok, _own_ok = sanitize_sensors(
                s, gap[t, b], v_p[t, b], v_e[t, b], a_e[t, b], radar_new[t, b], dt)
            radar_ok = radar_ok and not radar_fault[t, b]
            v = v2v[t, b] if np.isfinite(v2v[t, b]) else 0.0
            features_step(s, G[b], hist, pos, b, g, vp, ve, ae, v,
                          radar_new[t, b] and radar_ok, radar_ok, not no_comm[t, b],
                          d_max[b], dt, xt, xp)
            trusted[t, b, :] = xt
            paper[t, b, :] = xp
            nis[t, b] = s.noise_nis
            settled[t, b] = s.settle_s >= NOISE_SETTLE_S


class Replay(NamedTuple):
    """What :func:`replay_features` gives: per step and drive, the paper's features
    (n_steps, B, 4), the trusted ones (n_steps, B, 8), the running mean of the squared
    normalised radar innovations (n_steps, B; the noise ratio is its root) and whether the
    filter had settled (n_steps, B; see :data:`NOISE_SETTLE_S`)."""

    paper: np.ndarray
    trusted: np.ndarray
    noise_nis: np.ndarray
    settled: np.ndarray


def _input(x: Any, dtype: Any, shape: tuple[int, ...]) -> np.ndarray:
    """``x`` as a C-contiguous array of ``shape``, read-only whatever the caller gave (a
    broadcast view is read-only, a copy is not: one type for the compiled replay, else each
    kind of call compiles its own, 10 s and more on a cold cache)."""
    a = np.ascontiguousarray(np.broadcast_to(np.asarray(x, dtype), shape))
    a.flags.writeable = False  # this view or copy only: the caller's array is left alone
    return a


def replay_features(gains: np.ndarray, dt_s: float, gap_m: np.ndarray,
                    speed_p_mps: np.ndarray, speed_e_mps: np.ndarray, accel_e_mps2: np.ndarray,
                    v2v_accel_mps2: np.ndarray, radar_new: np.ndarray,
                    fast: np.ndarray | None = None, no_comm: np.ndarray | None = None,
                    radar_fault: np.ndarray | None = None,
                    d_max_mps2: np.ndarray | float = 8.0) -> Replay:
    """The paper's and the trusted features of recorded drives, as the vehicle computed them.

    Inputs are (n_steps, B) arrays in time order (B drives side by side); ``gains`` is
    (B, N_GAINS) (see :func:`raccon.onboard.filters.filter_gains`); ``fast`` marks the steps
    whose
    radar filter ran at F_max (the step after a mitigation step on board); ``no_comm`` the
    steps without a fresh message and ``radar_fault`` those whose radar reading the vehicle
    refused (the filter then dead-reckoned on the messages; ``d_max_mps2`` is each drive's
    road limit, (B,)). Returns a :class:`Replay`.

    For drives whose sensors never failed (every training drive, and every fleet row that
    retraining keeps) these are exactly the vehicle's features. Around a refused reading they
    can differ: the replay knows no message arrival times (no back-dating of a reported
    braking while the radar is blind) and not the fault braking (no cap on the carried own
    speed). Such rows are in mitigation on board, and retraining drops them with their
    surroundings.
    """
    shape = np.shape(gap_m)
    gap, vp, ve, ae, v2v = (_input(x, np.float64, shape)
                            for x in (gap_m, speed_p_mps, speed_e_mps, accel_e_mps2,
                                      v2v_accel_mps2))
    radar = _input(radar_new, bool, shape)
    fast_ = _input(0.0 if fast is None else fast, np.float64, shape)
    flags = [_input(False if f is None else f, bool, shape) for f in (no_comm, radar_fault)]
    n_steps, batch = shape
    d = _input(d_max_mps2, np.float64, (batch,))
    state = np.zeros(batch, FEATURE_DTYPE)
    paper = np.empty((n_steps, batch, N_PAPER))
    trusted = np.empty((n_steps, batch, N_TRUSTED))
    nis = np.empty((n_steps, batch))
    settled = np.empty((n_steps, batch), bool)
    g = _input(gains, np.float64, np.shape(gains))
    if g.shape != (batch, N_GAINS):  # the kernel reads every column: refuse, never guess
        raise ValueError(f"gains: got shape {g.shape}; expected ({batch}, {N_GAINS}) (see "
                         "raccon.onboard.filters.filter_gains)")
    _replay(state, g, gap, vp, ve, ae, v2v, radar, fast_, flags[0], flags[1], d, dt_s, paper,
            trusted, nis, settled)
    return Replay(paper, trusted, nis, settled)
