"""Threshold sweep and three-stage selection (paper section IX), quick mode."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest

from raccon.experiments.base import ExperimentContext
from raccon.experiments.thresholds import GRID, METHOD, run_thresholds
from raccon.onboard.bundle import load_bundle
from raccon.world.environments import parse_env_list

ENVS = "highway-day-clear,city-day-clear,suburban-day-clear"


def _digest(d: Path) -> dict[str, str]:
    return {str(p.relative_to(d)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(d.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def setup(tmp_path_factory: pytest.TempPathFactory, tiny_inputs: tuple[Path, Path]
          ) -> tuple[ExperimentContext, dict[str, str]]:
    tmp = tmp_path_factory.mktemp("thr")
    data, model = tiny_inputs
    ctx = ExperimentContext(out_dir=tmp / "out", data_dir=data, model_dir=model,
                            envs=parse_env_list(ENVS), quick=True)
    return ctx, _digest(model)


def test_run_thresholds(setup: tuple[ExperimentContext, dict[str, str]]) -> None:
    ctx, before = setup
    res = run_thresholds(ctx)
    assert res.name == "thresholds"
    # same residuals: recall and benign FP never rise with the threshold
    for metrics in res.extra["per_env"].values():
        rec = [metrics[str(t)]["recall"] for t in GRID]
        assert all(a >= b for a, b in zip(rec, rec[1:], strict=False))
    for fps in res.extra["benign_fp_pct"].values():
        fp = [fps[str(t)] for t in GRID]
        assert all(a >= b for a, b in zip(fp, fp[1:], strict=False))
    assert 15.0 < sum(res.extra["tampered_pct"].values()) / 3 < 30.0
    assert len(res.figures) == 2 and all(p.is_file() for p in res.figures)
    sweep = res.tables[0].rows
    assert [r["threshold"] for r in sweep] == list(GRID)
    # the new bundle
    new = load_bundle(res.extra["bundle"])
    orig = load_bundle(ctx.model_dir)
    assert new.meta.thresholds.method == METHOD
    assert new.version != orig.version and new.version.endswith("+paper-thr")
    pred = orig.default_predictor
    for env, thr in res.extra["thresholds"].items():
        assert new.thresholds(pred)[env] == pytest.approx(thr)
        assert 0.05 <= thr <= 0.5
    assert new.thresholds("paper") == orig.thresholds("paper")
    assert _digest(Path(ctx.model_dir)) == before
