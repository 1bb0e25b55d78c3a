"""raccon.training: off-board training of the Predictors and Comparator threshold calibration.

Needs the ``train`` extra (torch); the vehicles run the exported bundles on numpy alone.
"""

from raccon.training.thresholds import (
    calibrate_threshold,
    message_fp_pct,
    message_scores,
    persistent_residual,
    step_flags,
)
from raccon.training.train import (
    JERK_PSD,
    EnvFeatures,
    MlpRegressor,
    dataset_features,
    predicted_comp,
    train_bundle,
)

__all__ = [
    "JERK_PSD",
    "EnvFeatures",
    "MlpRegressor",
    "calibrate_threshold",
    "dataset_features",
    "message_fp_pct",
    "message_scores",
    "persistent_residual",
    "predicted_comp",
    "step_flags",
    "train_bundle",
]
