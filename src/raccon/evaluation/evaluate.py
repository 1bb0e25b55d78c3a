"""``raccon evaluate``: RACCON, degrade-to-ACC and naive CACC on attack suites (paper section X).

For every suite and environment and seed, each attack (and a benign run) is driven by
``naive_cacc``, ``degrade_acc``, ``raccon`` (the bundle's default predictor) and, for the
side-by-side comparison of the detector designs, ``raccon`` with the other predictor
(``raccon[paper]`` or ``raccon[trusted]``). Runs of strategies that detect carry a
``detection`` object (precision, recall, F1, false-positive %, latency), scored per accepted
message from the ground truth of the message log (delivery-prevention attacks: per window).
An attack is *impactful* if, under ``naive_cacc`` in the same environment and seed, it moves
the minimum THW by 0.02 s or a THW band by one point, or collides.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from raccon.attacks.spec import Campaign, builtin_campaign
from raccon.evaluation.campaign import (
    add_severity,
    build_scenarios,
    check_lead_physics,
    check_lead_reports,
    summarize_batch,
)
from raccon.evaluation.runs_dataset import RunsWriter, jsonable, write_runs
from raccon.evaluation.scoring import is_impactful, pooled_detection, score_run
from raccon.onboard.bundle import ModelBundle, load_bundle
from raccon.onboard.strategy import RacconFactory
from raccon.world.config import WorldConfig, WorldVariant
from raccon.world.environments import Environment
from raccon.world.executor import Shards, shards, worker_count
from raccon.world.leader import LeaderTrajectory
from raccon.world.simulation import Scenario, simulate
from raccon.world.strategies import Strategy, StrategySpec

#: built-in suites and the paper's table each one reproduces
SUITES: dict[str, str | None] = {
    "paper-collision": "V",
    "paper-efficiency": "VI",
    "paper-random-dp": "VII",
    "paper-nday": None,
    "paper-impact": None,
    "closed-loop": None,
    # the worst attacks raccon redteam found (tools/make_redteam_suite.py): every later
    # defence is checked against them
    "redteam": None,
}


def paper_tables_path() -> Path:
    """The package's own copy of the paper's transcribed tables."""
    return Path(str(resources.files("raccon") / "reference" / "paper-tables.json"))


def strategy_factories(bundle: ModelBundle, paper_design: bool = False
                       ) -> list[Callable[[], Strategy]]:
    """The strategies ``evaluate`` drives; ``paper_design`` adds ``raccon_paper`` (the
    paper's design, beside the present one). The factories pickle, for worker processes."""
    default = bundle.default_predictor
    other = "paper" if default == "trusted" else "trusted"
    out: list[Callable[[], Strategy]] = [
        StrategySpec("naive_cacc"),
        RacconFactory(bundle, mode="degrade_acc"),
        RacconFactory(bundle, mode="raccon"),
        RacconFactory(bundle, predictor=other, mode="raccon"),
    ]
    if paper_design:
        out.append(RacconFactory(bundle, mode="raccon_paper"))
    return out


def _run_batch(scenarios: Sequence[Scenario], strategy: Strategy, world: WorldConfig,
               duration_s: float) -> list[dict[str, Any]]:
    res = simulate(scenarios, strategy, world, duration_s, log_messages=strategy.detects)
    runs = summarize_batch(res)
    steps = res.strategy_results.get("steps")
    if steps is None:
        return runs
    n = steps["flag"].shape[0]
    for b, (sc, run) in enumerate(zip(scenarios, runs, strict=True)):
        window = res.attack_window(b, n)
        run["detection"] = score_run(
            res.message_log(b), steps["held_seq"][:, b], steps["flag"][:, b],
            steps["no_comm"][:, b], window, world.dt_s,
            sc.attack.scored_operation if sc.attack is not None else None)
    return runs


def _run_task(task: tuple[list[Scenario], int, WorldConfig, float],
              factories: Sequence[Callable[[], Strategy]]) -> list[dict[str, Any]]:
    """One batch of one cell under one strategy (``factories[task[1]]``): a worker's task."""
    chunk, which, world, duration_s = task
    return _run_batch(chunk, factories[which](), world, duration_s)


#: a real trace's drive stops this long before the trace ends (s), as ``--lead-trace``'s
LEAD_MARGIN_S = 1.0
#: the shortest drive worth scoring behind a real leader (s)
MIN_REAL_DRIVE_S = 10.0
NOMINAL_WORLD = "nominal"
REAL_GROUP = "real leaders"


@dataclass(frozen=True)
class Cell:
    """One suite in one world behind one leader: a batch of scenarios of one length."""

    suite: str
    world_name: str
    world: WorldConfig
    duration_s: float
    scenarios: list[Scenario]
    group: str  # the report's row: the world's name, or "real leaders"
    #: the environments whose road cannot deliver the leader's braking (physics records)
    physics: tuple[dict[str, Any], ...] = ()
    #: the leader's reported acceleration contradicts its motion (see check_lead_reports)
    reports: dict[str, Any] | None = None


def real_leads(specs: Sequence[str], real_dir: Path | None,
               dt_s: float) -> list[LeaderTrajectory]:
    """The trajectories a campaign's ``leads`` name (``real``: every real leader and
    preceding vehicle of the real data sets)."""
    from raccon.world.traces import list_real_leaders, parse_lead_trace

    out: list[LeaderTrajectory] = []
    for spec in specs:
        if spec == "real":
            out.extend(t for _, t in list_real_leaders(real_dir, dt_s=dt_s,
                                                         include_preceding=True))
        else:
            out.append(parse_lead_trace(spec, real_dir, dt_s=dt_s))
    return out


def suite_cells(name: str, camp: Campaign, envs: Sequence[Environment], seeds: Sequence[int],
                world: WorldConfig, duration_s: float, lead: LeaderTrajectory | None,
                real_dir: Path | None = None) -> list[Cell]:
    """A suite's cells: the given world (or each of the campaign's world variants instead)
    behind ``lead``, then each of the campaign's real leaders in the given world, driven
    for ``duration_s`` or until the trace ends (traces too short to score are skipped)."""
    cells = []
    variants = ([(v.name, _apply(name, v, world)) for v in camp.worlds] if camp.worlds
                else [(NOMINAL_WORLD, world)])
    outer = tuple(check_lead_physics(lead, envs, duration_s, warn=False))
    outer_reports = check_lead_reports(lead, duration_s)
    for wname, w in variants:
        cells.append(Cell(name, wname, w, duration_s, build_scenarios(camp, envs, seeds, lead),
                          wname, outer, outer_reports))
    seen = {lead.source} if lead is not None else set()
    for tr in real_leads(camp.leads or [], real_dir, world.dt_s):
        length = min(duration_s, tr.duration_s - LEAD_MARGIN_S)
        if length >= MIN_REAL_DRIVE_S and tr.source not in seen:
            seen.add(tr.source)
            cells.append(Cell(name, NOMINAL_WORLD, world, length,
                              build_scenarios(camp, envs, seeds, tr), REAL_GROUP,
                              tuple(check_lead_physics(tr, envs, length, warn=False)),
                              check_lead_reports(tr, length)))
    return cells


def _apply(suite: str, variant: WorldVariant, world: WorldConfig) -> WorldConfig:
    try:
        return variant.apply(world)
    except ValueError as err:
        detail = "; ".join(x.strip() for x in str(err).splitlines()[1:]) or str(err)
        raise ValueError(f"suite {suite}: world {variant.name!r} does not apply to this "
                         f"world: {detail}") from None


def evaluate(
    model: Path | str | ModelBundle,
    suites: Sequence[tuple[str, Campaign]],
    envs: Sequence[Environment],
    *,
    seeds: Sequence[int] = (1,),
    world: WorldConfig | None = None,
    duration_s: float = 900.0,
    lead: LeaderTrajectory | None = None,
    out_dir: Path | None = None,
    batch_size: int = 96,
    progress: Callable[[float], None] | None = None,
    examples: bool = True,
    real_dir: Path | None = None,
    paper_design: bool = False,
    strategies: Sequence[Callable[[], Strategy]] | None = None,
    workers: int | Shards = 1,
) -> dict[str, Any]:
    """Run the suites against every strategy; return (and write) results, tables, goals.

    ``paper_design`` also drives ``raccon_paper``, the paper's design (its Predictor,
    Comparator and Mitigator without v2's Message Checker, stopping guard and lag
    identification; see :data:`raccon.onboard.runtime.STRATEGY_PAPER`). ``strategies``
    (factories) replaces the default set; ``naive_cacc`` must be among them, since an
    attack's impact is judged under it.

    The default seed (1) differs from ``raccon data build``'s (0), so the benign drives the
    detector is scored on are not the drives it was trained and calibrated on. A suite that
    lists ``worlds`` or ``leads`` (the built-in ``generalization``) is also driven in those
    (:func:`suite_cells`); every run names its ``world``.

    With ``workers`` above 1 the batches run in that many processes (the factories must
    then pickle: :func:`strategy_factories`' do, a lambda does not); the runs are the same,
    bit for bit; a :class:`~raccon.world.executor.Shards` given is used and left open.
    """
    worker_count(workers)  # checked before any work
    world = world or WorldConfig()
    bundle = model if isinstance(model, ModelBundle) else load_bundle(model)
    if strategies is not None and paper_design:
        raise ValueError("evaluate: give strategies or paper_design, not both (add "
                         "raccon_paper to the strategies instead)")
    factories = (list(strategies) if strategies is not None
                 else strategy_factories(bundle, paper_design))
    names = [make().name for make in factories]
    if "naive_cacc" not in names:
        raise ValueError("evaluate: the strategies must include naive_cacc (an attack's "
                         "impact is judged under it)")
    if len(set(names)) != len(names):
        raise ValueError(f"evaluate: two strategies share a name in {names} (their runs "
                         "would be pooled)")
    physics = check_lead_physics(lead, envs, duration_s, stacklevel=2)
    cells = [c for name, camp in suites
             for c in suite_cells(name, camp, envs, seeds, world, duration_s, lead, real_dir)]
    known = {(r["trace"], r["env"]) for r in physics}
    for c in cells:  # a real leader braking beyond a road's limit: said, not silently counted
        for rec in c.physics:
            if (rec["trace"], rec["env"]) not in known:
                known.add((rec["trace"], rec["env"]))
                physics.append(rec)
    # one task per batch of a cell under a strategy; the workers drive them in any order,
    # the runs are put back in this one (a scenario drives the same in any batch or process)
    tasks = [(cell, k, cell.scenarios[start:start + batch_size])
             for cell in cells for k in range(len(factories))
             for start in range(0, len(cell.scenarios), batch_size)]
    # (the batches are the same for any number of workers: a batch that stops early, every
    # row collided, scores its rows' detection over its own steps)
    firsts = {c.suite: c for c in reversed(cells)}  # each suite's first cell
    shown = ([firsts[n] for n, _ in suites if n in firsts]
             if out_dir is not None and examples else [])
    if out_dir is not None:  # a folder in the way of the runs dataset: refused now
        RunsWriter.check(out_dir)
    with shards(workers) as pool:
        results = pool.each(_run_task, [(chunk, k, cell.world, cell.duration_s)
                                        for cell, k, chunk in tasks], factories,
                            progress=progress,
                            weights=[len(chunk) * cell.duration_s for cell, _, chunk in tasks])
        example_traces = _example_traces(shown, factories, pool)
    runs: list[dict[str, Any]] = []
    for (cell, _, _), batch_runs in zip(tasks, results, strict=True):
        for r in batch_runs:
            r["suite"] = cell.suite
            r["world"] = cell.world_name
            r["group"] = cell.group
            r["duration_s"] = cell.duration_s
            beyond = [p for p in cell.physics if p["env"] == r["env"]]
            r["lead_exceeds_d_max"] = bool(beyond)
            r["lead_reports_inconsistent"] = cell.reports is not None
            # a collision counts as the road's only from the leader's impossible
            # braking on (one second before its peak); before it, the controller's
            r["collision_beyond_road"] = bool(
                beyond and r["collision"] and r.get("collision_time_s") is not None
                and r["collision_time_s"] >= beyond[0]["at_s"] - 1.0)
        runs.extend(batch_runs)
    _mark_impactful(runs)
    for suite, _ in suites:
        add_severity([r for r in runs if r["suite"] == suite])
    result: dict[str, Any] = {
        "schema": "raccon.results/1",
        "model_version": bundle.version,
        "model": str(bundle.path),
        "duration_s": duration_s,
        "world": world.model_dump(),
        "worlds": {f"{name}/{v.name}": v.model_dump() for name, camp in suites
                   for v in camp.worlds or []},
        "suites": [name for name, _ in suites],
        "seeds": list(seeds),
        "data_seed": bundle.meta.data.seed if bundle.meta.data is not None else None,
        "physics_warnings": physics,
        "report_warnings": list({c.reports["trace"]: c.reports for c in cells
                                 if c.reports is not None}.values()),
        "runs": runs,
        "goals": goals(runs),
    }
    groups = list(dict.fromkeys(r["group"] for r in runs))
    if len(groups) > 1:  # the worlds and leaders apart: the goals hold in each, not on average
        result["goals_by_world"] = {g: goals([r for r in runs if r["group"] == g])
                                    for g in groups}
    if out_dir is not None:
        from raccon.reports.evaluation import write_evaluation_report

        out_dir.mkdir(parents=True, exist_ok=True)
        specs = {(name, a.name): json.dumps(a.model_dump(mode="json"))
                 for name, camp in suites for a in camp.attacks}
        result["runs_dataset"] = str(write_runs(
            out_dir, results, lambda r: specs.get((r["suite"], r["attack"]))
        ).relative_to(out_dir))
        (out_dir / "results.json").write_text(json.dumps(jsonable(result), indent=1))

        if examples:
            result["figures"] = _example_figures(example_traces, out_dir)
        write_evaluation_report(result, out_dir, paper_tables_path())
    return result


def _example_traces(cells: Sequence[Cell], factories: Sequence[Callable[[], Strategy]],
                    pool: Shards) -> list[tuple[str, str, dict[str, np.ndarray]]]:
    """Each cell's first attack in its first environment (in that cell's world), driven by
    every strategy: (suite, title, strategy -> trace) per cell that has an attack."""
    shown = [(cell, sc) for cell in cells
             for sc in [next((x for x in cell.scenarios if x.attack is not None), None)]
             if sc is not None]
    tasks = [(sc, k, cell.world, cell.duration_s)
             for cell, sc in shown for k in range(len(factories))]
    traces = pool.each(_trace_task, tasks, factories)
    out = []
    for i, (cell, sc) in enumerate(shown):
        mine = traces[i * len(factories):(i + 1) * len(factories)]
        out.append((cell.suite, f"{cell.suite}: {sc.attack_name} in {sc.env.name}",
                     dict(mine)))
    return out


def _trace_task(task: tuple[Scenario, int, WorldConfig, float],
                factories: Sequence[Callable[[], Strategy]]) -> tuple[str, np.ndarray]:
    """One example drive with its trace: a worker's task."""
    sc, which, world, duration_s = task
    res = simulate([sc], factories[which](), world, duration_s, record_traces=True)
    return res.strategy, res.trace(0)


def _example_figures(examples: Sequence[tuple[str, str, dict[str, np.ndarray]]],
                     out_dir: Path) -> dict[str, str]:
    """One figure per suite: its example drive under every strategy."""
    from raccon.reports.graphics import plot_strategies

    figs: dict[str, str] = {}
    (out_dir / "figures").mkdir(parents=True, exist_ok=True)
    for suite, title, traces in examples:
        path = out_dir / "figures" / f"{suite}.png"
        plot_strategies(traces, title, path)
        figs[suite] = str(path.relative_to(out_dir))
    return figs


def _key(r: dict[str, Any]) -> tuple[Any, ...]:
    return (r["suite"], r.get("world", NOMINAL_WORLD), r["env"], r["seed"], r["lead"])


def _drive(r: dict[str, Any]) -> tuple[Any, ...]:
    """The drive a run shares with the other strategies' runs and the benign run (world
    names are a suite's own: two suites may name different worlds alike)."""
    return (r.get("suite"), r.get("world", NOMINAL_WORLD), r["env"], r["seed"], r["lead"])


def _mark_impactful(runs: list[dict[str, Any]]) -> None:
    naive = {(_key(r), r["attack"]): r for r in runs if r["strategy"] == "naive_cacc"}
    for r in runs:
        if r["attack"] == "benign":
            r["impactful"] = False
            continue
        attacked = naive.get((_key(r), r["attack"]))
        benign = naive.get((_key(r), "benign"))
        r["impactful"] = bool(attacked is not None and benign is not None
                              and is_impactful(attacked, benign))


def goals(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """The issue's goals, measured: safety and efficiency of RACCON, detection quality."""
    benign_cacc = {_drive(r): r for r in runs
                   if r["strategy"] == "naive_cacc" and r["attack"] == "benign"}
    out: dict[str, Any] = {}
    for strat in sorted({r["strategy"] for r in runs if r["strategy"] != "naive_cacc"}):
        mine = [r for r in runs if r["strategy"] == strat]
        # a leader braking harder than the road allows defeats every controller: apart
        beyond = [r for r in mine if r.get("collision_beyond_road")]
        collisions = [f"{r['suite']}/{r.get('world', NOMINAL_WORLD)}/{r['attack']}/{r['env']}"
                      f"/{r['lead']}" for r in mine
                      if r["collision"] and not r.get("collision_beyond_road")]
        own_benign = {_drive(r): r for r in mine if r["attack"] == "benign"}
        above_own = []  # against the strategy's own benign run: the headway it keeps
        for r in mine:
            own = own_benign.get(_drive(r))
            if (r["attack"] != "benign" and own is not None and r["thw"]["above_pct"]
                    is not None and own["thw"]["above_pct"] is not None):
                above_own.append(r["thw"]["above_pct"] - own["thw"]["above_pct"])
        below_worse, above_off = [], []
        for r in mine:
            ref = benign_cacc.get(_drive(r))
            if ref is None or r["thw"]["below_pct"] is None or ref["thw"]["below_pct"] is None:
                continue
            if r["thw"]["below_pct"] > ref["thw"]["below_pct"] + 1e-9:
                below_worse.append(r["thw"]["below_pct"] - ref["thw"]["below_pct"])
            above_off.append(abs(r["thw"]["above_pct"] - ref["thw"]["above_pct"]))
        det_benign = [r["detection"] for r in mine if r["attack"] == "benign" and "detection"
                      in r]
        det_impact = [r["detection"] for r in mine if r.get("impactful") and "detection" in r
                      and r.get("operation") != "delivery_prevention"]
        pooled_b = pooled_detection(det_benign) if det_benign else None
        # every environment, world variant and leader on its own (the goal is not an average)
        cells: dict[str, list[dict[str, Any]]] = {}
        for r in mine:
            if r["attack"] == "benign" and "detection" in r:
                suite, w, env, _seed, lead = _drive(r)
                cells.setdefault(f"{suite}/{w}/{env}/{lead}", []).append(r["detection"])
        cell_fp = {k: pooled_detection(v)["false_positive_pct"] for k, v in cells.items()}
        cell_fp = {k: v for k, v in cell_fp.items() if v is not None}
        worst_cell = max(cell_fp, key=lambda k: cell_fp[k]) if cell_fp else None
        # apart: the leaders whose reports agree with their motion (behind the others a flag
        # may be right: the message contradicts the radar)
        faulty = {"/".join(map(str, (*_drive(r)[:3], _drive(r)[4]))) for r in mine
                  if r.get("lead_reports_inconsistent")}
        fp_ok = {k: v for k, v in cell_fp.items() if k not in faulty}
        worst_ok = max(fp_ok, key=lambda k: fp_ok[k]) if fp_ok else None
        pooled_i = pooled_detection(det_impact) if det_impact else None
        lat = [d["latency_s"] for d in det_impact if d.get("latency_s") is not None]
        # every detected attack window's delay, pooled over the runs
        windows = [x for d in det_impact for x in d.get("latencies_s", [])]
        out[strat] = {
            "runs": len(mine),
            "collisions": len(collisions),
            "collision_runs": collisions[:20],
            "collisions_behind_leaders_beyond_the_road_limit": len(beyond),
            "runs_below_055_worse_than_benign_cacc": len(below_worse),
            "max_excess_below_055_pct": max(below_worse) if below_worse else 0.0,
            "max_abs_diff_above_075_pct": max(above_off) if above_off else None,
            "runs_above_075_off_by_more_than_2pts": sum(x > 2.0 for x in above_off),
            "attacked_runs_above_075_own_benign_plus_2pts": sum(x > 2.0 for x in above_own),
            "benign_false_positive_pct": pooled_b["false_positive_pct"] if pooled_b else None,
            "benign_false_positive_max_pct": cell_fp[worst_cell] if worst_cell else None,
            "benign_false_positive_max_cell": worst_cell,
            "benign_cells_above_1pct": sum(v > 1.0 for v in cell_fp.values()),
            "benign_false_positive_max_consistent_pct": fp_ok[worst_ok] if worst_ok else None,
            "benign_false_positive_max_consistent_cell": worst_ok,
            "benign_cells_above_1pct_consistent": sum(v > 1.0 for v in fp_ok.values()),
            "benign_cells_consistent": len(fp_ok),
            "benign_cells": len(cell_fp),
            "impactful_recall": pooled_i["recall"] if pooled_i else None,
            "impactful_precision": pooled_i["precision"] if pooled_i else None,
            "impactful_runs": len(det_impact),
            "mean_latency_s": sum(lat) / len(lat) if lat else None,
            "median_latency_s": float(np.median(windows)) if windows else None,
            "p95_latency_s": float(np.percentile(windows, 95)) if windows else None,
            "detected_windows": len(windows),
        }
    return out


def resolve_suites(spec: str | None) -> list[tuple[str, Campaign]]:
    """``None`` for every built-in suite, else a file path or ``builtin:NAME`` list."""
    from raccon.attacks.spec import load_campaign

    if spec is None:
        return [(name, builtin_campaign(name)) for name in SUITES]
    out = []
    for item in spec.split(","):
        item = item.strip()
        if item.startswith("builtin:"):
            name = item.split(":", 1)[1]
            out.append((name, builtin_campaign(name)))
        else:
            out.append((Path(item).stem, load_campaign(item)))
    return out
