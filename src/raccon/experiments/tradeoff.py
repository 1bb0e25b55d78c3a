"""Beyond the paper: what RACCON's detection threshold trades (recall, latency, efficiency).

The Comparator's per-environment thresholds are calibrated for 0.5 % benign false positives
on the data set's training and validation rows. Scaling them all by one factor moves along
the detector's operating curve: lower thresholds catch more attacks sooner, and raise more
false alarms, each of which costs time in mitigation. This experiment drives the same suites
with RACCON at several scales (everything else, the Message Checker included, as in the
bundle) and reports, per scale: benign false positives (pooled and the worst environment),
recall on impactful attacks, detection latency, collisions, and the efficiency goals (time
above 0.75 s within 2 points of benign CACC; not more than 2 points above naive CACC under
the same attack; not more than 2 points above RACCON's own benign run of the same drive).
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from matplotlib.figure import Figure

from raccon.evaluation.evaluate import _drive, evaluate, resolve_suites
from raccon.experiments.base import ExperimentContext, ExperimentResult, ResultTable
from raccon.world.strategies import Strategy, StrategySpec

SUITES = ("builtin:paper-collision,builtin:paper-efficiency,builtin:paper-random-dp,"
          "builtin:paper-nday,builtin:closed-loop")
SCALES = (0.5, 0.75, 1.0, 1.5, 2.0, 3.0)
QUICK_SCALES = (0.5, 1.0, 2.0)


@dataclass(frozen=True, eq=False)
class ScaledRaccon:
    """A factory of RACCON whose Comparator thresholds are the bundle's times ``scale``,
    adapting on board as the bundle's (it pickles, for worker processes): the noise scale
    multiplies the scaled threshold, the manoeuvre allowance is added unscaled."""

    bundle: Any
    scale: float

    def __call__(self) -> Strategy:
        from raccon.onboard.strategy import RacconStrategy

        name = self.bundle.default_predictor
        thresholds = {e: self.scale * t for e, t in self.bundle.thresholds(name).items()}
        st = RacconStrategy(self.bundle,
                            make_runtime=functools.partial(_scaled_runtime, thresholds))
        st.name = f"raccon@x{self.scale:g}"  # evaluate refuses two factories of one name
        return st


def _scaled_runtime(thresholds: dict[str, float], bundle: Any, collector: Any) -> Any:
    from raccon.onboard.comparator import Comparator
    from raccon.onboard.runtime import OnboardRuntime

    rt = OnboardRuntime.from_bundle(bundle, collector=collector)
    # the scaled thresholds adapt as the bundle's do (the noise scale, the manoeuvre allowance)
    rt.comparator = Comparator.from_thresholds(thresholds, bundle.persistence_steps,
                                               bundle.adaptive(bundle.default_predictor))
    return rt


def efficiency(runs: list[dict[str, Any]], strategy: str) -> dict[str, Any]:
    """The efficiency goals of ``strategy``'s attacked runs, each against the same drive's
    benign CACC, naive CACC under the same attack, and the strategy's own benign run."""
    by = {(r["strategy"], _drive(r), r["attack"]): r for r in runs}
    n = within = worse_naive = worse_own = 0
    for r in runs:
        if r["strategy"] != strategy or r["attack"] == "benign":
            continue
        key = _drive(r)
        above = r["thw"]["above_pct"]
        cacc = by.get(("naive_cacc", key, "benign"))
        naive = by.get(("naive_cacc", key, r["attack"]))
        own = by.get((strategy, key, "benign"))
        if above is None or cacc is None or cacc["thw"]["above_pct"] is None:
            continue
        n += 1
        within += int(abs(above - cacc["thw"]["above_pct"]) <= 2.0)
        if naive is not None and naive["thw"]["above_pct"] is not None:
            worse_naive += int(above > naive["thw"]["above_pct"] + 2.0)
        if own is not None and own["thw"]["above_pct"] is not None:
            worse_own += int(above > own["thw"]["above_pct"] + 2.0)
    return {"attacked_runs": n,
            "within_2pts_of_benign_cacc_pct": 100.0 * within / n if n else None,
            "worse_than_naive_by_2pts": worse_naive,
            "worse_than_own_benign_by_2pts": worse_own}


def run_tradeoff(ctx: ExperimentContext, scales: Sequence[float] | None = None
                 ) -> ExperimentResult:
    """RACCON at several Comparator threshold scales over the paper's suites and the
    closed-loop suite."""
    from raccon.onboard.bundle import load_bundle
    scales = tuple(scales or (QUICK_SCALES if ctx.quick else SCALES))
    bundle = load_bundle(ctx.model_dir)
    envs = ctx.envs[: 2 if ctx.quick else len(ctx.envs)]
    factories: list[Callable[[], Strategy]] = [StrategySpec("naive_cacc")]
    factories += [ScaledRaccon(bundle, s) for s in scales]
    result = evaluate(bundle, resolve_suites(SUITES), envs, seeds=[ctx.seed], world=ctx.world,
                      duration_s=ctx.minutes * 60.0, out_dir=None, examples=False,
                      strategies=factories, progress=ctx.report, workers=ctx.workers)
    rows: list[dict[str, Any]] = []
    for s in scales:
        name = f"raccon@x{s:g}"
        g = result["goals"][name]
        rows.append({
            "threshold_scale": s, "runs": g["runs"], "collisions": g["collisions"],
            "benign_fp_pct": g["benign_false_positive_pct"],
            "benign_fp_max_pct": g["benign_false_positive_max_pct"],
            "impactful_recall": g["impactful_recall"],
            "latency_median_s": g["median_latency_s"], "latency_p95_s": g["p95_latency_s"],
            **efficiency(result["runs"], name),
        })
    path = ctx.out_dir / "tradeoff.png"
    _figure(rows, path)
    return ExperimentResult(
        "tradeoff", "What the detection threshold trades (beyond the paper)",
        f"RACCON with every Comparator threshold scaled by {', '.join(f'{s:g}' for s in scales)}"
        f" (1 is the bundle's), over the paper's four suites and the closed-loop suite in "
        f"{len(envs)} environment(s), {ctx.minutes:g}-minute drives. Recall is on impactful "
        "attacks (delivery prevention apart); the efficiency columns count attacked runs.",
        [ResultTable("tradeoff", "Threshold scale: false positives, recall, latency, "
                     "efficiency", rows, "the paper reports one operating point")],
        [path])


def _figure(rows: list[dict[str, Any]], path: Any) -> None:
    fig = Figure(figsize=(11, 3.6), dpi=90)
    axes = fig.subplots(1, 3)
    recall = [r["impactful_recall"] for r in rows]
    panels = (("benign_fp_pct", "benign false positives (% of messages)"),
              ("latency_p95_s", "detection latency, 95th percentile (s)"),
              ("within_2pts_of_benign_cacc_pct",
               "attacked runs within 2 pts of benign CACC (%)"))
    for ax, (key, label) in zip(axes, panels, strict=True):
        ys = [r[key] for r in rows]
        pts = [(x, y, r["threshold_scale"]) for x, y, r in zip(recall, ys, rows, strict=True)
               if x is not None and y is not None]
        if pts:
            ax.plot([p[0] for p in pts], [p[1] for p in pts], "o-")
            for x, y, s in pts:
                ax.annotate(f"x{s:g}", (x, y), fontsize=7, xytext=(3, 3),
                            textcoords="offset points")
        ax.set_xlabel("recall on impactful attacks")
        ax.set_ylabel(label, fontsize=8)
        ax.grid(alpha=0.3)
    fig.suptitle("RACCON's threshold scale: recall against false positives, latency and "
                 "efficiency", fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
