"""Closed-loop experiments: data validation (VI), attack impact (VIII), resiliency (X).

Each wraps a library call that also stands alone (``raccon data validate``, ``raccon
simulate``, ``raccon evaluate``), adding the tables and figures of the paper's sections.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from matplotlib.figure import Figure

from raccon.attacks.spec import Campaign, builtin_campaign
from raccon.evaluation.campaign import run_campaign
from raccon.evaluation.evaluate import evaluate, goals, resolve_suites
from raccon.evaluation.scoring import pooled_detection
from raccon.evaluation.tables import (
    Table,
    render_markdown,
    resiliency_table,
    strategy_columns,
)
from raccon.experiments.base import ExperimentContext, ExperimentResult, ResultTable
from raccon.world.config import VehicleConfig

WHY_LOOP = ("our physical closed loop (CACC law, first-order actuator lag, noisy radar, "
            "message-level V2V) behind our leader generator, not the paper's RDS1000 "
            "simulator: small biases move the CACC equilibrium gap by only K_a b / K_g")


def run_validation(ctx: ExperimentContext) -> ExperimentResult:
    """Section VI: synthetic leaders against the real recorded leaders.

    The real leaders come from ``ctx.real_dir`` (the full sets) or, without one, from the
    subset packaged in ``raccon/data/real`` (lossless, so the same statistics); the summary
    names the source.
    """
    res = ExperimentResult("validation", "Data validation (section VI)", "")
    from raccon.data.validation import run_validation as validate

    envs = ctx.envs
    # full-length drives even in quick mode: hard braking is rare, short drives misstate it
    # (the whole experiment takes a few seconds)
    path = validate(ctx.real_dir, ctx.out_dir, envs=envs, minutes=15.0, seed=0)
    import json

    data = json.loads((ctx.out_dir / "validation.json").read_text())
    rows: list[dict[str, Any]] = []
    for regime, block in data.get("regimes", {}).items():
        syn, real = block.get("synthetic", {}), block.get("real", {})
        for key in ("accel_std_mps2", "abs_jerk_p99_mps3", "psd_centroid_hz", "stop_frac"):
            if key in syn and key in real:
                rows.append({"regime": regime, "statistic": key, "synthetic": syn[key],
                             "real": real[key]})
        ks = block.get("ks", {})
        for key, val in ks.items():
            rows.append({"regime": regime, "statistic": f"KS {key}", "synthetic": val,
                         "real": None})
    res.tables.append(ResultTable("validation", "Generator vs real leaders", rows,
                                  "the paper compares with a public data set it does not name "
                                  "numerically; we compare with CARMA and NGSIM I-80"))
    res.figures = sorted(ctx.out_dir.glob("validation_*.png"))
    source = data.get("real_source") or (str(ctx.real_dir) if ctx.real_dir else "?")
    res.summary = (f"Leaders from the generator in {len(envs)} environments against the real "
                   f"CARMA and NGSIM I-80 leaders, read from {source}.")
    res.links.append(("full data validation report", path))
    res.extra["real_source"] = source
    return res


def run_impact(ctx: ExperimentContext) -> ExperimentResult:
    """Section VIII: the 12 attack instances under naive CACC, impact on THW."""
    camp = builtin_campaign("paper-impact")
    out = run_campaign(camp, ctx.envs, "naive_cacc", seeds=[ctx.seed], world=ctx.world,
                       duration_s=ctx.minutes * 60.0, out_dir=None, traces=False,
                       workers=ctx.workers)
    runs = out["runs"]
    benign = {r["env"]: r for r in runs if r["attack"] == "benign"}
    rows: list[dict[str, Any]] = []
    for a in camp.attacks:
        mine = [r for r in runs if r["attack"] == a.name]
        d_min = [r["thw"]["min_s"] - benign[r["env"]]["thw"]["min_s"] for r in mine
                 if r["thw"]["min_s"] is not None and benign[r["env"]]["thw"]["min_s"]]
        rows.append({
            "attack": a.name, "impact": a.derived_impact, "frequency": a.frequency,
            "mean_below_pct": float(np.mean([r["thw"]["below_pct"] for r in mine])),
            "mean_band_pct": float(np.mean([r["thw"]["band_pct"] for r in mine])),
            "mean_above_pct": float(np.mean([r["thw"]["above_pct"] for r in mine])),
            "benign_above_pct": float(np.mean([benign[r["env"]]["thw"]["above_pct"]
                                               for r in mine])),
            "mean_min_thw_change_s": float(np.mean(d_min)) if d_min else None,
            "collisions": sum(r["collision"] for r in mine),
        })
    fig = Figure(figsize=(10, 5), dpi=90)
    ax = fig.subplots()
    x = np.arange(len(rows))
    ax.bar(x - 0.2, [r["mean_below_pct"] for r in rows], 0.4, label="time THW < 0.55 s")
    ax.bar(x + 0.2, [r["mean_above_pct"] - r["benign_above_pct"] for r in rows], 0.4,
           label="extra time THW > 0.75 s vs benign")
    ax.set_xticks(x, [r["attack"] for r in rows], rotation=60, ha="right", fontsize=7)
    ax.set_ylabel("% of driving time")
    ax.set_title(f"Impact of the 12 attack instances under naive CACC ({len(ctx.envs)} envs)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    path = ctx.out_dir / "impact.png"
    fig.savefig(path)
    figures = [path] + _impact_traces(ctx, camp)
    res = ExperimentResult(
        "impact", "Attack impact analysis (section VIII)",
        "The paper's 12 attack instances under naive CACC: time in the THW bands and the "
        "change of the minimum THW against the benign run of the same environment and seed.",
        [ResultTable("impact", "Impact of the 12 attack instances under naive CACC", rows,
                     "the paper shows these as figures without numbers; " + WHY_LOOP)],
        figures)
    return res


def _impact_traces(ctx: ExperimentContext, camp: Any) -> list[Any]:
    """The paper's four impact figures: THW over time, three attacks each, naive CACC."""
    from raccon.world.simulation import Scenario, simulate
    from raccon.world.strategies import make_strategy

    env = ctx.envs[0]
    attacks = list(camp.attacks)
    scen = [Scenario(env, None, ctx.seed)] + [Scenario(env, a, ctx.seed) for a in attacks]
    res = simulate(scen, make_strategy("naive_cacc"), ctx.world, ctx.minutes * 60.0,
                   record_traces=True)
    from raccon.world import layout as lay

    base = res.trace(0)
    paths = []
    groups = ("continuous", "cluster", "discrete", "random and delivery prevention")
    for g, name in enumerate(groups):
        fig = Figure(figsize=(8, 3.2), dpi=90)
        ax = fig.subplots()
        ax.plot(base[:, lay.T_T], base[:, lay.T_THW], color="k", lw=0.8, label="benign")
        for i in range(3 * g, min(3 * g + 3, len(attacks))):
            tr = res.trace(i + 1)
            ax.plot(tr[:, lay.T_T], tr[:, lay.T_THW], lw=0.9, label=attacks[i].name)
        ax.axhline(0.55, color="gray", ls="--", lw=0.7)
        ax.axhline(0.75, color="gray", ls=":", lw=0.7)
        ax.set_ylim(0, 2.0)
        ax.set_xlabel("time (s)")
        ax.set_ylabel("THW (s)")
        ax.set_title(f"Impact under naive CACC, {name} attacks ({env.name})", fontsize=9)
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        p = ctx.out_dir / f"impact-{g + 1}.png"
        fig.savefig(p)
        paths.append(p)
    return paths


def _table_rows(table: Table) -> list[dict[str, Any]]:
    return [dict(r) for r in table.records]


def nday_table(runs: list[dict[str, Any]], suites: list[tuple[str, Campaign]]) -> ResultTable:
    """Section X-C: each N-day attack with the mechanism that realises it, per strategy."""
    camp = dict(suites)["paper-nday"]
    specs = {a.name: a for a in camp.attacks}
    nday = [r for r in runs if r["suite"] == "paper-nday"]
    rows: list[dict[str, Any]] = []
    for name, spec in [("benign", None), *specs.items()]:
        for strategy in dict.fromkeys(r["strategy"] for r in nday):
            mine = [r for r in nday if r["attack"] == name and r["strategy"] == strategy]
            if not mine:
                continue
            mins = [r["thw"]["min_s"] for r in mine if r["thw"]["min_s"] is not None]
            det = pooled_detection([r["detection"] for r in mine if "detection" in r])
            rows.append({
                "attack": name,
                "mechanism": spec.mechanism.kind if spec is not None else "none",
                "operation": spec.operation if spec is not None else "none",
                "strategy": strategy, "runs": len(mine),
                "collisions": sum(bool(r["collision"]) for r in mine),
                "min_thw_s": min(mins) if mins else None,
                "mean_below_0.55_pct": float(np.mean([r["thw"]["below_pct"] for r in mine])),
                "mean_above_0.75_pct": float(np.mean([r["thw"]["above_pct"] for r in mine])),
                "recall": det["recall"] if det["n_runs"] else None,
            })
    mechanisms = sorted({s.mechanism.kind for s in specs.values()})
    return ResultTable(
        "nday", f"N-day attacks by mechanism ({', '.join(mechanisms)})", rows,
        "the paper runs MITM, jamming and flooding (section X-C, shown as figures only); we add "
        "one instance of each other mechanism of its Table I (masquerade, replay, "
        "misdirection) and give the numbers")


def run_resiliency(ctx: ExperimentContext, lags: tuple[float, ...] | None = None,
                   seeds: int | None = None) -> ExperimentResult:
    """Section X: Tables V-VII and the N-day attacks over seeds, then across actuator lags."""
    n_seeds = seeds if seeds is not None else (2 if ctx.quick else 3)
    suites = resolve_suites("builtin:paper-collision,builtin:paper-efficiency,"
                            "builtin:paper-random-dp,builtin:paper-nday")
    result = evaluate(ctx.model_dir, suites, ctx.envs,
                      seeds=list(range(ctx.seed, ctx.seed + n_seeds)), world=ctx.world,
                      duration_s=ctx.minutes * 60.0, out_dir=ctx.out_dir / "evaluate",
                      progress=lambda f: ctx.report(0.6 * f), examples=True,
                      paper_design=True, workers=ctx.workers)
    res = ExperimentResult(
        "resiliency", "Resiliency (section X)",
        f"The paper's design (`raccon_paper`: its Predictor, Comparator and Mitigator, "
        f"without v2's additions; it keeps the deviations the paper's text needs to run, "
        f"such as the radar Kalman filter and the smooth ACC fallback), degrade-to-ACC and "
        f"naive CACC, each beside the paper's numbers, and RACCON v2 (`raccon`: the present "
        f"defence, with the Message Checker, the stopping guard and its own lag identified "
        f"on board) beside them, over {n_seeds} seeds per environment (spread shown as "
        f"[min-max]); then the headline numbers across actuator lags.")
    paper = ctx.paper_tables
    for suite, tid in (("paper-collision", "V"), ("paper-efficiency", "VI"),
                       ("paper-random-dp", "VII")):
        runs = [r for r in result["runs"] if r["suite"] == suite]
        if paper is not None and runs:
            t = resiliency_table(runs, tid, paper, strategies=strategy_columns(runs))
            res.tables.append(ResultTable(f"table-{tid}", t.title, _table_rows(t), WHY_LOOP,
                                          markdown=render_markdown(t)))
    res.tables.append(nday_table(result["runs"], suites))
    res.tables.append(ResultTable("goals", "Goals (all four suites)",
                                  [{"strategy": s, **{k: v for k, v in g.items()
                                                      if k != "collision_runs"}}
                                   for s, g in result["goals"].items()]))
    res.figures = sorted((ctx.out_dir / "evaluate" / "figures").glob("*.png"))
    res.links.append(("full evaluation report (every suite, run and detection score)",
                      ctx.out_dir / "evaluate" / "report.md"))
    lags = lags or ((0.1, 0.3, 0.6) if ctx.quick else (0.1, 0.2, 0.3, 0.4, 0.5, 0.6))
    rows = []
    envs = ctx.envs[: 2 if ctx.quick else len(ctx.envs)]
    lag_suite = resolve_suites("builtin:paper-collision")
    names = {e.name for e in envs}
    for i, lag in enumerate(lags):
        if lag == ctx.world.vehicle.lag_s:  # the world above: its drives of that suite,
            # environments and seed are these (a run does not depend on who shared its
            # batch; the one exception, a batch whose every row collided, stops early and
            # scores detection over its own steps, cannot arise: each batch holds benign runs)
            lag_runs = [x for x in result["runs"] if x["suite"] == lag_suite[0][0]
                        and x["seed"] == ctx.seed and x["env"] in names]
            r: dict[str, Any] = {"runs": lag_runs, "goals": goals(lag_runs)}
        else:
            world = ctx.world.model_copy(update={"vehicle": VehicleConfig(
                **{**ctx.world.vehicle.model_dump(), "lag_s": lag})})
            r = evaluate(ctx.model_dir, lag_suite, envs, seeds=[ctx.seed], world=world,
                         duration_s=ctx.minutes * 60.0, out_dir=None, examples=False,
                         paper_design=True, workers=ctx.workers)
        naive = [x for x in r["runs"] if x["strategy"] == "naive_cacc" and x["attack"] != "benign"]
        for s, g in r["goals"].items():
            rows.append({"lag_s": lag, "strategy": s, "collisions": g["collisions"],
                         "benign_fp_pct": g["benign_false_positive_pct"],
                         "impactful_recall": g["impactful_recall"],
                         "naive_cacc_collisions": sum(x["collision"] for x in naive)})
        ctx.report(0.6 + 0.4 * (i + 1) / len(lags))
    res.tables.append(ResultTable("lags", "Headline numbers across actuator lags "
                                  "(paper-collision suite)", rows,
                                  "the paper does not vary the actuator lag"))
    fig = Figure(figsize=(7, 4), dpi=90)
    ax = fig.subplots()
    for s in sorted({r["strategy"] for r in rows}):
        xs = [r["lag_s"] for r in rows if r["strategy"] == s]
        ax.plot(xs, [r["collisions"] for r in rows if r["strategy"] == s], "o-", label=s)
    ax.plot(list(lags), [next(r["naive_cacc_collisions"] for r in rows if r["lag_s"] == lag)
                         for lag in lags], "k--", label="naive_cacc")
    ax.set_xlabel("actuator lag (s)")
    ax.set_ylabel("collisions")
    ax.set_title("Collisions across actuator lags (paper-collision suite)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    path = ctx.out_dir / "lags.png"
    fig.savefig(path)
    res.figures.append(path)
    return res
