from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from raccon.onboard.bundle import load_bundle, save_bundle
from raccon.onboard.features import PAPER_FEATURES, TRUSTED_FEATURES
from raccon.onboard.mlp import MLP
from raccon.world.environments import ENVIRONMENTS


def random_mlp(n_in: int, seed: int, hidden: int = 16) -> MLP:
    rng = np.random.default_rng(seed)
    return MLP((rng.normal(0, 0.3, (n_in, hidden)), rng.normal(0, 0.3, (hidden, 1))),
               (rng.normal(0, 0.1, hidden), np.zeros(1)), np.zeros(n_in), np.full(n_in, 10.0),
               0.0, 1.0)


def write_bundle(path: Path, thr: float = 0.8, target: str = "v2v_accel") -> Path:
    trusted = random_mlp(len(TRUSTED_FEATURES), 1)
    meta = {
        "model_version": "test-1",
        "default_predictor": "trusted",
        "thresholds": {"method": "test", "persistence_steps": 3,
                       "per_env": {p: {e: thr for e in ENVIRONMENTS} for p in ("paper",
                                                                            "trusted")}},
        "models": {"trusted": {"target": target}, "response_estimator": {"target": target}},
        "kalman": {"jerk_psd": 0.5},
    }
    return save_bundle(path, meta, {"paper": random_mlp(len(PAPER_FEATURES), 2),
                                    "trusted": trusted, "response_estimator": trusted})


@pytest.fixture(scope="session")
def bundle_dir(tmp_path_factory) -> Path:
    return write_bundle(tmp_path_factory.mktemp("bundle") / "m")


@pytest.fixture(scope="session")
def bundle(bundle_dir):
    return load_bundle(bundle_dir)
