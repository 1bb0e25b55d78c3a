"""A campaign's runs as a Parquet dataset: one row per run, one schema, the attack spec beside
its metrics, written batch by batch; a campaign too large for results.json keeps no runs."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq
import pytest

from raccon.cli import resolve_campaign
from raccon.evaluation import campaign as campaign_mod
from raccon.evaluation.campaign import run_campaign
from raccon.evaluation.runs_dataset import RunsWriter, flatten_run, read_runs
from raccon.world.environments import parse_env_list

ENVS = "highway-day-clear,city-night-clear"


def _campaign(out: Path | None, **kw: Any) -> dict[str, Any]:
    return run_campaign(resolve_campaign("builtin:demo"), parse_env_list(ENVS), "naive_cacc",
                        seeds=(0, 1), duration_s=45.0, out_dir=out, batch_size=5, **kw)


def test_the_dataset_holds_every_run_of_results_json_with_its_attack_spec(
        tmp_path: Path) -> None:
    result = _campaign(tmp_path)
    runs = json.loads((tmp_path / "results.json").read_text())["runs"]
    assert result["runs_dataset"] == "runs" and len(runs) == result["n_runs"] == 24
    files = sorted((tmp_path / "runs").glob("part-*.parquet"))
    assert len(files) == 5 and not (tmp_path / "runs.partial").exists()  # 24 runs, 5 a batch
    schemas = [pq.read_schema(f) for f in files]
    assert all(s.equals(schemas[0]) for s in schemas)  # benign and attacked batches alike
    table = read_runs(tmp_path / "runs").sort_by("run")
    assert table.column("run").to_pylist() == list(range(24))
    assert "thw_attack" not in table.column_names  # only its fields, thw_attack.min_s ...
    rows = table.to_pylist()
    specs = {a["name"]: a for a in result["attacks"]}
    for row, run in zip(rows, runs, strict=True):
        flat = flatten_run(run)
        for key in table.column_names:
            if key not in ("run", "attack_spec"):
                assert row[key] == flat.get(key), key
        if run["attack"] == "benign":
            assert row["attack_spec"] is None and row["thw_attack.min_s"] is None
        else:  # the spec drives the run again
            assert json.loads(row["attack_spec"]) == specs[run["attack"]]
            assert row["thw_attack.min_s"] == run["thw_attack"]["min_s"] is not None


def test_a_campaign_larger_than_results_json_takes_keeps_no_runs_but_sums_them_up(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    small = _campaign(tmp_path / "small")
    monkeypatch.setattr(campaign_mod, "RUNS_IN_JSON", 10)
    large = _campaign(tmp_path / "large")
    assert large["runs"] is None and large["n_runs"] == 24
    assert json.loads((tmp_path / "large" / "results.json").read_text())["runs"] is None
    assert large["groups"] == small["groups"]
    assert len(large["groups"]) == 6 and sum(g["runs"] for g in large["groups"]) == 24
    # the groups are what the runs say
    ramp = [r for r in small["runs"] if r["attack"] == "ramp-collision"]
    row = next(g for g in large["groups"] if g["attack"] == "ramp-collision")
    assert row["thw_min_s"] == min(r["thw"]["min_s"] for r in ramp)
    assert row["severe"] == sum(r["severity"] == "severe" for r in ramp)
    assert row["mean_below_0.55_pct"] == pytest.approx(
        sum(r["thw"]["below_pct"] for r in ramp) / len(ramp), rel=1e-12)
    # and the dataset holds them all, the same as the small campaign's
    assert read_runs(tmp_path / "large" / "runs").sort_by("run").equals(
        read_runs(tmp_path / "small" / "runs").sort_by("run"))


def test_batches_of_different_columns_share_one_schema_once_finished(tmp_path: Path) -> None:
    w = RunsWriter(tmp_path)
    w.write(1, [{"attack": "a", "x": 1, "sub": {"y": 2.5}}], [1], ['{"name": "a"}'])
    w.write(0, [{"attack": "benign", "x": None, "sub": None}], [0], [None])
    w.write(2, [{"attack": "b", "x": 2.5, "sub": {"y": None}, "tags": [1, 2]}], [2], ['{}'])
    path = w.finish()
    table = read_runs(path).sort_by("run")
    assert table.schema.field("x").type == "double"  # an int in one batch, a float in another
    assert "sub" not in table.column_names
    assert table.to_pylist() == [
        {"run": 0, "attack": "benign", "x": None, "sub.y": None, "attack_spec": None,
         "tags": None},
        {"run": 1, "attack": "a", "x": 1.0, "sub.y": 2.5, "attack_spec": '{"name": "a"}',
         "tags": None},
        {"run": 2, "attack": "b", "x": 2.5, "sub.y": None, "attack_spec": "{}",
         "tags": "[1, 2]"}]


def test_an_interrupted_campaign_leaves_the_previous_dataset_whole(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    _campaign(tmp_path)
    before = read_runs(tmp_path / "runs")
    calls = [0]
    real = campaign_mod._run_chunk

    def dies_on_the_third_batch(*args: Any, **kw: Any) -> Any:
        calls[0] += 1
        if calls[0] == 3:
            raise KeyboardInterrupt
        return real(*args, **kw)

    monkeypatch.setattr(campaign_mod, "_run_chunk", dies_on_the_third_batch)
    other = dict(seeds=(7,))  # another campaign: its rows would differ from the earlier's
    with pytest.raises(KeyboardInterrupt):
        run_campaign(resolve_campaign("builtin:demo"), parse_env_list(ENVS), "naive_cacc",
                     duration_s=45.0, out_dir=tmp_path, batch_size=5, **other)
    # the batches done were written as they completed, beside the earlier dataset, untouched
    assert sorted(p.name for p in (tmp_path / "runs.partial").iterdir()) == [
        "part-00000.parquet", "part-00001.parquet"]
    parts = sorted((tmp_path / "runs.partial").iterdir())  # (one schema only once finished)
    assert [s for p in parts for s in pq.read_table(p).column("seed").to_pylist()] == [7] * 7
    assert read_runs(tmp_path / "runs").equals(before)
    monkeypatch.setattr(campaign_mod, "_run_chunk", real)
    _campaign(tmp_path)  # the next run clears the partial one
    assert not (tmp_path / "runs.partial").exists()
    assert read_runs(tmp_path / "runs").sort_by("run").equals(before.sort_by("run"))


def test_a_folder_in_the_way_that_is_not_a_dataset_is_never_replaced(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from raccon.cli import main

    mine = tmp_path / "runs" / "tax"  # the README's --out runs/tax, run from one level up
    mine.mkdir(parents=True)
    (mine / "results.json").write_text("{}")
    rc = main(["simulate", "--minutes", "0.1", "--no-traces", "--out", str(tmp_path)])
    assert rc == 2 and "is not a runs dataset" in capsys.readouterr().err
    assert (mine / "results.json").read_text() == "{}"
    assert not (tmp_path / "results.json").exists()  # refused before it drove


def test_values_no_one_type_holds_are_kept_as_text_not_refused(tmp_path: Path) -> None:
    w = RunsWriter(tmp_path)
    w.write(0, [{"attack": "a", "extra": 1}, {"attack": "b", "extra": True}], [0, 1], [None] * 2)
    w.write(1, [{"attack": "c", "extra": "high"}], [2], [None])
    w.write(2, [{"attack": "d", "extra": 2.5}], [3], [None])
    w.write(3, [{"attack": "e", "extra": "low"}, {"attack": "f", "extra": 7}], [4, 5],
            [None] * 2)
    table = read_runs(w.finish()).sort_by("run")
    assert table.schema.field("extra").type == "string"
    # text as it is, whichever batch it came in; anything else as JSON
    assert table.column("extra").to_pylist() == ["1", "true", "high", "2.5", "low", "7"]
    assert table.schema.field("attack_spec").type == "string"  # null in every batch here
