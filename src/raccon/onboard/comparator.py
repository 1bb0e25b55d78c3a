"""The Comparator (paper section IV-C): is the COMP output on the received message anomalous?

Its score is the residual ``|a_E^C - a_E^pred|`` (m/s^2; higher means more anomalous); a step
is anomalous when the residual exceeds the environment's threshold, and the Comparator flags
when that holds for ``persistence_steps`` consecutive control steps (a single noisy step is
not an attack). Thresholds are learned per environment (:meth:`Comparator.fit`): the smallest
value whose benign message-level false-positive rate on validation drives is at most
``target_fp_pct``, times ``margin``, and (with three environments or more) no lower than
``floor_fraction`` times the median over environments. A vehicle loads them from its bundle
(:meth:`Comparator.from_thresholds`).

:func:`comparator_step` is the compiled step the runtime calls for each row.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numba as nb
import numpy as np

from raccon.onboard._params import Params
from raccon.onboard.predictor import NotFittedError


@nb.njit(cache=True, error_model="numpy", inline="always")
def comparator_step(s, a_c: float, pred: float, persistence: float) -> bool:
    """Update row state ``s`` (``threshold``, ``run``) with this step's residual; the flag."""
    if abs(a_c - pred) > s.threshold:
        s.run += 1.0
    else:
        s.run = 0.0
    return s.run >= persistence


class Comparator(Params):
    """Per-environment thresholds on the residual, with a persistence rule."""

    def __init__(self, persistence_steps: int = 5, target_fp_pct: float = 0.5,
                 margin: float = 1.1, floor_fraction: float = 0.75) -> None:
        self.persistence_steps = persistence_steps
        self.target_fp_pct = target_fp_pct
        self.margin = margin
        self.floor_fraction = floor_fraction

    @classmethod
    def from_thresholds(cls, thresholds: Mapping[str, float], persistence_steps: int
                        ) -> Comparator:
        """A fitted Comparator with the given thresholds (m/s^2, by environment name)."""
        comp = cls(persistence_steps=persistence_steps)
        comp._set(thresholds)
        return comp

    def _set(self, thresholds: Mapping[str, float]) -> None:
        bad = {k: v for k, v in thresholds.items() if not (np.isfinite(v) and v > 0)}
        if bad:
            raise ValueError(f"thresholds must be positive and finite, got {bad}")
        if self.persistence_steps < 1:
            raise ValueError(f"persistence_steps: got {self.persistence_steps}; must be >= 1")
        self.thresholds_ = {str(k): float(v) for k, v in thresholds.items()}

    def fit(self, residuals: Mapping[str, np.ndarray], held_seq: Mapping[str, np.ndarray],
            masks: Mapping[str, np.ndarray] | None = None) -> Comparator:
        """Calibrate a threshold per environment on benign residuals (m/s^2) with the held
        V2V sequence number of each step (message-level false positives) and an optional
        mask of the rows to use (the validation split)."""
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
        self._set(raw)
        return self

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
