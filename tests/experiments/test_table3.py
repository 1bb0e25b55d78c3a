"""FNN vs TDNN under four attacks (paper Table III), quick mode."""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from raccon.experiments.base import ExperimentContext, ExperimentResult
from raccon.experiments.models import _SeqRegressor
from raccon.experiments.table3 import (
    BANDS,
    STRATEGIES,
    TdnnPredictor,
    run_fnn_vs_tdnn,
    table3_attacks,
)
from raccon.world.environments import parse_env_list

ENVS = "highway-day-clear,city-day-clear,suburban-day-clear"


@pytest.fixture(scope="module")
def result(tmp_path_factory: pytest.TempPathFactory, tiny_inputs: tuple[Path, Path]
           ) -> ExperimentResult:
    tmp: Path = tmp_path_factory.mktemp("table3")
    data, model = tiny_inputs
    ctx = ExperimentContext(out_dir=tmp / "out", data_dir=data, model_dir=model,
                            envs=parse_env_list(ENVS)[:1], quick=True, epochs=2,
                            minutes=0.5)
    return run_fnn_vs_tdnn(ctx)


def _paper_cells() -> dict:
    path = Path(str(resources.files("raccon") / "reference" / "paper-tables.json"))
    return json.loads(path.read_text(encoding="utf-8"))["tables"]["III"]["cells"]


def test_attacks_match_paper_keys() -> None:
    names = [a.name for a in table3_attacks()]
    assert names == list(_paper_cells())
    cluster = [a for a in table3_attacks() if a.frequency == "cluster"]
    assert all(a.period_s == 30 and a.duration_s == 10 and a.start_s == 20 for a in cluster)
    assert all(a.mechanism.kind == "falsification" for a in table3_attacks())


def test_table_shape_and_sums(result: ExperimentResult) -> None:
    assert result.name == "fnn-vs-tdnn"
    (table,) = result.tables
    rows = table.rows
    attacks = [*_paper_cells(), "benign"]
    assert len(rows) == len(attacks) * len(STRATEGIES)
    assert {(r["attack"], r["strategy"]) for r in rows} == {
        (a, s) for a in attacks for s in STRATEGIES}
    for r in rows:
        assert r["envs"] == 1
        total = sum(r[k] for k in BANDS)
        assert abs(total - 100.0) <= 0.01
        assert r["sum_ok"]
    assert table.why and table.markdown and "Time Headway" in table.markdown


def test_paper_columns_match_json(result: ExperimentResult) -> None:
    cells = _paper_cells()
    for r in result.tables[0].rows:
        for k, pk in BANDS.items():
            want = cells[r["attack"]][STRATEGIES[r["strategy"]]][pk] \
                if r["attack"] in cells else None
            assert r[f"paper_{k}"] == want


def test_figure_and_thresholds(result: ExperimentResult) -> None:
    (fig,) = result.figures
    assert fig.is_file() and fig.stat().st_size > 1000
    for key in ("thresholds_fnn", "thresholds_tdnn"):
        thr = result.extra[key]
        assert set(thr) == set(ENVS.split(","))
        assert all(v > 0 for v in thr.values())


def test_tdnn_adapter_matches_model() -> None:
    rng = np.random.default_rng(0)
    W = rng.normal(size=(400, 10, 1))
    y = W[:, -1, 0] * 0.5 + 0.1
    m = _SeqRegressor("tdnn", hidden=8, epochs=1, seed=0).fit(W, y, W[:50], y[:50])
    ad = TdnnPredictor(m)
    np.testing.assert_allclose(ad.predict_windows(W[:, :, 0]), m.predict(W), atol=1e-4)
    # streaming: history of x[:, 0] (the previous V2V value), edge-padded before 10 steps
    series = rng.normal(size=(15, 2))
    for k in range(15):
        x = np.zeros((2, 4))
        x[:, 0] = series[k]
        out = ad.predict(x)
    win = series[5:15].T
    np.testing.assert_allclose(out, ad.predict_windows(win))
    ad.reset()
    x = np.zeros((2, 4))
    x[:, 0] = series[0]
    np.testing.assert_allclose(ad.predict(x), ad.predict_windows(np.repeat(series[0][:, None],
                                                                           10, axis=1)))


def test_two_workers_give_the_same_table(result: ExperimentResult, tmp_path: Path,
                                         tiny_inputs: tuple[Path, Path]) -> None:
    """The two fits and the three strategies' drives as tasks of two worker processes: the
    tables are the one process's, bit for bit."""
    from raccon.world.executor import Shards

    data, model = tiny_inputs
    with Shards(2) as pool:
        ctx = ExperimentContext(out_dir=tmp_path / "out", data_dir=data, model_dir=model,
                                envs=parse_env_list(ENVS)[:1], quick=True, epochs=2,
                                minutes=0.5, workers=pool)
        two = run_fnn_vs_tdnn(ctx)
        assert pool._pool is not None  # the pool did the work
    assert [t.name for t in two.tables] == [t.name for t in result.tables]
    for a, b in zip(result.tables, two.tables, strict=True):
        assert json.dumps(a.rows, sort_keys=True) == json.dumps(b.rows, sort_keys=True)
