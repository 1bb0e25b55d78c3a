"""The Comparator (paper section IV-C): is the COMP output on the received message anomalous?

Its score is the residual ``|a_E^C - a_E^pred|`` (m/s^2; higher means more anomalous); a step
is anomalous when the residual exceeds the environment's threshold, and the Comparator flags
when that holds for ``persistence_steps`` consecutive control steps (a single noisy step is
not an attack). Thresholds are learned per environment (:meth:`Comparator.fit`): the smallest
value whose benign message-level false-positive rate on validation drives is at most
``target_fp_pct``, times ``margin``, and (with three environments or more) no lower than
``floor_fraction`` times the median over environments. A vehicle loads them from its bundle
(:meth:`Comparator.from_thresholds`).

**Thresholds that adapt to what the trusted sensors see** (v2; :class:`Adaptive`). A fixed
threshold is calibrated on the training worlds; in a noisier one, or behind a preceding car
that changes its acceleration faster than the training leaders did, the residual's benign
spread is wider and false alarms follow in every message. Two terms, both computed from the
radar alone (which the message's sender does not control), widen it where the prediction is
less certain:

* the **noise scale**: the threshold times the vehicle's own noise ratio (the root of the
  running mean of its normalised radar innovations, see
  :func:`raccon.onboard.features.features_step`) over the ratio its environment had in
  training, within 1 and ``max_scale``. A radar twice as noisy as its datasheet raises it; a
  quieter one leaves the threshold as calibrated;
* the **manoeuvre allowance**: plus ``K_A x jerk_lag_s x (|j_P| - j_ref)``, at most
  ``allowance_max_mps2``, where P's jerk ``|j_P|``, as the radar filter sees it (the change of
  its acceleration estimate over the last 0.1 s), exceeds ``j_ref``, a high percentile of it
  in the environment's training drives (the 99th by default); ``K_A`` is COMP's gain on P's
  acceleration. The filter's estimate of ``a_P`` lags a change of it (by 0.18 s at the
  nominal radar noise, 0.25 s at twice that: the steady-state filter's response to a
  constant jerk), so a Predictor built on it misjudges a genuine message by about that much,
  and *in the direction of the change* (P speeds up: the message reports more than the
  prediction), while P's acceleration changes faster than in the drives the threshold was
  calibrated on; ``jerk_lag_s`` is that lag (:data:`raccon.training.train.JERK_LAG_S`). So
  the allowance is given only to a residual of the change's sign: a message hiding P's
  braking onset reports more than the prediction while P's acceleration falls, and meets
  the bare threshold. It lasts as long as the change, and only once the filter has tracked
  the radar for :data:`~raccon.onboard.features.NOISE_SETTLE_S` (after a start, a new target
  or a radar outage its history holds another car's, or a dead-reckoned, acceleration).

A step is anomalous iff ``|residual| > threshold x scale + allowance``. The thresholds are
calibrated as fixed ones (on the pooled training worlds); the reference noise ratio is the
median over the training drives, so the noisier half of those drives already runs with a
scale a little above 1, and beyond the training worlds the threshold widens in full. The
Message Checker does not adapt. A sender that drives jerkily on purpose raises the noise
ratio (its manoeuvres are in the innovations too) up to ``max_scale`` and gets allowances of
its own change's sign, at most ``allowance_max_mps2``; the red team's stealthy attacker
reads the calibrated thresholds, not these widened ones (a known limit of the search).

:func:`comparator_step` is the compiled step the runtime calls for each row.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numba as nb
import numpy as np

from raccon.onboard._params import Params
from raccon.onboard.features import HISTORY_JERK_STEPS
from raccon.onboard.predictor import NotFittedError
from raccon.world.control import K_A

#: the manoeuvre allowance starts beyond this percentile of P's filtered jerk in training
JERK_REFERENCE_PCT = 99.0


@dataclass(frozen=True)
class Adaptive:
    """How thresholds adapt (see the module docstring): per environment the noise ratio the
    thresholds were calibrated at and the change of P's filtered acceleration over the jerk
    window (m/s^2) they covered, the largest factor on a threshold, and the filter lag (s)
    behind P's jerk."""

    reference: Mapping[str, float] = field(default_factory=dict)
    max_scale: float = 1.0
    jerk_lag_s: float = 0.0
    jerk_reference: Mapping[str, float] = field(default_factory=dict)
    allowance_max_mps2: float = 1.0
    jerk_reference_pct: float = 99.0

    def __post_init__(self) -> None:
        if not (np.isfinite(self.max_scale) and self.max_scale >= 1.0):
            raise ValueError(f"Adaptive.max_scale: got {self.max_scale!r}; expected >= 1")
        if not (np.isfinite(self.jerk_lag_s) and 0.0 <= self.jerk_lag_s <= 2.0):
            raise ValueError(f"Adaptive.jerk_lag_s: got {self.jerk_lag_s!r}; expected within "
                             "[0, 2] s")
        if not (np.isfinite(self.allowance_max_mps2) and 0.0 <= self.allowance_max_mps2 <= 5):
            raise ValueError(f"Adaptive.allowance_max_mps2: got {self.allowance_max_mps2!r}; "
                             "expected within [0, 5] m/s^2")
        if not (np.isfinite(self.jerk_reference_pct) and 0 <= self.jerk_reference_pct <= 100):
            raise ValueError(f"Adaptive.jerk_reference_pct: got {self.jerk_reference_pct!r}; "
                             "expected within [0, 100]")
        bad = {k: v for k, v in self.reference.items() if not (np.isfinite(v) and v > 0)}
        if bad:
            raise ValueError(f"Adaptive.reference: got {bad}; expected positive, finite noise "
                             "ratios")
        bad = {k: v for k, v in self.jerk_reference.items()
               if not (np.isfinite(v) and v >= 0)}
        if bad:
            raise ValueError(f"Adaptive.jerk_reference: got {bad}; expected finite changes "
                             "of acceleration, at least 0 m/s^2")

    def jerk_gain(self, dt_s: float) -> float:
        """The allowance (m/s^2) per m/s^2 of change of ``a_P`` over the jerk window."""
        return K_A * self.jerk_lag_s / (HISTORY_JERK_STEPS * dt_s)


@nb.njit(cache=True, error_model="numpy", inline="always")
def noise_scale_of(nis: float, reference: float, max_scale: float) -> float:
    """The factor on a threshold: ``sqrt(nis) / reference`` within 1 and ``max_scale``."""
    return min(max(np.sqrt(max(nis, 0.0)) / reference, 1.0), max_scale)


@nb.njit(cache=True, error_model="numpy", inline="always")
def allowance_of(residual: float, accel_change: float, jerk_ref: float, jerk_gain: float,
                 allowance_max: float) -> float:
    """The manoeuvre allowance (m/s^2) for a signed residual ``a_E^C - a_E^pred``: the change
    of P's filtered acceleration beyond ``jerk_ref``, times ``jerk_gain``, at most
    ``allowance_max``, and only for a residual of the change's sign (0 otherwise; a caller
    passes a change of 0 while the filter settles)."""
    if residual * accel_change <= 0.0:
        return 0.0
    return min(jerk_gain * max(abs(accel_change) - jerk_ref, 0.0), allowance_max)


@nb.njit(cache=True, error_model="numpy", inline="always")
def comparator_step(s, a_c: float, pred: float, persistence: float, max_scale: float,
                    jerk_gain: float, allowance_max: float, accel_change: float) -> bool:
    """Update row state ``s`` (``threshold``, ``run``, ``noise_nis``, ``noise_ref``,
    ``jerk_ref``) with this step's residual and the change of P's filtered acceleration
    over the jerk window (m/s^2; 0 while the filter settles); the flag."""
    r = a_c - pred
    limit = (s.threshold * noise_scale_of(s.noise_nis, s.noise_ref, max_scale)
             + allowance_of(r, accel_change, s.jerk_ref, jerk_gain, allowance_max))
    if abs(r) > limit:
        s.run += 1.0
    else:
        s.run = 0.0
    return s.run >= persistence


def adapted_residual(residual: np.ndarray, nis: np.ndarray, accel_change: np.ndarray,
                     reference: float, max_scale: float, jerk_gain: float,
                     jerk_reference: float, allowance_max: float) -> np.ndarray:
    """What a signed residual ``a_E^C - a_E^pred`` is compared with a threshold as:
    ``(|residual| - allowance) / scale`` (training's and the fleet's side of
    :func:`comparator_step` and :func:`allowance_of`; ``accel_change`` 0 where the filter
    had not settled)."""
    r = np.asarray(residual, float)
    change = np.asarray(accel_change, float)
    scale = np.clip(np.sqrt(np.maximum(np.asarray(nis, float), 0.0)) / reference, 1.0,
                    max_scale)
    allowance = np.where(r * change > 0.0,
                         np.minimum(jerk_gain * np.maximum(np.abs(change) - jerk_reference,
                                                           0.0), allowance_max), 0.0)
    return (np.abs(r) - allowance) / scale


class Comparator(Params):
    """Per-environment thresholds on the residual, with a persistence rule."""

    def __init__(self, persistence_steps: int = 5, target_fp_pct: float = 0.5,
                 margin: float = 1.1, floor_fraction: float = 0.75) -> None:
        self.persistence_steps = persistence_steps
        self.target_fp_pct = target_fp_pct
        self.margin = margin
        self.floor_fraction = floor_fraction

    @classmethod
    def from_thresholds(cls, thresholds: Mapping[str, float], persistence_steps: int,
                        adaptive: Adaptive | None = None) -> Comparator:
        """A fitted Comparator with the given thresholds (m/s^2, by environment name), fixed
        or adapting as ``adaptive`` says."""
        comp = cls(persistence_steps=persistence_steps)
        comp._set(thresholds, adaptive)
        return comp

    def _set(self, thresholds: Mapping[str, float], adaptive: Adaptive | None = None) -> None:
        bad = {k: v for k, v in thresholds.items() if not (np.isfinite(v) and v > 0)}
        if bad:
            raise ValueError(f"thresholds must be positive and finite, got {bad}")
        if self.persistence_steps < 1:
            raise ValueError(f"persistence_steps: got {self.persistence_steps}; must be >= 1")
        if adaptive is not None:
            for name, table in (("reference", adaptive.reference),
                                ("jerk_reference", adaptive.jerk_reference)):
                missing = sorted(set(thresholds) - set(table))
                if missing:
                    raise ValueError(f"Adaptive.{name}: nothing for environment(s) {missing}, "
                                     "which have thresholds")
        self.thresholds_ = {str(k): float(v) for k, v in thresholds.items()}
        self.adaptive_ = adaptive

    def fit(self, residuals: Mapping[str, np.ndarray], held_seq: Mapping[str, np.ndarray],
            masks: Mapping[str, np.ndarray] | None = None,
            adaptive: Adaptive | None = None,
            noise_nis: Mapping[str, np.ndarray] | None = None,
            accel_change: Mapping[str, np.ndarray] | None = None,
            jerk_reference_pct: float = JERK_REFERENCE_PCT) -> Comparator:
        """Calibrate a threshold per environment on benign residuals (m/s^2) with the held
        V2V sequence number of each step (message-level false positives) and an optional
        mask of the rows to use (training: the train and val rows).

        With ``adaptive`` the thresholds adapt beyond the worlds of these drives: its
        references are filled in here from ``noise_nis`` and ``accel_change`` (per
        environment and row, the running mean of the normalised innovations and the change of
        the filter's ``a_P`` over the jerk window, as
        :func:`raccon.onboard.features.replay_features` gives them): per environment the
        median noise ratio and the ``jerk_reference_pct`` percentile of the change (99th by
        default), over all its rows."""
        if adaptive is not None:
            if noise_nis is None or accel_change is None:
                raise ValueError("adaptive thresholds need noise_nis and accel_change")
            adaptive = Adaptive(
                {env: max(float(np.median(np.sqrt(np.maximum(noise_nis[env], 0.0)))), 1e-6)
                 for env in residuals},
                adaptive.max_scale, adaptive.jerk_lag_s,
                {env: float(np.percentile(np.abs(accel_change[env]), jerk_reference_pct))
                 for env in residuals}, adaptive.allowance_max_mps2, jerk_reference_pct)
        from raccon.training.thresholds import calibrate_threshold

        raw = {env: calibrate_threshold(np.asarray(r, float), np.asarray(held_seq[env]),
                                        self.target_fp_pct,
                                        persistence=self.persistence_steps,
                                        mask=None if masks is None else masks[env],
                                        margin=self.margin)
               for env, r in residuals.items()}
        if len(raw) >= 3:  # a median of fewer environments says little
            floor = self.floor_fraction * float(np.median(list(raw.values())))
            raw = {env: max(v, floor) for env, v in raw.items()}
        self._set(raw, adaptive)
        return self

    def compared_residual(self, env: str, residual: np.ndarray, nis: np.ndarray,
                          accel_change: np.ndarray, dt_s: float) -> np.ndarray:
        """A signed residual ``a_E^C - a_E^pred`` as the thresholds see it
        (:func:`adapted_residual`; ``|residual|`` when the thresholds are fixed)."""
        a = self.adaptive_
        if a is None:
            return np.abs(np.asarray(residual, float))
        return adapted_residual(residual, nis, accel_change, a.reference[env], a.max_scale,
                                a.jerk_gain(dt_s), a.jerk_reference[env],
                                a.allowance_max_mps2)

    def reference_for(self, envs: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
        """The reference noise ratios and changes of P's filtered acceleration of the rows of
        a batch (1 and 0 where thresholds are fixed)."""
        a = self.adaptive_
        return (np.array([1.0 if a is None else a.reference[e] for e in envs], float),
                np.array([0.0 if a is None else a.jerk_reference[e] for e in envs], float))

    def threshold_for(self, envs: Sequence[str]) -> np.ndarray:
        """The thresholds of the rows of a batch, by environment name."""
        if not hasattr(self, "thresholds_"):
            raise NotFittedError("Comparator is not fitted; call fit() or load a bundle")
        missing = sorted({e for e in envs if e not in self.thresholds_})
        if missing:
            raise ValueError(f"no Comparator threshold for environment(s) {missing}")
        return np.array([self.thresholds_[e] for e in envs], float)

    def score(self, comp_accel_mps2: np.ndarray, pred_accel_mps2: np.ndarray) -> np.ndarray:
        """The residual (higher means more anomalous), m/s^2."""
        return np.abs(np.asarray(comp_accel_mps2, float) - np.asarray(pred_accel_mps2, float))
