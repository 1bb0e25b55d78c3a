"""Detector inputs, computed the same way on board and when training.

Two feature sets, for the two Predictors evaluated side by side:

* ``PAPER_FEATURES``: the paper-faithful Predictor takes the COMP inputs of the previous
  control step (held V2V acceleration, radar preceding speed, own speed, radar gap). After the
  onset of a sustained bias those inputs are biased too, so it flags only onsets (the design
  trap the issue describes); it is kept for comparison.
* ``TRUSTED_FEATURES``: the project's Predictor rests on evidence the attacker cannot forge in
  the same message: the radar history, summarised by a Kalman filter (gap, preceding speed and
  acceleration, and the acceleration estimate 0.1 s and 0.2 s ago, since a V2V value is the
  sender's acceleration at its send time), and the ego's own speed and acceleration.

Both predict the COMP output ``a_E^C(t)``; the Comparator flags ``|a_E^C - a_E^pred|``.
"""

from __future__ import annotations

import numpy as np

from raccon.onboard.filters import RadarKalman

PAPER_FEATURES = ("v2v_accel_prev_mps2", "speed_p_prev_mps", "speed_e_prev_mps", "gap_prev_m")
TRUSTED_FEATURES = (
    "gap_kf_m", "speed_p_kf_mps", "accel_p_kf_mps2", "accel_p_kf_lag10_mps2",
    "accel_p_kf_lag20_mps2", "speed_e_mps", "accel_e_mps2", "rel_speed_kf_mps",
)
HISTORY_STEPS = 21


class FeatureState:
    """Per-batch state of the feature pipeline (the Kalman filter and short histories)."""

    def __init__(self, kf: RadarKalman, batch_size: int) -> None:
        self.kf = kf
        self.batch_size = batch_size
        self.started_ = False
        self.hist_ = np.zeros((HISTORY_STEPS, batch_size))
        self.pos_ = 0
        self.prev_ = np.zeros((batch_size, len(PAPER_FEATURES)))
        self.paper_ = np.zeros((batch_size, len(PAPER_FEATURES)))
        self.trusted_ = np.zeros((batch_size, len(TRUSTED_FEATURES)))

    def step(self, gap_m: np.ndarray, speed_p_mps: np.ndarray, speed_e_mps: np.ndarray,
             accel_e_mps2: np.ndarray, v2v_accel_mps2: np.ndarray, radar_new: np.ndarray,
             fast: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Advance one control step; returns (paper features, trusted features)."""
        if not self.started_:
            self.kf.reset(gap_m, speed_p_mps)
            self.prev_[:] = np.stack([v2v_accel_mps2, speed_p_mps, speed_e_mps, gap_m], axis=1)
            self.started_ = True
        else:
            self.kf.predict(speed_e_mps)
        self.kf.update(gap_m, speed_p_mps, radar_new, fast)
        x = self.kf.x_
        self.pos_ = (self.pos_ + 1) % HISTORY_STEPS
        self.hist_[self.pos_] = x[:, 2]
        lag10 = self.hist_[(self.pos_ - 10) % HISTORY_STEPS]
        lag20 = self.hist_[(self.pos_ - 20) % HISTORY_STEPS]
        self.paper_[:] = self.prev_
        tr = self.trusted_
        tr[:, 0] = x[:, 0]
        tr[:, 1] = x[:, 1]
        tr[:, 2] = x[:, 2]
        tr[:, 3] = lag10
        tr[:, 4] = lag20
        tr[:, 5] = speed_e_mps
        tr[:, 6] = accel_e_mps2
        tr[:, 7] = x[:, 1] - speed_e_mps
        self.prev_[:, 0] = v2v_accel_mps2
        self.prev_[:, 1] = speed_p_mps
        self.prev_[:, 2] = speed_e_mps
        self.prev_[:, 3] = gap_m
        return self.paper_, self.trusted_
