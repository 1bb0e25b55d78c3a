"""raccon reproduce: the report's structure, on tiny inputs."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from raccon.cli import main
from raccon.data.dataset import build_dataset
from raccon.experiments.reproduce import EXPERIMENTS, markdown_to_html, parse_only
from raccon.training.train import train_bundle
from raccon.world.environments import parse_env_list

ENVS = "highway-day-clear,city-day-clear,suburban-day-clear"


@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("rep")
    build_dataset(root / "ds", parse_env_list(ENVS), minutes=3.0)
    return root / "ds", train_bundle(root / "ds", root / "m", epochs=3, batch_size=256)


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
