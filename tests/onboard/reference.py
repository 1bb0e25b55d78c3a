"""An independent numpy implementation of the on-board step: the compiled kernel's oracle.

Written from the algorithm's description (see the docstrings of :mod:`raccon.onboard.kernel`
and its components), vectorised over the batch with numpy, sharing no code with the kernel
but the constants and the trained networks' numpy ``predict``. Tests drive both with the same
observations, hostile ones included, and require the same decisions.
"""

from __future__ import annotations

import numpy as np

from raccon.onboard.features import (
    ACCEL_ABS_MAX_MPS2,
    GATE_GAP_FRACTION,
    GATE_GAP_M,
    GATE_RUN,
    GATE_SPEED_MPS,
    HISTORY_STEPS,
    NOISE_NIS_CLIP,
    NOISE_SAMPLE_MAX_S,
    NOISE_SETTLE_S,
    NOISE_TAU_S,
    ONSET_MAX_S,
    RADAR_MIN_RANGE_M,
    RADAR_RANGE_M,
    RADAR_STALE_S,
    SPEED_CONFIRM_RUN,
    SPEED_DROP_MPS,
    SPEED_JUMP_GROWTH_MPS,
    SPEED_JUMP_MPS,
    SPEED_MAX_MPS,
    SPEED_MIN_MPS,
)
from raccon.onboard.filters import steady_state
from raccon.onboard.kernel import BLIND_S
from raccon.onboard.lag_id import (
    LAG_FIRST_S,
    LAG_FIT_MIN_R2,
    LAG_GAIN_MAX,
    LAG_GAIN_MIN,
    LAG_GAIN_SPREAD,
    LAG_GAIN_STEP,
)
from raccon.onboard.mitigator import FAULT_BRAKE_SHORTFALL_MPS2
from raccon.onboard.plausibility import GUARD_MAX_STEPS, GUARD_TOL_SHARE
from raccon.onboard.runtime import OnboardRuntime
from raccon.world import layout as lay
from raccon.world.control import (
    A_MAX_MPS2,
    G_MIN_M,
    K_A,
    K_G_PER_S2,
    K_V_PER_S,
    T_GAP_ACC_S,
    T_GAP_CACC_S,
)

D_FALLBACK = 4.0


def law(a_p, v_p, v_e, gap, d, t_gap, extra):  # noqa: ANN001, ANN201
    """COMP in numpy: gap control + extra, collision avoidance, limits."""
    a = extra + (K_A * a_p + K_V_PER_S * (v_p - v_e) + K_G_PER_S2 * (gap - v_e * t_gap - G_MIN_M))
    g_safe = 0.1 * v_e + v_e * v_e / (2.0 * d) - v_p * v_p / (2.0 * d) + G_MIN_M
    a = np.where(a > A_MAX_MPS2, A_MAX_MPS2, np.where(a < -d, -d, a))
    return np.where(gap <= g_safe, -d, a)


def worst_thw(a_e, gap, v_e, v_p, d, h):  # noqa: ANN001, ANN201
    t_p = np.minimum(h, v_p / np.maximum(d, 1e-6))
    dist_p = v_p * t_p - 0.5 * d * t_p * t_p
    t_e = np.where(a_e >= 0.0, h, np.minimum(h, v_e / np.maximum(-a_e, 1e-6)))
    dist_e = v_e * t_e + 0.5 * a_e * t_e * t_e
    v_h = np.maximum(v_e + a_e * t_e, 0.0)
    gap_h = gap + dist_p - dist_e
    return np.where(gap_h >= 0.0, gap_h / np.maximum(v_h, 1.0), gap_h / np.maximum(v_e, 1.0))


def stop_margin(c, gap, v_e, v_p, d, hold, lag, a_now, share=1.0):  # noqa: ANN001, ANN201
    """The lagged stopping model, vectorised (see plausibility.stop_margin_m)."""
    tau = np.maximum(lag, 1e-3)
    v0 = np.maximum(v_e, 0.0)
    c = np.where(c >= 0.0, c, share * c)  # a braking command, as the brakes deliver it
    k = np.exp(-hold / tau)
    v1 = v0 + c * hold + (a_now - c) * tau * (1.0 - k)
    lo_t, hi_t = np.zeros_like(v1), np.full_like(v1, hold)
    for _ in range(30):
        mid = 0.5 * (lo_t + hi_t)
        up = v0 + c * mid + (a_now - c) * tau * (1.0 - np.exp(-mid / tau)) > 0.0
        lo_t, hi_t = np.where(up, mid, lo_t), np.where(up, hi_t, mid)
    th = hi_t
    x_hold = np.maximum(v0 * th + 0.5 * c * th * th
                        + (a_now - c) * tau * (th - tau * (1.0 - np.exp(-th / tau))), 0.0)
    x1 = np.maximum(v0 * hold + 0.5 * c * hold * hold
                    + (a_now - c) * tau * (hold - tau * (1.0 - k)), 0.0)
    de = share * d  # what the ego's brakes deliver
    b = c + (a_now - c) * k + de
    t = np.maximum((v1 + b * tau) / de, 0.0)
    for _ in range(4):
        e = np.exp(-t / tau)
        slope = -de + b * e
        step = np.where(slope < -1e-9, (v1 - de * t + b * tau * (1.0 - e))
                        / np.where(slope < -1e-9, slope, -1.0), 0.0)
        t = np.maximum(t - step, 0.0)
    x2 = np.maximum(v1 * t - 0.5 * de * t * t + b * tau * (t - tau * (1.0 - np.exp(-t / tau))),
                    0.0)
    x = np.where(v1 <= 0.0, x_hold, x1 + x2)
    return gap + v_p * v_p / (2.0 * d) - x - G_MIN_M


def guard(cmd, gap, v_e, v_p, d, hold, lag, a_now, share=1.0):  # noqa: ANN001, ANN201
    """The largest safe command: Illinois regula falsi on the margin, a bisection where two
    steps did not halve the bracket; vectorised."""
    a0 = a_now
    d = np.asarray(d, float) + np.zeros_like(cmd, dtype=float)
    m_hi = stop_margin(cmd, gap, v_e, v_p, d, hold, lag, a0, share)
    m_lo = stop_margin(-d, gap, v_e, v_p, d, hold, lag, a0, share)
    ok, hopeless = m_hi >= 0.0, m_lo < 0.0
    lo, hi = -d, cmd.astype(float)
    tol = (cmd + d) * GUARD_TOL_SHARE
    kept = np.zeros(cmd.shape, int)
    w_prev = hi - lo
    w_prev2 = 2.0 * w_prev
    for _ in range(GUARD_MAX_STEPS):
        w = hi - lo
        run = ~ok & ~hopeless & (w > tol)
        if not run.any():
            break
        with np.errstate(divide="ignore", invalid="ignore"):
            sec = lo + w * (m_lo / (m_lo - m_hi))
        sec = np.minimum(np.maximum(sec, lo + 0.25 * tol), hi - 0.25 * tol)
        x = np.where(w > 0.5 * w_prev2, lo + 0.5 * w, sec)
        w_prev2 = np.where(run, w_prev, w_prev2)
        w_prev = np.where(run, w, w_prev)
        m = stop_margin(x, gap, v_e, v_p, d, hold, lag, a0, share)
        good, bad = run & (m >= 0.0), run & ~(m >= 0.0)
        m_hi = np.where(good & (kept == 1), 0.5 * m_hi, m_hi)
        m_lo = np.where(bad & (kept == -1), 0.5 * m_lo, m_lo)
        lo, m_lo = np.where(good, x, lo), np.where(good, m, m_lo)
        hi, m_hi = np.where(bad, x, hi), np.where(bad, m, m_hi)
        kept = np.where(good, 1, np.where(bad, -1, kept))
    return np.where(ok, cmd, np.where(hopeless, -d, lo))


def _plausible(x, lo, hi):  # noqa: ANN001, ANN202
    with np.errstate(invalid="ignore"):
        return np.isfinite(x) & (x >= lo) & (x <= hi)


class ReferenceStep:
    """The on-board step of ``runtime`` (after ``reset``), recomputed in numpy."""

    def __init__(self, runtime: OnboardRuntime) -> None:
        """Settings from the components themselves and the environments' names, not from the
        runtime's derived arrays (its gains, thresholds and configuration record), so that a
        mistake in deriving those shows up as a disagreement."""
        self.rt = runtime
        envs = runtime.envs_
        B = len(envs)
        sen, mit, chk = runtime.sensors, runtime.mitigator, runtime.checker
        gains, inv_s = [], []
        for e in envs:
            f = sen.radar_noise_factor[e]
            g, v = sen.gap_noise_m * f, sen.speed_noise_mps * f
            both = [steady_state(sen.dt_s, max(1, round(1 / (hz * sen.dt_s))), g, v,
                                 sen.jerk_psd) for hz in (sen.radar_hz, sen.radar_max_hz)]
            gains.append([k for k, _ in both])
            inv_s.append([1.0 / sd for _, sd in both])
        self.G = np.array(gains)  # [row, normal|fast, state, (gap, speed)]
        self.inv_s = np.array(inv_s)  # [row, normal|fast, (gap, speed)]
        comp = runtime.comparator
        self.thr = np.array([comp.thresholds_[e] for e in envs])
        # thresholds that adapt: the reference noise ratio per row, the largest factor, and
        # the allowance per m/s^2 of change of the filtered a_P over 0.1 s (K_A x lag / 0.1 s)
        a = comp.adaptive_
        self.noise_max = 1.0 if a is None else a.max_scale
        self.noise_ref = np.array([1.0 if a is None else a.reference[e] for e in envs])
        self.jerk_ref = np.array([0.0 if a is None else a.jerk_reference[e] for e in envs])
        self.jerk_gain = 0.0 if a is None else K_A * a.jerk_lag_s / (10 * sen.dt_s)
        self.allow_max = 0.0 if a is None else a.allowance_max_mps2
        self.settle = np.zeros(B)
        self.nis = np.zeros(B)
        self.nis_n = np.zeros(B)
        self.nis_age = np.zeros(B)
        self.c = {
            "dt_s": sen.dt_s, "persistence": runtime.comparator.persistence_steps,
            "hold_s": mit.hold_s, "clean_messages": mit.clean_messages, "ramp_s": mit.ramp_s,
            "max_jerk_mps3": mit.max_jerk_mps3, "sensor_fault_s": mit.sensor_fault_s,
            "sensor_fault_decel_mps2": mit.sensor_fault_decel_mps2,
            "degrade": float(mit.degrade), "horizon_s": chk.horizon_s,
            "min_thw_s": chk.min_thw_s, "lag_s": sen.lag_s, "hold_s_guard": chk.guard_extra_s,
            "pred_trusted": float(runtime.predictor.features == "trusted"),
            "pred_v2v": float(runtime.predictor.target == "v2v_accel"),
            "est_v2v": float(runtime.estimator.target == "v2v_accel"),
            "msg_on": runtime.messages.enabled, "msg_margin": runtime.messages.accel_margin_mps2,
            "msg_tau": runtime.messages.tau_s, "msg_limit": runtime.messages.consistency_mps,
            "guard_on": runtime.checker.guard_enabled,
            "lag_on": runtime.lag_id.enabled, "lag_window": runtime.lag_id.window_s,
            "lag_min": runtime.lag_id.min_s, "lag_margin": runtime.lag_id.margin_s,
            "drive": sen.drive_accel_mps2, "power_per_kg": sen.power_per_kg,
            "drag_per_kg": sen.drag_per_kg, "rolling": sen.rolling_mps2,
            "allow_ve": chk.noise_sigmas * sen.ego_speed_noise_mps,
        }
        f = np.array([sen.radar_noise_factor[e] for e in envs])
        self.allow_vp = chk.noise_sigmas * sen.speed_noise_mps * f
        self.taus = np.arange(1, 17) * 0.05  # the lag bank, written out again
        self.lag_a = np.zeros((B, len(self.taus)))
        self.lag_j = np.zeros((B, len(self.taus)))
        self.lag_n = np.zeros(B)
        self.lag_run = np.zeros(B)
        self.sums = {k: np.zeros((B, len(self.taus))) for k in ("sxx", "sxy", "sx")}
        self.sums.update({k: np.zeros(B) for k in ("sy", "syy", "sn")})
        self.lag_started = np.zeros(B, bool)
        self.gain_last, self.share_last = np.ones(B), np.ones(B)
        self.x = np.zeros((B, 3))
        self.prev = np.zeros((B, 4))
        self.hist = np.zeros((HISTORY_STEPS, B))
        self.pos = 0
        self.started = np.zeros(B, bool)
        self.speed_seen = np.zeros(B, bool)
        self.speed_run = np.zeros(B)
        self.since_msg = np.zeros(B)
        self.msg_gap = np.zeros(B)
        self.doubt = np.zeros(B, bool)
        self.cand = np.zeros((B, 2))
        self.radar_age = np.zeros(B)
        self.fast = np.zeros(B)
        self.ve_ok = np.zeros(B)
        self.ae_ok = np.zeros(B)
        self.d_ok = np.zeros(B)
        self.run = np.zeros(B)
        self.msg_e = np.zeros(B)
        self.msg_vp = np.zeros(B)
        self.msg_epoch = np.zeros(B)
        self.msg_radar_prev = np.zeros(B, bool)
        self.epoch = np.zeros(B)
        self.mode = np.zeros(B)
        self.since = np.zeros(B)
        self.clean = np.zeros(B)
        self.ramp = np.zeros(B)
        self.prev_cmd = np.zeros(B)
        self.fault_s = np.zeros(B)
        self.own_s = np.zeros(B)
        self.gate_run = np.zeros(B)
        self.gated = np.zeros(B, bool)

    def _lag(self, v_e: np.ndarray, a_e: np.ndarray, d: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
        """The lag bank (see lag_id): first-order models of the force per kg the
        feed-forward asks for (last step's command plus the resistance), less the
        resistance, each fitted to the accelerometer with a gain (0.5-1.35) and an offset
        by weighted least squares; the parabola-refined best fit, guarded by the nominal lag
        early on. Also the share of a braking command the guard counts on (from the best
        fit's gain)."""
        c, dt = self.c, self.c["dt_s"]
        own_ok = self.own_s == 0.0
        first = ~self.lag_started
        res = c["drag_per_kg"] * v_e * v_e + c["rolling"]
        drive = np.minimum(c["drive"], c["power_per_kg"] / np.maximum(v_e, 1.0)) - res
        u = np.clip(self.prev_cmd, -d, drive) + res
        inside = (self.prev_cmd > -d + 0.2) & (self.prev_cmd < 0.9 * drive)
        self.lag_run = np.where(inside, self.lag_run + dt, 0.0)
        sample = own_ok & (v_e > 1.0) & (self.lag_run >= 0.5) & ~first
        lam = 1.0 - dt / c["lag_window"]
        f_new = self.lag_a + (1.0 - np.exp(-dt / self.taus)) * (u[:, None] - self.lag_a)
        a_new = f_new - res[:, None]
        sm = sample[:, None]
        for name, val in (("sxx", a_new * a_new), ("sxy", a_new * a_e[:, None]),
                          ("sx", a_new)):
            self.sums[name] = np.where(sm, lam * self.sums[name] + val, self.sums[name])
        for name, val in (("sy", a_e), ("syy", a_e * a_e), ("sn", np.ones_like(a_e))):
            self.sums[name] = np.where(sample, lam * self.sums[name] + val, self.sums[name])
        sxx, sxy, sx = self.sums["sxx"], self.sums["sxy"], self.sums["sx"]
        sy, syy, sn = (self.sums[k][:, None] for k in ("sy", "syy", "sn"))
        with np.errstate(divide="ignore", invalid="ignore"):
            det = sxx * sn - sx * sx
            g = np.where(det > 1e-12 * np.maximum(sxx * sn, 1e-300),
                         (sxy * sn - sx * sy) / det, 1.0)
            g = np.clip(g, LAG_GAIN_MIN, LAG_GAIN_MAX)
            o = np.where(sn > 0, (sy - g * sx) / sn, 0.0)
        rss = np.maximum(syy - 2 * g * sxy - 2 * o * sy + g * g * sxx + 2 * g * o * sx
                         + o * o * sn, 0.0)
        self.lag_j = np.where(sm & (sn > 0), rss, self.lag_j)
        standing = own_ok & (v_e <= 1.0)
        f_new = np.where(standing[:, None] & ~sm, (a_e + res)[:, None], f_new)
        start = first & own_ok
        self.lag_a = np.where(start[:, None], (a_e + res)[:, None],
                              np.where(first[:, None], self.lag_a, f_new))
        self.lag_started |= start
        self.lag_n += np.where(sample, dt, 0.0)
        k = np.argmin(self.lag_j, axis=1)
        rows = np.arange(len(k))
        inner = (k > 0) & (k < len(self.taus) - 1)
        km, kp = np.clip(k - 1, 0, None), np.clip(k + 1, None, len(self.taus) - 1)
        jm, j0, jp = self.lag_j[rows, km], self.lag_j[rows, k], self.lag_j[rows, kp]
        den = jm - 2 * j0 + jp
        with np.errstate(divide="ignore", invalid="ignore"):
            shift = np.where(inner & (den > 0), np.clip(0.5 * (jm - jp) / den, -0.5, 0.5), 0.0)
        est = self.taus[k] + 0.05 * shift
        used = np.where(self.lag_n < LAG_FIRST_S, c["lag_s"],
                        np.where(self.lag_n < c["lag_min"],
                                 np.maximum(c["lag_s"], est + c["lag_margin"]),
                                 est + c["lag_margin"]))
        with np.errstate(divide="ignore", invalid="ignore"):  # explained share of variance
            var = np.where(sn[:, 0] > 0.0, syy[:, 0] - sy[:, 0] * sy[:, 0] / sn[:, 0], 0.0)
            r2 = np.where(var > 0.0, 1.0 - self.lag_j[rows, k] / var, 0.0)
        known = (self.lag_n >= LAG_FIRST_S) & (sn[:, 0] > 0)
        fits = known & (r2 >= LAG_FIT_MIN_R2)
        gain = np.where(known, np.floor(g[rows, k] / LAG_GAIN_STEP) * LAG_GAIN_STEP, 1.0)
        m = LAG_GAIN_SPREAD  # brake_share: 1 within the spread, the gain beyond twice it
        share = np.where(gain >= 1.0 - m, 1.0, np.where(
            gain <= 1.0 - 2.0 * m, gain, 1.0 - 2.0 * m + 2.0 * (gain - (1.0 - 2.0 * m))))
        with np.errstate(divide="ignore", invalid="ignore"):  # phased in from 1 s to min_s
            w = np.where(self.lag_n >= c["lag_min"], 1.0,
                         (self.lag_n - LAG_FIRST_S) / (c["lag_min"] - LAG_FIRST_S))
        share = np.where(known, 1.0 - w * (1.0 - share), 1.0)
        # a fit that explains too little keeps the last gain and share
        gain = np.where(known & ~fits, self.gain_last, gain)
        share = np.where(known & ~fits, self.share_last, share)
        # what the compiled step keeps in its state, for the twin to compare
        self.lag_out = np.where(first, c["lag_s"], used)
        self.gain_out = np.where(first, 1.0, gain)
        self.share_out = np.where(first, 1.0, share)
        self.gain_last, self.share_last = self.gain_out, self.share_out
        return self.lag_out, self.share_out

    def applied(self, cmd: np.ndarray) -> None:
        """The command the vehicle applied this step (the compiled step's): what the next
        step's jerk limit and lag bank build on. The two steps agree to 1e-11, not to the
        bit, and the accelerometer measures the response to the applied one: the lag bank
        fed the oracle's own command would fit a response to a command never given."""
        self.prev_cmd = np.array(cmd, dtype=np.float64)

    def step(self, obs: np.ndarray) -> dict[str, np.ndarray]:
        c, x = self.c, self.x
        dt = c["dt_s"]
        v2v = obs[:, lay.O_V2V_A].copy()
        bad_v2v = ~_plausible(v2v, -ACCEL_ABS_MAX_MPS2, ACCEL_ABS_MAX_MPS2)
        v2v[bad_v2v] = 0.0
        d = obs[:, lay.O_D_MAX].copy()
        d_good = _plausible(d, 0.5, 15.0)
        self.d_ok = np.where(d_good, d, self.d_ok)
        d = np.where(d_good, d, np.where(self.d_ok > 0, self.d_ok, D_FALLBACK))
        gap, v_p = obs[:, lay.O_GAP].copy(), obs[:, lay.O_VP].copy()
        v_e, a_e = obs[:, lay.O_VE].copy(), obs[:, lay.O_AE].copy()
        sample = obs[:, lay.O_RADAR_NEW] > 0.5
        self.radar_age = np.where(sample, 0.0, self.radar_age + dt)
        radar_ok = (_plausible(gap, RADAR_MIN_RANGE_M, RADAR_RANGE_M)
                    & _plausible(v_p, SPEED_MIN_MPS, SPEED_MAX_MPS)
                    & (self.radar_age <= RADAR_STALE_S))
        # consistency of a new radar sample with the filter's estimate (rows started)
        with np.errstate(invalid="ignore"):
            outlier = ((np.abs(gap - x[:, 0]) > GATE_GAP_M + GATE_GAP_FRACTION * np.abs(x[:, 0]))
                       | (np.abs(v_p - x[:, 1]) > GATE_SPEED_MPS))
            agree = ((self.gate_run > 0)
                     & (np.abs(gap - self.cand[:, 0]) <= GATE_GAP_M + GATE_GAP_FRACTION
                        * np.abs(self.cand[:, 0]))
                     & (np.abs(v_p - self.cand[:, 1]) <= GATE_SPEED_MPS))
        judged = radar_ok & sample & self.started
        run = np.where(agree, self.gate_run + 1, 1)
        restart = judged & outlier & (run >= GATE_RUN)
        self.epoch = self.epoch + restart
        self.cand = np.where((judged & outlier)[:, None], np.stack([gap, v_p], axis=1), self.cand)
        self.gate_run = np.where(judged, np.where(outlier & ~restart, run, 0), self.gate_run)
        self.gated = np.where(judged, outlier & ~restart, self.gated)
        x[:] = np.where(restart[:, None], np.stack([gap, v_p, np.zeros_like(gap)], axis=1), x)
        radar_ok = radar_ok & ~(self.gated & self.started)
        gap = np.where(radar_ok, gap, x[:, 0])
        v_p = np.where(radar_ok, v_p, x[:, 1])
        accel_ok = _plausible(a_e, -ACCEL_ABS_MAX_MPS2, ACCEL_ABS_MAX_MPS2)
        self.ae_ok = np.where(accel_ok, a_e, self.ae_ok)
        a_e = self.ae_ok.copy()
        speed_ok = _plausible(v_e, SPEED_MIN_MPS, SPEED_MAX_MPS)
        cap = np.where(self.own_s >= c["sensor_fault_s"],
                       -np.minimum(c["sensor_fault_decel_mps2"], d) + FAULT_BRAKE_SHORTFALL_MPS2,
                       np.inf)
        carried = np.maximum(self.ve_ok + np.minimum(self.ae_ok, cap) * dt, 0.0)
        seen = self.speed_seen
        with np.errstate(invalid="ignore"):
            grow = SPEED_JUMP_GROWTH_MPS * self.own_s
            jump = ((v_e - carried > SPEED_JUMP_MPS + grow)
                    | (carried - v_e > SPEED_DROP_MPS + grow))
            breaks = (self.speed_run > 0) & (np.abs(v_e - carried) > SPEED_JUMP_MPS)
        # confirmed: a reading must follow the carried speed
        ok_seen = speed_ok & ~jump
        # unconfirmed: a run of SPEED_CONFIRM_RUN agreeing readings confirms; a break (or a
        # reading that is none) puts the speed in doubt until then
        plaus = speed_ok
        self.doubt = np.where(~seen & ((plaus & breaks) | ~plaus), True, self.doubt)
        self.speed_run = np.where(~seen & plaus, np.where(breaks, 0, self.speed_run) + 1,
                                  self.speed_run)
        confirm = ~seen & plaus & (self.speed_run >= SPEED_CONFIRM_RUN)
        self.speed_seen = seen | confirm
        self.doubt = self.doubt & ~confirm
        speed_ok = np.where(seen, ok_seen, plaus & ~self.doubt)
        use_raw = np.where(seen, ok_seen, plaus)
        v_e = np.where(use_raw, v_e, carried)
        self.own_s = np.where(speed_ok, 0.0, self.own_s + dt)
        self.ve_ok = v_e.copy()
        fault = ~(radar_ok & speed_ok & accel_ok)
        radar_new = sample & radar_ok
        self.fault_s = np.where(radar_ok, 0.0, self.fault_s + dt)
        no_comm = (obs[:, lay.O_NO_COMM] > 0.5) | bad_v2v
        # features: the radar Kalman filter and histories (dead-reckoning on fresh messages
        # of harder braking while the radar is blind)
        was = self.started.copy()
        new_msg = obs[:, lay.O_MSG_NEW] > 0.5
        self.msg_gap = np.where(new_msg, self.since_msg + dt, self.msg_gap)
        self.since_msg = np.where(new_msg, 0.0, self.since_msg + dt)
        a_new = np.maximum(v2v, -d)
        dr = was & ~radar_ok & ~no_comm & (a_new < x[:, 2])
        w = np.where(new_msg, np.minimum(self.msg_gap, ONSET_MAX_S), 0.0)
        da = np.where(dr, x[:, 2] - a_new, 0.0)
        x[:, 1] = np.where(dr, np.maximum(x[:, 1] - da * w, 0.0), x[:, 1])
        x[:, 0] = np.where(dr, x[:, 0] - 0.5 * da * w * w, x[:, 0])
        x[:, 2] = np.where(dr, a_new, x[:, 2])
        init = ~was & radar_ok
        self.epoch = self.epoch + init
        x[:] = np.where(init[:, None], np.stack([gap, v_p, np.zeros_like(gap)], axis=1), x)
        self.prev[:] = np.where(init[:, None], np.stack([v2v, v_p, v_e, gap], axis=1),
                                self.prev)
        self.started = was | init
        pr = x.copy()
        pr[:, 0] += (x[:, 1] - v_e) * dt + 0.5 * x[:, 2] * dt * dt
        pr[:, 1] += x[:, 2] * dt
        stop = ~radar_ok & (pr[:, 1] < 0.0)
        pr[:, 1] = np.where(stop, 0.0, pr[:, 1])
        pr[:, 2] = np.where(stop, np.maximum(pr[:, 2], 0.0), pr[:, 2])
        x[:] = np.where(was[:, None], pr, x)
        gain = np.where((self.fast > 0.5)[:, None, None], self.G[:, 1], self.G[:, 0])
        ig, iv = gap - x[:, 0], v_p - x[:, 1]
        upd = gain[:, :, 0] * ig[:, None] + gain[:, :, 1] * iv[:, None]
        x[:] = np.where(radar_new[:, None], x + upd, x)
        # the noise ratio: a running mean (time-weighted, each sample for at most the radar's
        # nominal period; a plain mean over the first samples) of the innovations squared
        # over their expected variances at the sample's rate, once the filter has tracked the
        # radar for NOISE_SETTLE_S without a refused reading since it started or restarted on
        # a new target
        inv = np.where((self.fast > 0.5)[:, None], self.inv_s[:, 1], self.inv_s[:, 0])
        self.settle = np.where(restart | init, 0.0, self.settle)
        self.settle = np.where(radar_ok & self.started, self.settle + dt, 0.0)
        self.nis_age = self.nis_age + dt
        use = radar_new & (self.settle >= NOISE_SETTLE_S)
        nis = np.minimum(0.5 * (ig * ig * inv[:, 0] + iv * iv * inv[:, 1]), NOISE_NIS_CLIP)
        self.nis_n = self.nis_n + use
        w = np.maximum(np.minimum(self.nis_age, NOISE_SAMPLE_MAX_S) / NOISE_TAU_S,
                       1.0 / np.maximum(self.nis_n, 1.0))
        self.nis = np.where(use, self.nis + w * (nis - self.nis), self.nis)
        self.nis_age = np.where(radar_new, 0.0, self.nis_age)
        self.pos = (self.pos + 1) % HISTORY_STEPS
        self.hist[self.pos] = x[:, 2]
        xt = np.stack([x[:, 0], x[:, 1], x[:, 2], self.hist[(self.pos - 10) % HISTORY_STEPS],
                       self.hist[(self.pos - 20) % HISTORY_STEPS], v_e, a_e, x[:, 1] - v_e],
                      axis=1)
        xp = self.prev.copy()
        self.prev[:] = np.stack([v2v, v_p, v_e, gap], axis=1)
        # Predictor and Comparator
        a_c = law(v2v, v_p, v_e, gap, d, T_GAP_CACC_S, 0.0)
        pred = self.rt.predictor.predict(xt if c["pred_trusted"] else xp)
        if c["pred_v2v"]:
            pred = law(pred, v_p, v_e, gap, d, T_GAP_CACC_S, 0.0)
        scale = np.clip(np.sqrt(self.nis) / self.noise_ref, 1.0, self.noise_max)
        # the allowance: P's filtered jerk beyond the reference, capped, for a residual of the
        # jerk's sign, once the filter has settled
        change = np.where(self.settle >= NOISE_SETTLE_S, xt[:, 2] - xt[:, 3], 0.0)
        beyond = np.maximum(np.abs(change) - self.jerk_ref, 0.0)
        with np.errstate(invalid="ignore"):
            same = (a_c - pred) * change > 0.0
        allowance = np.where(same, np.minimum(self.jerk_gain * beyond, self.allow_max), 0.0)
        limit = self.thr * scale + allowance
        with np.errstate(invalid="ignore"):
            self.run = np.where(np.abs(a_c - pred) > limit, self.run + 1, 0)
        blind = ~np.isfinite(pred)
        # the Message Checker: the friction range and the leaky speed-consistency integral
        fresh = ~no_comm
        check = np.zeros(len(v2v), bool)
        self.msg_check = np.zeros(len(v2v))
        if c["msg_on"]:
            e = self.msg_e * (1.0 - dt / c["msg_tau"])
            new_target = self.epoch != self.msg_epoch
            use = ~new_target & fresh & radar_ok & self.msg_radar_prev
            self.msg_e = np.where(new_target, 0.0,
                                  np.where(use, e + dt * v2v - (x[:, 1] - self.msg_vp), e))
            self.msg_vp = x[:, 1].copy()
            self.msg_epoch = self.epoch.copy()
            self.msg_radar_prev = radar_ok.copy()
            rng = fresh & (np.abs(v2v) > d + c["msg_margin"])
            cons = fresh & ~rng & (np.abs(self.msg_e) > c["msg_limit"])
            bad_msg = bad_v2v & (obs[:, lay.O_NO_COMM] <= 0.5)  # held, but impossible
            self.msg_check = np.where(rng | bad_msg, 1.0, np.where(cons, 2.0, 0.0))
            check = rng | cons | bad_msg
            flag = ((self.run >= c["persistence"]) | blind | check) & (~no_comm | check)
        else:
            flag = ((self.run >= c["persistence"]) | blind) & ~no_comm
        alarm = flag | no_comm | fault | blind
        # Mitigator: mode
        entering = alarm & (self.mode == 0)
        self.since = np.where(alarm, 0.0, self.since + dt)
        self.clean = np.where(alarm, 0.0, self.clean + (obs[:, lay.O_MSG_NEW] > 0.5))
        leaving = ((self.mode == 1) & (self.since >= c["hold_s"])
                   & (self.clean >= c["clean_messages"]) & ~alarm)
        self.mode = np.where(alarm | entering, 1.0, np.where(leaving, 0.0, self.mode))
        mit = self.mode == 1.0
        cmd = a_c.copy()
        choice = np.zeros(len(cmd), int)
        if c["degrade"]:
            acc = law(np.zeros_like(v_p), v_p, v_e, gap, d, T_GAP_ACC_S, -K_A * d)
            cmd = np.where(mit, acc, cmd)
            choice = np.where(mit, 3, choice)
        else:
            step = dt / c["ramp_s"]
            self.ramp = np.where(mit, np.minimum(1.0, self.ramp + step),
                                 np.maximum(0.0, self.ramp - step))
            g, vp = x[:, 0], x[:, 1]
            # a fresh message's harder braking, down to -d, until the filter has settled
            early = ~no_comm & (v2v < x[:, 2]) & (self.settle < NOISE_SETTLE_S)
            a_p = np.where(early, np.minimum(x[:, 2], np.maximum(v2v, -d)), x[:, 2])
            c0 = law(a_p, vp, v_e, g, d, T_GAP_CACC_S, 0.0)
            est = self.rt.estimator.predict(xt)
            if c["est_v2v"]:
                est = law(est, vp, v_e, g, d, T_GAP_CACC_S, 0.0)
            c1 = np.where(np.isfinite(est), np.minimum(np.maximum(est, -d), A_MAX_MPS2), -d)
            s = self.ramp
            c2 = law(np.zeros_like(vp), vp, v_e, g, d,
                     T_GAP_CACC_S + (T_GAP_ACC_S - T_GAP_CACC_S) * s, -s * K_A * d)
            cands = np.stack([c0, c1, c2], axis=1)
            safe = np.stack([worst_thw(cands[:, i], g, v_e, vp, d, c["horizon_s"])
                             >= c["min_thw_s"] for i in range(3)], axis=1)
            first = np.argmax(safe, axis=1)
            chosen = np.where(safe.any(axis=1), cands[np.arange(len(cmd)), first], -d)
            col = np.where(safe.any(axis=1), first, 3)
            mit_cmd = np.where(col == 0, chosen,
                               np.minimum(chosen, self.prev_cmd + c["max_jerk_mps3"] * dt))
            cmd = np.where(mit, mit_cmd, cmd)
            choice = np.where(mit, col + 1, choice)
            lag, share = (self._lag(v_e, a_e, d) if c["lag_on"] and c["guard_on"]
                          else (np.full(len(cmd), c["lag_s"]), np.ones(len(cmd))))
            # P may have braked since the sample (a refused reading is the filter's: not aged)
            age = np.where(self.fault_s == 0.0, np.minimum(self.radar_age, 0.25), 0.0)
            vp_now = np.maximum(v_p - d * age, 0.0)
            gap_now = gap + 0.5 * (v_p + vp_now) * age - v_e * age
            if c["guard_on"]:
                v_g = v_e + c["allow_ve"]
                v3 = np.maximum(v_g, 0.0)  # the kernel's order of operations, to the bit
                short = 2.0 * c["drag_per_kg"] * lag * v3 * v3 * v3 / (3.0 * np.maximum(d, 0.1))
                cmd = guard(cmd, np.minimum(gap_now, x[:, 0]) - short, v_g,
                            np.maximum(np.minimum(vp_now, x[:, 1]) - self.allow_vp, 0.0), d,
                            c["hold_s_guard"], lag, a_e, share)
        cmd = np.where((self.fault_s >= c["sensor_fault_s"]) | (self.own_s >= c["sensor_fault_s"]),
                       np.minimum(cmd, -np.minimum(c["sensor_fault_decel_mps2"], d)), cmd)
        cmd = np.where(self.doubt, np.minimum(cmd, 0.0), cmd)
        cmd = np.where((self.fault_s >= BLIND_S) & (self.own_s >= BLIND_S), -d, cmd)
        cmd = np.where(np.isfinite(cmd), cmd, -d)
        self.fast = mit.astype(float)
        self.prev_cmd = cmd
        return {"cmd": cmd, "flag": flag, "no_comm": no_comm, "mode": self.mode.copy(),
                "choice": choice, "fault": fault, "msg_check": self.msg_check}
