from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from raccon.onboard.bundle import load_bundle, save_bundle
from raccon.onboard.features import PAPER_FEATURES, TRUSTED_FEATURES
from raccon.onboard.mlp import MLP
from raccon.world.config import WorldConfig
from raccon.world.environments import ENVIRONMENTS


def random_mlp(n_in: int, seed: int, hidden: int = 16) -> MLP:
    rng = np.random.default_rng(seed)
    return MLP((rng.normal(0, 0.3, (n_in, hidden)), rng.normal(0, 0.3, (hidden, 1))),
               (rng.normal(0, 0.1, hidden), np.zeros(1)), np.zeros(n_in), np.full(n_in, 10.0),
               0.0, 1.0)


def bundle_meta(thr: float = 0.8, target: str = "v2v_accel") -> dict[str, Any]:
    """The least a bundle's metadata holds (save_bundle adds each model's features,
    activation and hidden sizes from its network)."""
    return {
        "model_version": "test-1",
        "created_utc": "2024-05-01T12:00:00Z",
        "default_predictor": "trusted",
        "thresholds": {"method": "test", "persistence_steps": 3,
                       "per_env": {p: {e: thr for e in ENVIRONMENTS} for p in ("paper",
                                                                            "trusted")}},
        "models": {"paper": {"target": "comp_accel"}, "trusted": {"target": target},
                   "response_estimator": {"target": target, "same_as": "trusted"}},
        "world": WorldConfig().model_dump(),
        "kalman": {"jerk_psd": 0.5, "radar_noise_factor": {
            name: e.radar_noise_factor for name, e in ENVIRONMENTS.items()}},
    }


def bundle_models() -> dict[str, MLP]:
    trusted = random_mlp(len(TRUSTED_FEATURES), 1)
    return {"paper": random_mlp(len(PAPER_FEATURES), 2), "trusted": trusted,
            "response_estimator": trusted}


def write_bundle(path: Path, thr: float = 0.8, target: str = "v2v_accel") -> Path:
    return save_bundle(path, bundle_meta(thr, target), bundle_models())


@pytest.fixture(scope="session")
def bundle_dir(tmp_path_factory) -> Path:
    return write_bundle(tmp_path_factory.mktemp("bundle") / "m")


@pytest.fixture(scope="session")
def bundle(bundle_dir):
    return load_bundle(bundle_dir)
