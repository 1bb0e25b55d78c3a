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


@pytest.fixture(autouse=True)
def _one_worker_by_default(monkeypatch: pytest.MonkeyPatch) -> None:
    """Commands default to every core; tests drive in-process unless they ask for workers
    (starting a pool per command would cost each test seconds)."""
    monkeypatch.setenv("RACCON_WORKERS", "1")
