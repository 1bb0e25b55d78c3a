"""Online identification of the ego's own actuator lag (RACCON v2, beyond the paper).

The stopping guard's model of its own braking builds on the actuator lag (:mod:`raccon.onboard.
plausibility`). The bundle gives a nominal lag, the one its training world had; a vehicle's
real lag differs (another car, a worn brake, a heavier load) and a guard built on too short a
lag promises a margin it does not keep. The ego identifies its own lag from what it alone
knows: the command it gave last step and the acceleration its accelerometer measures now.

A bank of first-order models, one per candidate lag ``tau_k`` of :data:`LAG_GRID_S` (0.05 to
0.80 s), runs on what the feed-forward asks the actuator for: the commanded acceleration
(clipped to what the vehicle can do: ``-D_max`` to its drive limit) plus the resistance per
kilogram it adds (drag and rolling, the bundle's vehicle); the force lags, the resistance
does not, so each model's output is its lagged demand less the resistance now (a bank on
the command alone read the fading drag as a gain of about 0.995 at highway speeds). Each
output is fitted to the measured acceleration with a gain (0.5 to 1.35: a load or a
lighter car the feed-forward does not know) and an offset (a resistance it does not know),
by least squares over weighted sums that forget with a time of ``window_s``; the fitted
squared error ranks the models. The estimate is the grid minimum, refined
by a parabola through its neighbours. It is an output-error estimate: measurement noise
enters only the error, never a regressor, so it is unbiased (measured on benign drives at
lags 0.1 to 0.6 s: within 0.025 s after 5 s of driving). A sample counts only while the own
speed and acceleration are valid, the ego moves (above 1 m/s: at a standstill the road, not
the actuator, holds it) and the commands have been within the vehicle's limits for 0.5 s.

The guard then uses (``lag_used_s``):

* the nominal lag for the first second of valid samples;
* the larger of the nominal and the identified lag (plus ``margin_s``) until ``min_s``
  seconds of valid samples (the identification is not yet sure, and only a longer lag is
  believed early);
* the identified lag plus ``margin_s`` after that.

The best model's gain (``s.lag_gain``, from :data:`LAG_FIRST_S` of samples on) is the share
of a command the car delivers: ``m_ff / m`` for a car heavier than its feed-forward
believes, whose brakes then give that share of ``D_max``. :func:`brake_share` turns it into
the share the stopping guard counts on (its spread at the nominal mass is not believed),
phased in linearly until ``min_s`` seconds of samples (``s.lag_share``; with ``min_s`` at
or below :data:`LAG_FIRST_S` it is believed at once, in one step). A fit that explains less
than :data:`LAG_FIT_MIN_R2` of the accelerometer's variance (``s.lag_r2``) leaves the gain
and the share as they were: an accelerometer stuck at a value would otherwise drive the gain
to its floor and the guard to half the brakes.

V2V attacks cannot touch it: it reads only the ego's own command and accelerometer.
:func:`lag_identify` is the compiled step; :class:`LagIdentifier` holds the settings.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from raccon.onboard._params import Params

#: the candidate lags (s): the world's range (0, 0.75] and a step beyond
LAG_GRID_S = np.round(np.arange(1, 17) * 0.05, 10)
N_LAG = LAG_GRID_S.shape[0]
#: below this speed a sample tells nothing about the actuator (m/s)
LAG_MIN_SPEED_MPS = 1.0
#: commands this close to the braking limit, or beyond this share of the drive limit, are
#: not samples
LAG_LIMIT_MARGIN_MPS2 = 0.2
LAG_DRIVE_SHARE = 0.9
#: the commands must have stayed inside the limits this long before a sample counts (s)
LAG_SETTLE_S = 0.5
#: the response's gain may differ from 1 this much: a load or a lighter car that the
#: feed-forward does not know (m_ff / m: 0.83-1.25 at mass +-20 %; 0.5 is a car twice as
#: heavy, 1.35 one 26 % lighter), fitted with an offset (a resistance it does not know)
LAG_GAIN_MIN = 0.5
LAG_GAIN_MAX = 1.35
#: the fitted gain's spread below 1 on benign drives at the nominal mass (p1 0.986 over
#: drives at lags 0.1-0.6 s): :func:`brake_share` believes a gain only beyond it
LAG_GAIN_SPREAD = 0.015
#: a fit must explain at least this share of the accelerometer's variance to move the brake
#: share (benign drives at lags 0.1-0.6 s and mass +-20 %: 0.45 at the least, p1 0.71; an
#: accelerometer stuck at a value: 0)
LAG_FIT_MIN_R2 = 0.25
#: the fitted gain is rounded down to this step
LAG_GAIN_STEP = 1e-4
#: valid samples (s) before the identified lag is believed at all
LAG_FIRST_S = 1.0


def lag_alphas(dt_s: float) -> np.ndarray:
    """Per candidate lag, the first-order model's gain per control period."""
    return 1.0 - np.exp(-dt_s / LAG_GRID_S)


@nb.njit(cache=True, error_model="numpy", inline="always")
def _fit_gain(sxx: float, sxy: float, sx: float, sy: float, sn: float) -> float:
    """The least-squares gain of ``a ~ g * model + o`` over the weighted sums, held within
    [:data:`LAG_GAIN_MIN`, :data:`LAG_GAIN_MAX`] (1 where the sums do not determine it)."""
    det = sxx * sn - sx * sx
    g = (sxy * sn - sx * sy) / det  # computed either way (no branch: the bank vectorises)
    g = g if det > 1e-12 * max(sxx * sn, 1e-300) else 1.0
    return min(max(g, LAG_GAIN_MIN), LAG_GAIN_MAX)


@nb.njit(cache=True, error_model="numpy", inline="always")
def _fit_rss_bank(sxx: np.ndarray, sxy: np.ndarray, sx: np.ndarray, sy: float, syy: float,
                  sn: float, out: np.ndarray) -> None:
    """Per model of the bank, the least squared error of ``a ~ g * model + o`` over its
    weighted sums into ``out``, the gain ``g`` held within [:data:`LAG_GAIN_MIN`,
    :data:`LAG_GAIN_MAX`] (:func:`_fit_gain`). The loop has no branch (``sn`` is the bank's,
    checked once), so the compiler vectorises it."""
    if sn <= 0.0:
        out[:] = 0.0
        return
    for k in range(sxx.shape[0]):
        a, b, c = sxx[k], sxy[k], sx[k]
        g = _fit_gain(a, b, c, sy, sn)
        o = (sy - g * c) / sn
        rss = syy - 2.0 * g * b - 2.0 * o * sy + g * g * a + 2.0 * g * o * c + o * o * sn
        out[k] = max(rss, 0.0)


@nb.njit(cache=True, error_model="numpy", inline="always")
def brake_share(gain: float) -> float:
    """The share of a braking command the stopping guard counts on, from the identified gain:
    1 while the gain is within :data:`LAG_GAIN_SPREAD` of 1 (the fit's spread at the nominal
    mass), the gain itself once it is twice that below, and in between a line that joins
    the two (so the guard's gap moves continuously with the estimate)."""
    m = LAG_GAIN_SPREAD
    if gain >= 1.0 - m:
        return 1.0
    if gain <= 1.0 - 2.0 * m:
        return gain
    return 1.0 - 2.0 * m + 2.0 * (gain - (1.0 - 2.0 * m))


@nb.njit(cache=True, error_model="numpy", inline="always")
def lag_identify(s, alpha: np.ndarray, u_prev: float, a_meas: float, v_e: float,
                 own_ok: bool, d: float, drive_max: float, res: float, lam: float, dt: float,
                 nominal: float, min_s: float, margin: float) -> float:
    """Advance the row's model bank (``s.lag_a``: each model's lagged force per kg, and the
    weighted sums of the fits) by one step; return the lag the guard uses now (also left in
    ``s.lag_used_s``; the estimate itself in ``s.lag_est_s``, the best fit's gain in
    ``s.lag_gain``, the share of a braking command the guard counts on in ``s.lag_share``,
    each model's fitted error in ``s.lag_j``). ``res``: the resistance per kg
    the feed-forward adds to the command at this speed (drag and rolling)."""
    u = min(max(u_prev, -d), drive_max) + res
    # a command at a limit is not followed as the model says (the resistances are only
    # nominal), and the models need a while to forget one
    inside = -d + LAG_LIMIT_MARGIN_MPS2 < u_prev < LAG_DRIVE_SHARE * drive_max
    s.lag_run = s.lag_run + dt if inside else 0.0
    sample = own_ok and v_e > LAG_MIN_SPEED_MPS and s.lag_run >= LAG_SETTLE_S
    n = alpha.shape[0]
    # the record's arrays bound once (each field access would make a new view)
    am, jm = s.lag_a, s.lag_j
    sxx, sxy, sx = s.lag_sxx, s.lag_sxy, s.lag_sx
    if s.lag_started == 0.0:
        if own_ok:
            for k in range(n):
                am[k] = a_meas + res
            s.lag_started = 1.0
        s.lag_used_s = nominal
        s.lag_gain = 1.0
        s.lag_share = 1.0
        s.lag_r2 = 0.0
        return nominal
    if sample:
        s.lag_sy = lam * s.lag_sy + a_meas
        s.lag_syy = lam * s.lag_syy + a_meas * a_meas
        s.lag_sn = lam * s.lag_sn + 1.0
    sy, syy, sn = s.lag_sy, s.lag_syy, s.lag_sn
    # the models are independent of each other: each loop below runs over them all without
    # a branch inside, which the compiler vectorises (this bank was 40 % of the step)
    if sample:
        for k in range(n):
            fk = am[k] + alpha[k] * (u - am[k])
            ak = fk - res  # the force lags, the resistance does not
            sxx[k] = lam * sxx[k] + ak * ak
            sxy[k] = lam * sxy[k] + ak * a_meas
            sx[k] = lam * sx[k] + ak
            am[k] = fk
        _fit_rss_bank(sxx, sxy, sx, sy, syy, sn, jm)
    elif own_ok and v_e <= LAG_MIN_SPEED_MPS:
        for k in range(n):
            am[k] = a_meas + res  # standing: the models restart from what is measured
    else:
        for k in range(n):
            am[k] = am[k] + alpha[k] * (u - am[k])
    best = 0
    for k in range(1, n):
        if jm[k] < jm[best]:
            best = k
    if sample:
        s.lag_n_s += dt
    grid = LAG_GRID_S
    shift = 0.0
    if 0 < best < n - 1:
        den = jm[best - 1] - 2.0 * jm[best] + jm[best + 1]
        if den > 0.0:
            shift = min(0.5, max(-0.5, 0.5 * (jm[best - 1] - jm[best + 1]) / den))
    est = grid[best] + shift * (grid[1] - grid[0])
    s.lag_est_s = est
    # the share of the measured variance the best fit explains: an accelerometer that does
    # not follow the commands (stuck, or noise alone) explains nothing and moves no share
    var = syy - sy * sy / sn if sn > 0.0 else 0.0
    s.lag_r2 = 1.0 - jm[best] / var if var > 0.0 else 0.0
    if s.lag_n_s >= LAG_FIRST_S and sn > 0.0:
        # the best model's gain: the share of a command the vehicle delivers, rounded down
        # to LAG_GAIN_STEP (its fit cancels digits: the guard must not chase them); the
        # share the guard counts on is phased in between LAG_FIRST_S and min_s of samples,
        # so that its gap grows with the evidence instead of jumping
        if s.lag_r2 >= LAG_FIT_MIN_R2:
            g = np.floor(_fit_gain(sxx[best], sxy[best], sx[best], sy, sn) / LAG_GAIN_STEP) \
                * LAG_GAIN_STEP
            w = (1.0 if s.lag_n_s >= min_s
                 else (s.lag_n_s - LAG_FIRST_S) / (min_s - LAG_FIRST_S))
            s.lag_gain = g
            s.lag_share = 1.0 - w * (1.0 - brake_share(g))
    else:
        s.lag_gain = 1.0
        s.lag_share = 1.0
    if s.lag_n_s < LAG_FIRST_S:
        used = nominal
    elif s.lag_n_s < min_s:
        used = max(nominal, est + margin)
    else:
        used = est + margin
    s.lag_used_s = used
    return used


class LagIdentifier(Params):
    """Settings of the online lag identification (see the module).

    ``window_s``: the forgetting time of the model errors; ``min_s``: valid samples (s)
    before the identified lag alone is used, and the end of the brake share's phase-in;
    ``margin_s``: added to the estimate (its error
    on benign drives is within 0.025 s); ``enabled``: off gives the bundle's nominal lag (the
    earlier design).
    """

    def __init__(self, window_s: float = 30.0, min_s: float = 5.0, margin_s: float = 0.05,
                 enabled: bool = True) -> None:
        self.window_s = window_s
        self.min_s = min_s
        self.margin_s = margin_s
        self.enabled = enabled
