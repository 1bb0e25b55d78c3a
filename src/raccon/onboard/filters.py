"""A Kalman filter on the radar: gap, preceding speed and preceding acceleration.

Algorithm 2 of the paper estimates the preceding vehicle's acceleration from "the rate of
change in the velocity of P from the previous time step". With 0.05 m/s of radar speed noise
at 100 Hz a one-step difference has a standard deviation of about 7 m/s^2, so that literal
step cannot work; we estimate ``a_P`` with a Kalman filter instead (a documented deviation).

State ``x = [gap_m, speed_p_mps, accel_p_mps2]``; the gap evolves with the ego's own
(trusted) speed, ``gap' = v_P - v_E``; the acceleration is driven by white jerk. The radar
measures gap and preceding speed every ``radar_period`` steps. Because the sampling pattern is
periodic, the filter runs with its steady-state gains (one for F_normal, one for F_max),
computed once from the noise levels (:func:`filter_gains`); the filter itself is a handful
of multiply-adds a step inside the feature kernel (:mod:`raccon.onboard.features`).

The same steady state gives the variance each innovation (a radar sample less the filter's
prediction of it) has when the radar's noise and the preceding car's manoeuvres are as the
filter assumes. The ratio of the innovations the vehicle sees to that is its measure of how
noisy its world is (:func:`raccon.onboard.features.features_step`, ``noise_ratio``): a radar
noisier than its datasheet, or a preceding car that brakes and accelerates harder than the
white-jerk model, both raise it.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import solve_discrete_are

#: numbers per row of :func:`filter_gains`: two 3x2 gains, then two pairs of reciprocal
#: innovation variances
N_GAINS = 16


def _transition(dt: float) -> np.ndarray:
    return np.array([[1.0, dt, 0.5 * dt * dt], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])


def _process_noise(dt: float, jerk_psd: float) -> np.ndarray:
    """Discrete process noise of a white-jerk model for [g, v, a] (the gap moves with v)."""
    q = jerk_psd
    return q * np.array([
        [dt**5 / 20, dt**4 / 8, dt**3 / 6],
        [dt**4 / 8, dt**3 / 3, dt**2 / 2],
        [dt**3 / 6, dt**2 / 2, dt],
    ])


def steady_state_gain(dt: float, period_steps: int, gap_noise_m: float, speed_noise_mps: float,
                      jerk_psd: float) -> np.ndarray:
    """Kalman gain (3 x 2) of the periodic filter after convergence (see
    :func:`steady_state`)."""
    return steady_state(dt, period_steps, gap_noise_m, speed_noise_mps, jerk_psd)[0]


def steady_state(dt: float, period_steps: int, gap_noise_m: float, speed_noise_mps: float,
                 jerk_psd: float) -> tuple[np.ndarray, np.ndarray]:
    """Kalman gain (3 x 2) of the periodic filter after convergence, and the variances of
    its gap and speed innovations (m^2, m^2/s^2: the diagonal of ``H P H' + R``).

    Over one radar period the prior covariance ``P`` of the steady state solves the filter's
    discrete algebraic Riccati equation ``P = F P F' - F P H' (H P H' + R)^-1 H P F' + Q``
    (scipy's :func:`~scipy.linalg.solve_discrete_are` on the dual system ``F'``, ``H'``); it
    raises rather than return an unconverged gain when no stabilising solution exists.
    """
    F1 = _transition(dt)
    Q1 = _process_noise(dt, jerk_psd)
    F = np.eye(3)
    Q = np.zeros((3, 3))
    for _ in range(period_steps):
        F = F1 @ F
        Q = F1 @ Q @ F1.T + Q1
    H = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    R = np.diag([max(gap_noise_m, 1e-3) ** 2, max(speed_noise_mps, 1e-3) ** 2])
    P = solve_discrete_are(F.T, H.T, Q, R)
    S = H @ P @ H.T + R
    gain: np.ndarray = np.linalg.solve(S, H @ P).T
    return gain, np.diag(S).copy()


def filter_gains(dt_s: float, radar_hz: float, radar_max_hz: float, gap_noise_m: np.ndarray,
                 speed_noise_mps: np.ndarray, jerk_psd: float) -> np.ndarray:
    """Steady-state gains for rows with the given radar noise levels: (B, N_GAINS), the 3x2
    gain at the radar's normal rate then at F_max, each row-major, then the reciprocals of
    the gap and speed innovation variances at each rate (what the feature kernel reads)."""
    normal = max(1, round(1.0 / (radar_hz * dt_s)))
    fast = max(1, round(1.0 / (radar_max_hz * dt_s)))
    gap_noise_m = np.atleast_1d(np.asarray(gap_noise_m, float))
    speed_noise_mps = np.atleast_1d(np.asarray(speed_noise_mps, float))
    cache: dict[tuple[float, float], np.ndarray] = {}
    out = np.empty((gap_noise_m.size, N_GAINS))
    for i, (g, v) in enumerate(zip(gap_noise_m, speed_noise_mps, strict=True)):
        key = (float(g), float(v))
        if key not in cache:
            k_n, s_n = steady_state(dt_s, normal, g, v, jerk_psd)
            k_f, s_f = steady_state(dt_s, fast, g, v, jerk_psd)
            cache[key] = np.concatenate([k_n.ravel(), k_f.ravel(), 1.0 / s_n, 1.0 / s_f])
        out[i] = cache[key]
    return out
