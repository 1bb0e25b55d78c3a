"""The report of ``raccon evaluate``: the paper's Tables V-VII beside ours, detection, goals."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from raccon.evaluation.tables import (
    detection_table,
    render_markdown,
    resiliency_table,
    strategy_columns,
    write_table,
)
from raccon.reports.markdown import figure_markdown

SUITE_TABLES = {"paper-collision": "V", "paper-efficiency": "VI", "paper-random-dp": "VII"}
WHY = (
    "Our numbers come from a physical closed loop (the paper's CACC law with a first-order "
    "actuator lag, noisy radar and a message-level V2V channel) behind our embedded leader "
    "generator, not from the paper's RDS1000 driving simulator; small biases barely move THW "
    "in such a loop (a constant bias b shifts the CACC equilibrium gap by K_a b / K_g = 0.16 b "
    "m), so naive CACC's THW stays near its benign distribution under most of the paper's "
    "attacks, and the paper's large effects are not reproduced. No number was tuned to match."
)


def _fmt(x: Any, nd: int = 2) -> str:
    if x is None:
        return "n/a"
    if isinstance(x, float):
        return f"{x:.{nd}f}"
    return str(x)


def goals_markdown(goals: dict[str, Any]) -> str:
    rows = [
        ("collisions (goal 0)", "collisions"),
        ("collisions behind a leader braking harder than the road allows (no controller "
         "can match it)", "collisions_behind_leaders_beyond_the_road_limit"),
        ("runs with more time below 0.55 s than benign CACC (goal 0)",
         "runs_below_055_worse_than_benign_cacc"),
        ("max excess time below 0.55 s, points", "max_excess_below_055_pct"),
        ("max |time above 0.75 s - benign CACC|, points (goal <= 2)",
         "max_abs_diff_above_075_pct"),
        ("runs off by more than 2 points above 0.75 s", "runs_above_075_off_by_more_than_2pts"),
        ("attacked runs more than 2 points above its own benign run above 0.75 s (where the "
         "lag or the road makes 0.55 s too short to stop, the headway it keeps)",
         "attacked_runs_above_075_own_benign_plus_2pts"),
        ("benign false positives, % of messages (goal <= 1)", "benign_false_positive_pct"),
        ("largest benign false positives in one world, environment and leader, %",
         "benign_false_positive_max_pct"),
        ("... where (suite/world/environment/leader)", "benign_false_positive_max_cell"),
        ("benign worlds x environments x leaders above 1 %", "benign_cells_above_1pct"),
        ("... of them behind leaders whose reports agree with their motion: largest, %",
         "benign_false_positive_max_consistent_pct"),
        ("... where", "benign_false_positive_max_consistent_cell"),
        ("... cells above 1 %", "benign_cells_above_1pct_consistent"),
        ("recall over tampered messages of impactful attacks (goal >= 0.95)",
         "impactful_recall"),
        ("precision on impactful attacks", "impactful_precision"),
        ("mean detection latency, s (mean over runs)", "mean_latency_s"),
        ("median detection latency over attack windows, s (goal <= 0.2)", "median_latency_s"),
        ("95th percentile detection latency, s (goal <= 1)", "p95_latency_s"),
        ("detected attack windows", "detected_windows"),
        ("impactful attack runs scored", "impactful_runs"),
        ("runs", "runs"),
    ]
    strategies = list(goals)
    lines = ["| goal | " + " | ".join(strategies) + " |",
             "|---|" + "---|" * len(strategies)]
    for label, key in rows:
        lines.append(f"| {label} | " + " | ".join(_fmt(goals[s].get(key), 3)
                                                   for s in strategies) + " |")
    return "\n".join(lines)


WORLDS_NOTE = (
    "Each world variant drives behind the synthetic leader; the real leaders (CARMA, NGSIM "
    "I-80) drive in the unchanged world. `nominal` is the world of the command (`--lag-s`). "
    "The goals must hold in every row, not on average. Where a lag makes 0.55 s too short "
    "to stop, RACCON keeps the headway its identified lag needs: the column against its own "
    "benign run shows what an attack adds to that.")

_WORLD_COLUMNS = (
    ("collisions", "collisions"),
    ("runs below 0.55 s worse than benign CACC", "runs_below_055_worse_than_benign_cacc"),
    ("runs > 2 pts above benign CACC above 0.75 s", "runs_above_075_off_by_more_than_2pts"),
    ("attacked runs > 2 pts above own benign", "attacked_runs_above_075_own_benign_plus_2pts"),
    ("benign FP %", "benign_false_positive_pct"),
    ("largest benign FP %", "benign_false_positive_max_pct"),
    ("recall", "impactful_recall"),
    ("median / p95 latency s", None),
    ("runs", "runs"),
)


def worlds_markdown(by_world: dict[str, dict[str, Any]]) -> str:
    """One row per world (and one for the real leaders) and strategy."""
    head = "| world | strategy | " + " | ".join(c for c, _ in _WORLD_COLUMNS) + " |"
    lines = [head, "|---|---|" + "---|" * len(_WORLD_COLUMNS)]
    for world, goals in by_world.items():
        for strat, g in goals.items():
            cells = []
            for _, key in _WORLD_COLUMNS:
                if key is None:
                    cells.append(f"{_fmt(g.get('median_latency_s'))} / "
                                 f"{_fmt(g.get('p95_latency_s'))}")
                else:
                    cells.append(_fmt(g.get(key), 3 if key.endswith("pct") else 2))
            lines.append(f"| {world} | {strat} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def write_evaluation_report(result: dict[str, Any], out_dir: Path, paper_json: Path) -> Path:
    """Write ``report.md`` and the tables (Markdown, CSV, JSON) under ``out_dir/tables``."""
    runs = result["runs"]
    tables_dir = out_dir / "tables"
    parts = [
        f"# RACCON evaluation (model {result['model_version']})",
        "",
        f"Suites: {', '.join(result['suites'])}; {len(runs)} runs of "
        f"{result['duration_s']:.0f} s; actuator lag {result['world']['vehicle']['lag_s']} s; "
        f"seeds {result.get('seeds')} (the model's data set used seed "
        f"{result.get('data_seed')}"
        + ("; the SAME seed: these benign drives overlap the training data)."
           if result.get("data_seed") in (result.get("seeds") or []) else ")."),
        "Strategies: `raccon` (the bundle's default predictor), `degrade_acc` (the paper's "
        "literal switch to ACC), `naive_cacc` (no resiliency), and `raccon[...]` with the other "
        "predictor, for the side-by-side comparison of the paper-faithful Predictor (previous "
        "COMP inputs) and the project's (trusted sensor history).",
        "",
        "## Goals",
        "",
        goals_markdown(result["goals"]),
        "",
    ]
    by_world = result.get("goals_by_world")
    if by_world:
        parts += ["## Goals per world", "", WORLDS_NOTE, "", worlds_markdown(by_world), ""]
    for suite, table_id in SUITE_TABLES.items():
        suite_runs = [r for r in runs if r.get("suite") == suite]
        if not suite_runs:
            continue
        table = resiliency_table(suite_runs, table_id, paper_json,
                                 strategies=strategy_columns(suite_runs))
        write_table(table, tables_dir / f"table-{table_id}")
        parts += [f"## Table {table_id} ({suite})", "", render_markdown(table), "", WHY, ""]
    det_runs = [r for r in runs if "detection" in r]
    if det_runs:
        table = detection_table(det_runs, "Detection per attack and strategy")
        write_table(table, tables_dir / "detection")
        parts += ["## Detection", "", render_markdown(table), ""]
    for suite, fig in result.get("figures", {}).items():
        parts += [figure_markdown(out_dir / fig, out_dir, f"Suite {suite}: its first attack "
                                  "in the first environment, every strategy"), ""]
    path = out_dir / "report.md"
    path.write_text("\n".join(parts))
    return path
