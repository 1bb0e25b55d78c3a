"""Paper-layout tables: shape, aggregation over environments and seeds, paper values."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import pytest

from raccon.evaluation.tables import (
    Stat,
    aggregate_runs,
    detection_table,
    fmt_num,
    fmt_stat,
    paper_attack_keys,
    render_markdown,
    resiliency_table,
    write_table,
)

STRATS = ("raccon", "degrade_acc", "naive_cacc")


def run(attack: str, strategy: str, env: str, seed: int, below: float, above: float,
        max_s: float = 0.7, collision: bool = False, **extra: Any) -> dict[str, Any]:
    r = {"attack": attack, "strategy": strategy, "env": env, "seed": seed,
         "collision": collision,
         "thw": {"below_pct": below, "band_pct": 100.0 - below - above, "above_pct": above,
                 "min_s": 0.4, "max_s": max_s, "mean_s": 0.6}}
    r.update(extra)
    return r


def grid(attacks: list[str]) -> list[dict[str, Any]]:
    runs = []
    for a in attacks:
        for s in STRATS:
            for env in ("highway-day-clear", "city-night-snow"):
                for seed in (0, 1):
                    below = 10.0 * seed if s == "naive_cacc" else 0.0
                    runs.append(run(a, s, env, seed, below, 40.0 if s == "degrade_acc"
                                    else 0.0, collision=(s == "naive_cacc" and seed == 1)))
    return runs


@pytest.mark.parametrize("table,last", [("V", "Collision"), ("VI", "Max THW (s)"),
                                        ("VII", "Max THW (s)")])
def test_table_shape_and_paper_values(table: str, last: str, paper_json: Path) -> None:
    keys = paper_attack_keys(paper_json, table)
    assert len(keys) == 6
    t = resiliency_table(grid(keys), table, paper_json)
    assert len(t.blocks) == 2  # the paper's two groups
    for b in t.blocks:
        assert b.shape == (4, 1 + 3 * 3 * 2)
        assert len(b.header) == 3
        assert all(len(h) == 19 for h in b.header)
        assert [r[0] for r in b.rows][-1] == last
        assert b.header[1][1:7] == ["RACCON", "", "Degrade ACC", "", "Naive CACC", ""]
        assert b.header[2][1:3] == ["ours", "paper"]
    md = render_markdown(t)
    spec = json.loads(paper_json.read_text())["tables"][table]
    for a in spec["attacks"]:
        assert a["header"] in md
    assert len(t.records) == 6 * 3 * 4
    # the paper's values sit next to ours
    rec = {(r["paper_key"], r["column"], r["metric"]): r for r in t.records}
    cells = spec["cells"]
    for k in keys:
        for col in ("RACCON", "Degrade ACC", "Naive CACC"):
            for row in spec["rows"]:
                assert rec[(k, col, row["key"])]["paper"] == cells[k][col][row["key"]]


def test_table_v_cells(paper_json: Path) -> None:
    keys = paper_attack_keys(paper_json, "V")
    t = resiliency_table(grid(keys), "V", paper_json)
    first = t.blocks[0]
    below = first.rows[0]
    # naive CACC, first attack: ours 5 [0-10] (mean over 2 envs x 2 seeds), paper 84.54
    assert below[5:7] == ["5 [0-10]", "84.54"]
    assert below[1:3] == ["0", "0"]
    coll = first.rows[3]
    assert coll[1:3] == ["0/4", "No"]
    assert coll[5:7] == ["2/4", "Yes"]
    above = first.rows[2]
    assert above[3:5] == ["40", "45.99"]
    r = next(x for x in t.records if x["column"] == "Naive CACC" and x["metric"] == "collision"
             and x["paper_key"] == keys[0])
    assert r["collisions"] == 2 and r["n"] == 4
    # std spread, and a table without runs for an attack shows n/a
    t2 = resiliency_table(grid(keys[:1]), "V", paper_json, spread="std")
    assert t2.blocks[0].rows[0][5] == "5 ±5"
    assert t2.blocks[1].rows[0][1] == "n/a"


def test_attack_map_renames_our_attacks(paper_json: Path) -> None:
    keys = paper_attack_keys(paper_json, "VI")
    runs = grid(["my-attack"])
    t = resiliency_table(runs, "VI", paper_json, {"my-attack": keys[0]})
    assert t.blocks[0].rows[3][1:3] == ["0.7", "0.65"]  # Max THW, RACCON
    with pytest.raises(ValueError, match="not in Table VI"):
        resiliency_table(runs, "VI", paper_json, {"my-attack": "no such key"})


def test_tiny_paper_json(tmp_path: Path) -> None:
    doc = {"tables": {"V": {
        "caption": "Tiny", "groups": ["G"], "columns": ["RACCON", "Degrade ACC", "Naive CACC"],
        "attacks": [{"key": "a", "header": "Attack A", "group": "G"}],
        "rows": [{"key": "thw_below_0.55_pct"}, {"key": "collision"}],
        "cells": {"a": {"RACCON": {"thw_below_0.55_pct": 1.5, "collision": True}}}}}}
    p = tmp_path / "paper.json"
    p.write_text(json.dumps(doc))
    t = resiliency_table([run("a", "raccon", "e", 0, 2.0, 0.0)], "table v", p)
    assert t.blocks[0].shape == (2, 7)
    assert t.blocks[0].rows[0][1:3] == ["2", "1.5"]
    assert t.blocks[0].rows[1][1:3] == ["0/1", "Yes"]
    assert t.blocks[0].rows[0][3:5] == ["n/a", "n/a"]


def test_aggregate_skips_missing_values() -> None:
    runs = [run("x", "raccon", "e", 0, 1.0, 0.0), run("x", "raccon", "e", 1, 3.0, 0.0)]
    runs[1]["thw"]["below_pct"] = None
    agg = aggregate_runs(runs)
    st = agg[("x", "raccon")]["below_pct"]
    assert st.n == 1 and st.n_runs == 2 and st.mean == 1.0


def test_formatting() -> None:
    assert fmt_num(100.0) == "100" and fmt_num(0.0) == "0" and fmt_num(84.54) == "84.54"
    assert fmt_num(12.345, 1) == "12.3" and fmt_num(None) == "n/a"
    assert fmt_num(-0.001) == "0"
    assert fmt_stat(Stat((1.0, 2.0, 3.0), 3)) == "2 [1-3]"
    assert fmt_stat(Stat((2.0, 2.0), 2)) == "2"
    assert fmt_stat(Stat((), 2)) == "n/a"


def _det(tp: int, fp: int, fn: int, tn: int, lat: float | None, detected: int) -> dict:
    return {"unit": "message", "tp": tp, "fp": fp, "fn": fn, "tn": tn, "latency_s": lat,
            "windows": 2, "detected": detected}


def test_detection_table_and_write(tmp_path: Path) -> None:
    runs = [
        run("a", "naive_cacc", "e", 0, 0, 0),  # no detector: left out
        run("a", "degrade_acc", "e", 0, 0, 0, detection=_det(1, 0, 1, 8, 0.2, 1)),
        run("a", "raccon", "e", 0, 0, 0, detection=_det(4, 1, 0, 5, 0.1, 2)),
        run("a", "raccon", "e", 1, 0, 0, detection=_det(4, 0, 0, 6, 0.4, 2)),
        run("jam", "raccon", "e", 0, 0, 0, detection={
            "unit": "window", "precision": None, "recall": 0.5, "latency_s": 0.5,
            "windows": 4, "detected": 2, "flag_steps_outside": 1, "steps_outside": 100}),
    ]
    t = detection_table(runs)
    b = t.blocks[0]
    assert b.shape == (3, 9)
    assert [r[:2] for r in b.rows] == [["a", "RACCON"], ["a", "Degrade ACC"],
                                       ["jam", "RACCON"]]
    assert b.rows[0][4:9] == ["0.89", "1", "0.94", "8.33", "0.25"]
    assert b.rows[2][3:9] == ["window", "n/a", "0.5", "n/a", "1", "0.5"]
    paths = write_table(t, tmp_path / "out" / "detection")
    assert {p.suffix for p in paths.values()} == {".md", ".csv", ".json"}
    assert "| a | RACCON | 2 |" in paths["md"].read_text()
    rows = list(csv.DictReader(paths["csv"].open()))
    assert len(rows) == 3 and rows[0]["tp"] == "8"
    doc = json.loads(paths["json"].read_text())
    assert doc["records"][0]["recall"] == 1.0
    # a plain list of row dicts works too
    p2 = write_table([{"k": "x", "v": 1.5}, {"k": "y", "v": None}], tmp_path / "plain")
    assert "| x | 1.5 |" in p2["md"].read_text()
    assert p2["csv"].read_text().splitlines() == ["k,v", "x,1.5", "y,"]


def test_write_resiliency_table(tmp_path: Path, paper_json: Path) -> None:
    keys = paper_attack_keys(paper_json, "VII")
    t = resiliency_table(grid(keys), "VII", paper_json)
    paths = write_table(t, tmp_path / "table7")
    md = paths["md"].read_text()
    assert md.startswith("### Table VII")
    assert "Random Mutation Attacks" in md and "Delivery Prevention Attacks" in md
    rows = list(csv.DictReader(paths["csv"].open()))
    assert len(rows) == len(t.records) == 72
    assert {"paper_key", "column", "metric", "mean", "min", "max", "paper"} <= set(rows[0])
