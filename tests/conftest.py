from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
REAL_DIR = REPO.parent / "shared" / "data" / "real"


@pytest.fixture(scope="session")
def real_dir() -> Path:
    if not (REAL_DIR / "carma").is_dir():
        pytest.skip("real data sets not present (../shared/data/real)")
    return REAL_DIR
