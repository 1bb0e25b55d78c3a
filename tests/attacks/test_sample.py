"""The seeded taxonomy sample (builtin:taxonomy-sample)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

from raccon.attacks.sample import (
    BIAS_KINDS,
    FREQUENCIES,
    MECHANISMS,
    OPERATIONS,
    taxonomy_sample,
)
from raccon.attacks.spec import builtin_campaign

TOOL = Path(__file__).resolve().parents[2] / "tools" / "make_taxonomy_sample.py"


def test_the_builtin_file_is_what_the_generator_writes() -> None:
    spec = importlib.util.spec_from_file_location("make_taxonomy_sample", TOOL)
    assert spec is not None and spec.loader is not None
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    assert tool.OUT.read_text() == tool.render()
    assert builtin_campaign("taxonomy-sample") == taxonomy_sample(per_cell=2, seed=0)


def test_it_covers_every_operation_frequency_mechanism_and_bias_kind() -> None:
    camp = taxonomy_sample()
    assert len(camp.attacks) >= 200
    assert {a.operation for a in camp.attacks} == set(OPERATIONS)
    assert {a.frequency for a in camp.attacks} == set(FREQUENCIES)
    assert {a.mechanism.kind for a in camp.attacks} == set(MECHANISMS)
    assert {a.bias.kind if a.bias else None for a in camp.attacks} == set(BIAS_KINDS)
    assert {a.field for a in camp.attacks} == {"acceleration", "speed"}
    assert all(10 <= a.start_s <= 60 for a in camp.attacks)  # a 3-minute drive sees them
    cells = {(a.operation, a.frequency, a.mechanism.kind, a.bias.kind if a.bias else None)
             for a in camp.attacks}
    assert len(cells) * 2 == len(camp.attacks)  # two draws in every valid combination


def test_the_same_seed_gives_the_same_campaign_and_another_seed_another() -> None:
    assert taxonomy_sample(seed=3) == taxonomy_sample(seed=3)
    a, b = taxonomy_sample(seed=3), taxonomy_sample(seed=4)
    assert [x.name for x in a.attacks] == [x.name for x in b.attacks]
    assert [x.start_s for x in a.attacks] != [x.start_s for x in b.attacks]
    with pytest.raises(ValueError, match="per_cell: got 0; expected 1 to 100"):
        taxonomy_sample(per_cell=0)
