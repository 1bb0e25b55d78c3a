"""Tables II and IV (raccon.experiments.models) on a tiny three-environment data set."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from raccon.data.dataset import build_dataset
from raccon.experiments.base import ExperimentContext, ExperimentResult
from raccon.experiments.models import (
    MODELS,
    _table2_envs,
    _window_ends,
    run_architectures,
    run_global_vs_env,
)
from raccon.training.train import dataset_features
from raccon.world.environments import ENVIRONMENTS, parse_env_list

ENVS = "highway-day-windy,city-night-snowy,suburban-day-clear"
PAPER_JSON = Path(__file__).resolve().parents[2] / "src" / "raccon" / "reference" \
    / "paper-tables.json"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("models-data")
    build_dataset(out, parse_env_list(ENVS), minutes=3.0)
    return out


def _ctx(data_dir: Path, out: Path) -> ExperimentContext:
    return ExperimentContext(out_dir=out, data_dir=data_dir, model_dir=out / "no-model",
                             envs=parse_env_list(ENVS), quick=True, epochs=2,
                             paper_tables=PAPER_JSON)


def _paper() -> dict:
    return json.loads(PAPER_JSON.read_text(encoding="utf-8"))["tables"]


def _check_figures(res: ExperimentResult, out: Path) -> None:
    assert res.figures
    for fig in res.figures:
        assert fig.is_file() and fig.parent == out
        assert fig.read_bytes()[:8] == PNG_MAGIC


@pytest.fixture(scope="module")
def architectures(data_dir: Path, tmp_path_factory: pytest.TempPathFactory
                  ) -> tuple[ExperimentResult, Path]:
    out = tmp_path_factory.mktemp("architectures")
    return run_architectures(_ctx(data_dir, out)), out


def test_architectures_table_ii(architectures: tuple[ExperimentResult, Path]) -> None:
    res, tmp_path = architectures
    assert res.name == "architectures"
    (table,) = res.tables
    rows = table.rows
    assert len(rows) == 3  # only three environments in the data set
    assert sorted(r["env"] for r in rows) == sorted(ENVS.split(","))
    expected = {"test_environment", "env", "test_rows", *MODELS,
                *(f"paper_{m}" for m in MODELS)}
    cells = _paper()["II"]["cells"]
    for i, row in enumerate(rows, start=1):
        assert set(row) == expected
        assert row["test_environment"] == f"Env {i}"
        for m in MODELS:
            assert math.isfinite(row[m]) and row[m] > 0
            assert row[f"paper_{m}"] == cells[f"Env {i}"][m]
    assert "Env 1 =" in table.why
    assert res.extra["figure_envs"] == ["highway-day-windy", "city-night-snowy"]
    _check_figures(res, tmp_path)


def test_architectures_on_two_workers_give_the_same_table(
        architectures: tuple[ExperimentResult, Path], data_dir: Path, tmp_path: Path) -> None:
    """The five models fitted and their predictions made in two worker processes (one task
    each): Table II is the one process's, bit for bit."""
    from raccon.world.executor import Shards

    one, _ = architectures
    ctx = _ctx(data_dir, tmp_path)
    with Shards(2) as pool:
        two = run_architectures(dataclasses.replace(ctx, workers=pool))
        assert pool._pool is not None
    assert json.dumps(one.tables[0].rows, sort_keys=True) == \
        json.dumps(two.tables[0].rows, sort_keys=True)


def test_global_vs_env_table_iv(data_dir: Path, tmp_path: Path) -> None:
    res = run_global_vs_env(_ctx(data_dir, tmp_path))
    assert res.name == "global-vs-env"
    (table,) = res.tables
    assert [r["env"] for r in table.rows] == [e.name for e in parse_env_list(ENVS)]
    cells = _paper()["IV"]["cells"]
    expect = {"highway-day-windy": cells["Highway"]["Day"]["Windy"],
              "city-night-snowy": cells["City"]["Night"]["Snow"],
              "suburban-day-clear": cells["Suburban"]["Day"]["Clear"]}
    for row in table.rows:
        assert set(row) == {"env", "global_mae", "env_mae", "paper_global_mae",
                            "paper_env_mae"}
        assert math.isfinite(row["global_mae"]) and row["global_mae"] > 0
        assert math.isfinite(row["env_mae"]) and row["env_mae"] > 0
        assert row["paper_global_mae"] == expect[row["env"]]["Global"]
        assert row["paper_env_mae"] == expect[row["env"]]["Unique"]
    _check_figures(res, tmp_path)


def test_table2_env_choice_spans_terrains() -> None:
    chosen = _table2_envs(list(ENVIRONMENTS))
    assert len(chosen) == 6
    assert {ENVIRONMENTS[e].terrain for e in chosen} == {"highway", "suburban", "city"}
    few = _table2_envs(["city-day-clear", "highway-night-windy"])
    assert few == ["highway-night-windy", "city-day-clear"]


def test_windows_stay_within_contiguous_rows(data_dir: Path) -> None:
    f = next(iter(dataset_features(data_dir).values()))
    ok = _window_ends(f)
    assert not ok[:9].any() and ok[9:].all()  # one drive, contiguous after the warm-up
    assert np.allclose(np.diff(f.time_s), f.time_s[1] - f.time_s[0])
