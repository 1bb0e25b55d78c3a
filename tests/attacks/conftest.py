"""Shared helpers for the attack tests: small valid attack dicts to start bad inputs from."""

from __future__ import annotations

import copy
from typing import Any

import pytest


def _valid_attacks() -> dict[str, dict[str, Any]]:
    return {
        "mutation": {
            "name": "mut", "operation": "mutation", "frequency": "continuous",
            "bias": {"kind": "constant", "b": 1.0}, "start_s": 10.0, "mechanism": "mitm",
        },
        "replay": {
            "name": "rep", "operation": "fabrication", "frequency": "cluster",
            "start_s": 5.0, "period_s": 10.0, "duration_s": 2.0,
            "mechanism": {"kind": "replay", "delay_s": 3.0},
        },
        "jamming": {
            "name": "jam", "operation": "delivery_prevention", "frequency": "discrete",
            "start_s": 5.0, "period_s": 1.0, "mechanism": "jamming",
        },
    }


@pytest.fixture
def attack() -> dict[str, dict[str, Any]]:
    """Fresh (deep-copied) valid attack mappings, keyed by a short label."""
    return copy.deepcopy(_valid_attacks())
