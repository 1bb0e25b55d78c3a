"""raccon reproduce: the report's structure, on tiny inputs."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from raccon.cli import main
from raccon.experiments.reproduce import EXPERIMENTS, parse_only
from raccon.reports.markdown import figure_markdown, markdown_to_html, relative_link
from raccon.world.environments import parse_env_list

ENVS = "highway-day-clear,city-day-clear,suburban-day-clear"


@pytest.fixture(scope="module")
def inputs(tiny_inputs: tuple[Path, Path]) -> tuple[Path, Path]:
    return tiny_inputs


def test_report_with_impact_and_validation_on_the_packaged_data(inputs, tmp_path: Path,
                                                                 capsys) -> None:
    data, model = inputs
    out = tmp_path / "r"
    rc = main(["reproduce", "--quick", "--only", "validation,impact", "--data", str(data),
               "--model", str(model), "--env", "highway-day-clear", "--out", str(out)])
    assert rc == 0
    md = (out / "index.md").read_text()
    assert "Quick mode" in md.split("##")[0]  # said on the first page
    validation = md.split("## Data validation")[1].split("\n## ")[0]
    assert "Skipped" not in validation and "packaged subset" in validation
    assert "![" in validation  # its figures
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
    # the sub-report and the tables are links that resolve, not names in the text
    from raccon.reports.links import broken_links, check_report, references

    links = {r.target for r in references(out / "index.md") if r.kind == "link"}
    assert {"validation/validation.md", "tables/"} <= links
    assert "[validation/validation.md](validation/validation.md)" in validation
    assert 'href="validation/validation.md"' in html and 'href="tables/"' in html
    assert check_report(out) == []
    assert broken_links(out / "validation" / "validation.md", root=out) == []


def test_only_rejects_unknown_experiments() -> None:
    assert parse_only(None) == list(EXPERIMENTS)
    assert parse_only("impact, thresholds") == ["impact", "thresholds"]
    with pytest.raises(ValueError, match="unknown experiment"):
        parse_only("impact,nope")


@pytest.mark.parametrize(("only", "message"), [
    ("", "--only: got ''; an empty experiment name"),  # not "every experiment"
    (" ", "--only: got ' '; an empty experiment name"),
    ("impact,", "(item 2 of 2); an empty experiment name"),
    ("impact,,validation", "(item 2 of 3); an empty experiment name"),
])
def test_only_refuses_empty_names(only: str, message: str) -> None:
    with pytest.raises(ValueError) as exc:
        parse_only(only)
    assert message in str(exc.value) and "choose from validation" in str(exc.value)


def test_markdown_to_html_renders_tables_images_and_escapes() -> None:
    html = markdown_to_html("# T\n\n| a | b |\n|---|---|\n| 1 | 2 |\n\n![x](f.png)\n\n"
                            "*a caption* with <script>x</script> and `co|de`\n", "My <page>")
    assert "<h1>T</h1>" in html and "<td>1</td>" in html and "<th>a</th>" in html
    assert '<img src="f.png" alt="x"' in html
    assert "<em>a caption</em>" in html
    assert "<script>" not in html and "&lt;script&gt;" in html  # raw HTML is not passed on
    assert "<title>My &lt;page&gt;</title>" in html


def test_links_are_relative_to_the_file_that_holds_them(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    assert relative_link(Path("report/a/f.png"), Path("report")) == "a/f.png"
    assert relative_link(tmp_path / "report/a/f.png", Path("report")) == "a/f.png"
    assert relative_link(Path("report/a b/f#1.png"), Path("report")) == "a%20b/f%231.png"
    assert relative_link(Path("x/f.png"), Path("report/deep")) == "../../x/f.png"
    md = figure_markdown(Path("report/a/f.png"), Path("report"), "Figure [1]: a")
    assert md == "![Figure (1): a](a/f.png)\n\n*Figure [1]: a*"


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
    assert {r["strategy"] for r in lags} == {"raccon", "degrade_acc", "raccon[paper]",
                                             "raccon_paper"}
    table_v = next(t for t in res.tables if t.name == "table-V")
    assert "84.54" in (table_v.markdown or "")  # the paper's cell stands beside ours
    # the paper's RACCON column is the paper's design; RACCON v2 stands beside it, with no
    # paper values
    cols = {(r["strategy"], r["column"]) for r in table_v.rows}
    assert {("raccon_paper", "RACCON"), ("raccon", "RACCON v2")} <= cols
    assert all(r["paper"] is None for r in table_v.rows if r["column"] == "RACCON v2")
    assert "RACCON v2" in (table_v.markdown or "")
    assert all(p.is_file() for p in res.figures)
    nday = next(t for t in res.tables if t.name == "nday")
    mechanisms = {"mitm", "jamming", "flooding", "masquerade", "replay", "misdirection"}
    assert {r["mechanism"] for r in nday.rows} == mechanisms | {"none"}
    assert all(m in nday.title for m in mechanisms)
    raccon_jam = [r for r in nday.rows if r["strategy"] == "raccon" and r["mechanism"] == "jamming"]
    assert raccon_jam and raccon_jam[0]["runs"] == 2 and raccon_jam[0]["recall"] is not None
    # the full evaluation report is linked from index.md
    (label, target), = res.links
    assert "evaluation report" in label and target == tmp_path / "evaluate" / "report.md"
    assert target.is_file()


@pytest.mark.parametrize("style", ["relative", "absolute", "nested"])
def test_written_reports_resolve_from_their_own_folder(inputs, tmp_path: Path, monkeypatch,
                                                       style: str) -> None:
    """Every src/href of index.md, index.html and report.md exists, whatever --out was."""
    from raccon.reports.links import check_report, references

    data, model = inputs
    monkeypatch.chdir(tmp_path)
    out = {"relative": Path("rep"), "absolute": tmp_path / "rep",
           "nested": Path("a") / ".." / "a" / "b" / "rep"}[style]
    assert main(["reproduce", "--quick", "--only", "impact", "--data", str(data), "--model",
                 str(model), "--env", "highway-day-clear", "--out", str(out)]) == 0
    ev = out / "ev"
    assert main(["evaluate", "--model", str(model), "--attacks", "builtin:paper-nday",
                 "--env", "highway-day-clear", "--minutes", "0.3", "--out", str(ev)]) == 0
    monkeypatch.chdir("/")  # a reader opens the report from anywhere
    root = (tmp_path / out).resolve() if not out.is_absolute() else out
    assert check_report(root) == []
    assert check_report(root / "ev") == []
    images = [r for r in references(root / "index.html") if r.kind == "<img> src"]
    assert images and all(not r.target.startswith(("/", "rep", "a/")) for r in images)
    assert any(r.kind == "image" for r in references(root / "ev" / "report.md"))


def test_platoon_strings_of_five_under_attack(inputs, tmp_path: Path) -> None:
    from raccon.experiments.base import ExperimentContext
    from raccon.experiments.platoon import CONFIGS, run_platoon

    data, model = inputs
    ctx = ExperimentContext(out_dir=tmp_path, data_dir=data, model_dir=model,
                            envs=parse_env_list("highway-day-clear"), quick=True, minutes=0.5)
    res = run_platoon(ctx, lags=(0.3,))
    rows = res.tables[0].rows
    assert [r["strategy"] for r in rows] == [c[0] for c in CONFIGS]
    by = {r["strategy"]: r for r in rows}
    for r in rows:
        assert r["runs"] == 7  # six paper-collision attacks and a benign run
        assert r["string_gain_median"] is not None and r["string_gain_median"] > 0
    # a detector runs behind the ego only where RACCON drives every follower
    assert by["raccon, every follower"]["followers_behind_mitigation_pct_benign"] is not None
    assert by["raccon, ego only"]["followers_behind_mitigation_pct_benign"] is None
    assert by["raccon, every follower"]["collisions"] == 0
    assert by["raccon, every follower"]["worst_follower_below_0.55_pct_max"] <= (
        by["naive_cacc"]["worst_follower_below_0.55_pct_max"])
    assert res.figures[0].is_file()


def test_tradeoff_scales_the_thresholds_and_recall_follows(inputs, tmp_path: Path) -> None:
    from raccon.experiments.base import ExperimentContext
    from raccon.experiments.tradeoff import ScaledRaccon, efficiency, run_tradeoff
    from raccon.onboard.bundle import load_bundle

    data, model = inputs
    bundle = load_bundle(model)
    strat = ScaledRaccon(bundle, 0.5)()
    assert strat.name == "raccon@x0.5"
    from raccon.world.strategies import StrategyContext

    strat.start(StrategyContext(batch_size=1, n_steps=1, dt_s=0.01,
                                envs=("highway-day-clear",)))
    assert strat.runtime.threshold_[0] == pytest.approx(
        0.5 * bundle.thresholds(bundle.default_predictor)["highway-day-clear"])
    # they adapt as the bundle's do (a trained bundle's trusted thresholds widen beyond
    # the training worlds)
    assert strat.runtime.comparator.adaptive_ == bundle.adaptive(bundle.default_predictor)
    assert strat.runtime.comparator.adaptive_ is not None
    ctx = ExperimentContext(out_dir=tmp_path, data_dir=data, model_dir=model,
                            envs=parse_env_list("highway-day-clear"), quick=True, minutes=1.5)
    res = run_tradeoff(ctx, scales=(0.5, 4.0))
    low, high = res.tables[0].rows
    assert (low["threshold_scale"], high["threshold_scale"]) == (0.5, 4.0)
    # a lower threshold flags at least as much: more false positives, no less recall, and
    # at a quarter of the calibrated threshold, noise alone raises alarms
    assert low["benign_fp_pct"] >= high["benign_fp_pct"]
    assert low["impactful_recall"] >= high["impactful_recall"]
    quarter = run_tradeoff(ctx, scales=(0.25,)).tables[0].rows[0]
    assert quarter["benign_fp_pct"] > high["benign_fp_pct"]
    assert low["attacked_runs"] == high["attacked_runs"] > 0
    assert res.figures[0].is_file()
    # the efficiency counts, on hand-made runs
    def run(strategy: str, attack: str, above: float) -> dict[str, object]:
        return {"strategy": strategy, "attack": attack, "thw": {"above_pct": above},
                "suite": "s", "env": "e", "seed": 1, "lead": "generator", "world": "nominal"}

    runs = [run("naive_cacc", "benign", 10.0), run("naive_cacc", "a", 11.0),
            run("x", "benign", 20.0), run("x", "a", 23.0)]
    assert efficiency(runs, "x") == {"attacked_runs": 1, "within_2pts_of_benign_cacc_pct": 0.0,
                                     "worse_than_naive_by_2pts": 1,
                                     "worse_than_own_benign_by_2pts": 1}


def test_experiments_sharing_one_pool_give_what_one_process_gives(inputs, tmp_path: Path
                                                                  ) -> None:
    """reproduce's pool of two spawned workers, shared by the experiments: the platoon's
    strings, the threshold study's open-loop records, the tradeoff's evaluation and the
    impact campaign come out the same, bit for bit, as in this process."""
    import numpy as np

    from raccon.experiments.base import ExperimentContext
    from raccon.experiments.closed_loop import run_impact
    from raccon.experiments.platoon import run_platoon
    from raccon.experiments.thresholds import attack, record
    from raccon.experiments.tradeoff import run_tradeoff
    from raccon.onboard.bundle import load_bundle
    from raccon.world.environments import ENVIRONMENTS
    from raccon.world.executor import Shards
    from raccon.world.simulation import Scenario

    data, model = inputs
    bundle = load_bundle(model)
    env = ENVIRONMENTS["highway-day-clear"]
    scen = [Scenario(env, None, 1), *(Scenario(env, attack(f, "sinusoidal", 1.0), 1)
                                      for f in ("continuous", "cluster", "discrete"))]

    def run(workers: int | Shards, out: Path) -> tuple[object, ...]:
        ctx = ExperimentContext(out_dir=out, data_dir=data, model_dir=model,
                                envs=parse_env_list("highway-day-clear"), quick=True,
                                minutes=0.5, workers=workers)
        out.mkdir()
        recs = record(bundle, scen, ctx.world, 30.0, None, workers)
        return (run_platoon(ctx, lags=(0.3,)).tables[0].rows,
                run_tradeoff(ctx, scales=(0.5,)).tables[0].rows, recs,
                run_impact(ctx).tables[0].rows)

    one = run(1, tmp_path / "one")
    with Shards(2) as pool:
        two = run(pool, tmp_path / "two")
        assert pool._pool is not None  # the pool was used, and left open for the next
    assert one[0] == two[0] and one[1] == two[1] and one[3] == two[3]
    assert len(one[3]) == 12 and any(r["mean_min_thw_change_s"] for r in one[3])
    # the strategies drove differently: there was something to compare
    assert len({r["string_gain_median"] for r in one[0]}) > 1
    for a, b in zip(one[2], two[2], strict=True):
        assert set(a) == set(b)
        for key in a:
            assert np.array_equal(np.asarray(a[key]), np.asarray(b[key]), equal_nan=True), key
    assert any(r["residual"].max() > 0 for r in one[2])
