from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
PAPER_TABLES = REPO.parent / "shared" / "reference" / "paper-tables.json"


@pytest.fixture(scope="session")
def paper_json() -> Path:
    if not PAPER_TABLES.is_file():
        pytest.skip("paper-tables.json not present (../shared/reference)")
    return PAPER_TABLES
