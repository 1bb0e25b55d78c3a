"""Detector subversion (paper Table VIII), quick mode."""

from __future__ import annotations

from pathlib import Path

import pytest

from raccon.experiments.base import ExperimentContext
from raccon.experiments.subversion import FREQS, KINDS, detectability, run_subversion
from raccon.world.environments import parse_env_list

ENVS = "highway-day-clear,city-day-clear,suburban-day-clear"


@pytest.fixture(scope="module")
def ctx(tmp_path_factory: pytest.TempPathFactory, tiny_inputs: tuple[Path, Path]
        ) -> ExperimentContext:
    tmp: Path = tmp_path_factory.mktemp("subv")
    data, model = tiny_inputs
    return ExperimentContext(out_dir=tmp / "out", data_dir=data, model_dir=model,
                             envs=parse_env_list(ENVS), quick=True)


def test_detectability() -> None:
    assert detectability({0.0: False, 0.1: True, 0.2: False, 0.3: True, 0.4: True}) == (0.3, 0.2)
    assert detectability({0.0: True, 0.1: True}) == (0.0, None)
    assert detectability({0.0: False, 0.1: False}) == (None, 0.1)


def test_run_subversion(ctx: ExperimentContext) -> None:
    res = run_subversion(ctx)
    assert res.name == "subversion"
    rows = res.tables[0].rows
    assert [r["threshold"] for r in rows] == [0.25, 0.2, 0.18, 0.15, 0.13, 0.12]
    for r in rows:
        for f in FREQS:
            for k in KINDS:
                assert f"{f}_{k}_index" in r and f"paper_{f}_{k}_index" in r
    assert next(r for r in rows if r["threshold"] == 0.15)["paper_chosen"]
    assert sum(r["chosen"] for r in rows) <= 1
    # rows go down in threshold: benign FP never falls
    fp = [r["benign_fp_pct"] for r in rows]
    assert all(a <= b for a, b in zip(fp, fp[1:], strict=False))
    # a lower threshold never needs a larger constant bias (same residuals)
    for f in FREQS:
        idx = [r[f"{f}_constant_index"] for r in rows]
        assert all(b is None or (a is not None and b <= a) or a is None
                   for a, b in zip(idx, idx[1:], strict=False))
