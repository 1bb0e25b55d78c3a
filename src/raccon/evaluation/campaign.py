"""Campaigns: every attack of a campaign (plus a benign run) in each environment and seed.

:func:`run_campaign` is what ``raccon simulate`` calls. It batches the scenarios, runs them
through the engine, summarises each run from the online counters, classifies its severity
against the benign run of the same environment and seed, and (optionally) writes a Parquet
trace and plots per run. Scenarios run in batches of bounded size, so a large campaign never
holds more than one batch of traces in memory.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from raccon.attacks.spec import AttackSpec, Campaign
from raccon.metrics.summary import severity, summarize
from raccon.world import layout as lay
from raccon.world.config import WorldConfig
from raccon.world.environments import Environment
from raccon.world.leader import LeaderTrajectory
from raccon.world.simulation import BatchResult, Scenario, simulate
from raccon.world.strategies import Strategy, make_strategy

ProgressFn = Callable[[float], None]


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.+-]+", "_", name)[:120]


def run_file_stem(env: str, attack: str, strategy: str, seed: int) -> str:
    return f"{_safe(env)}__{_safe(attack)}__{_safe(strategy)}__s{seed}"


def build_scenarios(campaign: Campaign | None, envs: Sequence[Environment],
                    seeds: Sequence[int], lead: LeaderTrajectory | None = None,
                    include_benign: bool = True) -> list[Scenario]:
    attacks: list[AttackSpec | None] = [None] if include_benign else []
    if campaign is not None:
        attacks.extend(campaign.attacks)
    return [Scenario(env, a, seed, lead) for env in envs for seed in seeds for a in attacks]


def summarize_batch(res: BatchResult) -> list[dict[str, Any]]:
    world = res.world
    runs = []
    for b, sc in enumerate(res.scenarios):
        run: dict[str, Any] = {
            "attack": sc.attack_name,
            "strategy": res.strategy,
            "env": sc.env.name,
            "seed": sc.seed,
            "lead": sc.lead.source if sc.lead is not None else "generator",
        }
        if sc.attack is not None:
            run["operation"] = sc.attack.operation
            run["frequency"] = sc.attack.frequency
            run["mechanism"] = sc.attack.mechanism.kind
            run["impact"] = sc.attack.derived_impact
            run["bias"] = sc.attack.bias.kind if sc.attack.bias is not None else None
        run.update(summarize(res.metrics[b], res.string[b], world.dt_s, world.platoon_size,
                             world.ego))
        extra = res.strategy_results.get("runs")
        if extra is not None:
            run.update(extra[b])
        runs.append(run)
    return runs


def add_severity(runs: list[dict[str, Any]]) -> None:
    benign = {(r["env"], r["seed"], r["strategy"], r["lead"]): r for r in runs
              if r["attack"] == "benign"}
    for r in runs:
        ref = benign.get((r["env"], r["seed"], r["strategy"], r["lead"]))
        r["severity"] = severity(r, r if r["attack"] == "benign" else ref)


def run_campaign(
    campaign: Campaign | None,
    envs: Sequence[Environment],
    strategy: str | Callable[[], Strategy] = "naive_cacc",
    *,
    seeds: Sequence[int] = (0,),
    world: WorldConfig | None = None,
    duration_s: float = 900.0,
    lead: LeaderTrajectory | None = None,
    out_dir: Path | None = None,
    traces: bool = True,
    batch_size: int | None = None,
    progress: ProgressFn | None = None,
) -> dict[str, Any]:
    """Run the campaign and return ``{"runs": [...], ...}``; write files when ``out_dir``."""
    world = world or WorldConfig()
    scenarios = build_scenarios(campaign, envs, seeds, lead)
    if batch_size is None:
        batch_size = 24 if traces else 512
    runs: list[dict[str, Any]] = []
    total = len(scenarios)
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
    for start in range(0, total, batch_size):
        chunk = scenarios[start : start + batch_size]
        strat = make_strategy(strategy) if isinstance(strategy, str) else strategy()

        def _progress(done: int, n: int, _s: int = start, _c: int = len(chunk)) -> None:
            if progress is not None:
                progress((_s + _c * done / max(n, 1)) / total)

        res = simulate(chunk, strat, world, duration_s, record_traces=traces and out_dir
                       is not None, progress=_progress)
        batch_runs = summarize_batch(res)
        if traces and out_dir is not None:
            _write_traces(res, batch_runs, out_dir)
        runs.extend(batch_runs)
    add_severity(runs)
    result = {
        "schema": "raccon.results/1",
        "strategy": runs[0]["strategy"] if runs else None,
        "duration_s": duration_s,
        "world": world.model_dump(),
        "attacks": [a.model_dump(mode="json") for a in campaign.attacks] if campaign else [],
        "runs": runs,
    }
    if out_dir is not None:
        (out_dir / "results.json").write_text(json.dumps(_jsonable(result), indent=1))
    return result


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, np.floating | np.integer):
        return _jsonable(x.item())
    return x


def _write_traces(res: BatchResult, runs: list[dict[str, Any]], out_dir: Path) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    from raccon.reports.graphics import plot_run

    (out_dir / "traces").mkdir(exist_ok=True)
    (out_dir / "plots").mkdir(exist_ok=True)
    for b, run in enumerate(runs):
        tr = res.trace(b)
        stem = run_file_stem(run["env"], run["attack"], run["strategy"], run["seed"])
        table = pa.table({name: tr[:, i] for i, name in enumerate(lay.TRACE_COLUMNS)})
        table = table.replace_schema_metadata({
            "raccon.run": json.dumps(_jsonable({k: v for k, v in run.items()
                                                if not isinstance(v, dict)}))})
        path = out_dir / "traces" / f"{stem}.parquet"
        pq.write_table(table, path)
        run["trace"] = str(path.relative_to(out_dir))
        png = out_dir / "plots" / f"{stem}.png"
        plot_run(tr, run, png)
        run["plot"] = str(png.relative_to(out_dir))
