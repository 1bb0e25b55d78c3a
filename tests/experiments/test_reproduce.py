"""raccon reproduce: the report's structure, on tiny inputs."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from raccon.cli import main
from raccon.experiments.reproduce import EXPERIMENTS, markdown_to_html, parse_only
from raccon.world.environments import parse_env_list

ENVS = "highway-day-clear,city-day-clear,suburban-day-clear"


@pytest.fixture(scope="module")
def inputs(tiny_inputs: tuple[Path, Path]) -> tuple[Path, Path]:
    return tiny_inputs


def test_report_with_impact_and_skipped_validation(inputs, tmp_path: Path, capsys) -> None:
    data, model = inputs
    out = tmp_path / "r"
    rc = main(["reproduce", "--quick", "--only", "validation,impact", "--data", str(data),
               "--model", str(model), "--env", "highway-day-clear", "--out", str(out)])
    assert rc == 0
    md = (out / "index.md").read_text()
    assert "Quick mode" in md.split("##")[0]  # said on the first page
    assert "Skipped: no --real directory" in md
    assert "Attack impact analysis" in md and "Measured times" in md
    rows = json.loads((out / "tables" / "impact--impact.json").read_text())["rows"]
    assert len(rows) == 12
    for r in rows:  # a THW distribution adds up to 100 %
        total = r["mean_below_pct"] + r["mean_band_pct"] + r["mean_above_pct"]
        assert total == pytest.approx(100.0)
    assert (out / "tables" / "impact--impact.csv").read_text().count("\n") == 13
    assert (out / "impact" / "impact.png").is_file()
    html = (out / "index.html").read_text()
    assert "<table>" in html and "impact/impact.png" in html


def test_only_rejects_unknown_experiments() -> None:
    assert parse_only(None) == list(EXPERIMENTS)
    assert parse_only("impact, thresholds") == ["impact", "thresholds"]
    with pytest.raises(ValueError, match="unknown experiment"):
        parse_only("impact,nope")


def test_markdown_to_html_renders_tables_and_images() -> None:
    html = markdown_to_html("# T\n\n| a | b |\n|---|---|\n| 1 | 2 |\n\n![x](f.png)\n")
    assert "<h1>T</h1>" in html and "<td>1</td>" in html and "src='f.png'" in html


def test_resiliency_over_seeds_and_lags(inputs, tmp_path: Path) -> None:
    from raccon.evaluation.evaluate import paper_tables_path
    from raccon.experiments.base import ExperimentContext
    from raccon.experiments.closed_loop import run_resiliency

    data, model = inputs
    ctx = ExperimentContext(out_dir=tmp_path, data_dir=data, model_dir=model,
                            envs=parse_env_list("highway-day-clear"), quick=True, minutes=0.4,
                            paper_tables=paper_tables_path())
    res = run_resiliency(ctx, lags=(0.1, 0.4), seeds=2)
    names = [t.name for t in res.tables]
    assert names[:3] == ["table-V", "table-VI", "table-VII"]
    lags = next(t for t in res.tables if t.name == "lags").rows
    assert sorted({r["lag_s"] for r in lags}) == [0.1, 0.4]
    assert {r["strategy"] for r in lags} == {"raccon", "degrade_acc", "raccon[paper]"}
    table_v = next(t for t in res.tables if t.name == "table-V")
    assert "84.54" in (table_v.markdown or "")  # the paper's cell stands beside ours
    assert all(p.is_file() for p in res.figures)
