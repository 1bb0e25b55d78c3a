"""One tiny data set and one quickly trained bundle, shared by the experiment tests."""

from __future__ import annotations

from pathlib import Path

import pytest

from raccon.data.dataset import build_dataset
from raccon.training.train import train_bundle
from raccon.world.environments import parse_env_list

TINY_ENVS = "highway-day-clear,city-day-clear,suburban-day-clear"


@pytest.fixture(scope="session")
def tiny_inputs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """(data set, bundle): 3 environments x 3 minutes, 4 epochs. Never modified by tests."""
    root = tmp_path_factory.mktemp("tiny")
    build_dataset(root / "ds", parse_env_list(TINY_ENVS), minutes=3.0)
    return root / "ds", train_bundle(root / "ds", root / "m", epochs=4, batch_size=256)
