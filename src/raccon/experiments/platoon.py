"""Beyond the paper: a string of five, the attacker on the first follower's link.

The paper defends one ego behind one leader. Here the leader heads four followers; the
attacker forges the messages the first follower (the ego) receives, and the vehicles behind
it hear only the genuine messages of the vehicle ahead of them. Each strategy drives either
the ego alone (``strategy_drives = "ego"``: the others run naive CACC on their true speed,
as the world's non-ego followers always do) or every follower (``"all"``: each on its own
radar, noisy speed, messages and detector; the naive-CACC baseline drives every follower
this way too). The questions: does anyone collide, does an attack on one link spread down
the string (string stability: the last follower's speed-error RMS over the first's,
``string_gain``, beside the same drives without the attack), and do the detectors behind
the ego take its legitimate reactions for attacks (their time in mitigation)?
"""

from __future__ import annotations

from typing import Any

import numpy as np
from matplotlib.figure import Figure

from raccon.attacks.spec import builtin_campaign
from raccon.evaluation.campaign import summarize_batch
from raccon.experiments.base import ExperimentContext, ExperimentResult, ResultTable
from raccon.world.simulation import Scenario, simulate

PLATOON_SIZE = 5
#: (label, strategy, the followers it drives)
CONFIGS = (("naive_cacc", "naive_cacc", "all"), ("degrade_acc, every follower",
                                                   "degrade_acc", "all"),
           ("raccon, ego only", "raccon", "ego"), ("raccon, every follower", "raccon", "all"))


def _median(xs: list[float]) -> float | None:
    return float(np.median(xs)) if xs else None


def platoon_rows(runs: list[dict[str, Any]], label: str, lag: float) -> dict[str, Any]:
    """One table row: the runs of one strategy at one lag (benign runs included)."""
    attacked = [r for r in runs if r["attack"] != "benign"]
    benign = [r for r in runs if r["attack"] == "benign"]
    alive = [r for r in runs if not r["collision"]]

    def worst(r: dict[str, Any], key: str, pick: Any) -> float | None:
        xs = [x for x in r["string"][key] if x is not None]
        return pick(xs) if xs else None

    below = [w for r in attacked if (w := worst(r, "below_0.55_pct", max)) is not None]
    above = [w for r in attacked if (w := worst(r, "above_0.75_pct", max)) is not None]
    above_b = [w for r in benign if (w := worst(r, "above_0.75_pct", max)) is not None]
    lowest = [w for r in alive if (w := worst(r, "thw_min_s", min)) is not None]
    gains = [r["string_gain"] for r in attacked if r["string_gain"] is not None]
    gains_b = [r["string_gain"] for r in benign if r["string_gain"] is not None]

    def behind(group: list[dict[str, Any]]) -> float | None:  # followers 2.. in mitigation
        xs = [x for r in group if "followers" in r for x in r["followers"]["mitigation_pct"][1:]]
        return _median(xs)

    return {
        "lag_s": lag, "strategy": label, "runs": len(runs),
        "collisions": sum(bool(r["collision"]) for r in runs),
        "collided_vehicles": sorted({int(r["collision_vehicle"]) for r in runs
                                     if r["collision"]}),
        "ego_below_0.55_pct_mean": float(np.mean([r["thw"]["below_pct"] for r in attacked])),
        "worst_follower_below_0.55_pct_max": max(below) if below else None,
        "lowest_follower_thw_s": min(lowest) if lowest else None,
        "worst_follower_above_0.75_pct_mean": float(np.mean(above)) if above else None,
        "benign_worst_follower_above_0.75_pct_mean": (float(np.mean(above_b)) if above_b
                                                      else None),
        "string_gain_median": _median(gains),
        "string_gain_max": max(gains) if gains else None,
        # the leader's own manoeuvres spread too: the same drives without the attack
        "benign_string_gain_median": _median(gains_b),
        "followers_behind_mitigation_pct_benign": behind(benign),
        "followers_behind_mitigation_pct_attacked": behind(attacked),
    }


def run_platoon(ctx: ExperimentContext, lags: tuple[float, ...] = (0.3, 0.6)
                ) -> ExperimentResult:
    """The paper-collision attacks on the first follower's link of a string of five."""
    from raccon.onboard.bundle import load_bundle
    from raccon.onboard.strategy import RacconFactory
    from raccon.world.executor import shards
    from raccon.world.strategies import StrategySpec

    bundle = load_bundle(ctx.model_dir)
    camp = builtin_campaign("paper-collision")
    envs = ctx.envs[: 2 if ctx.quick else len(ctx.envs)]
    scen = [Scenario(e, a, ctx.seed) for e in envs for a in [None, *camp.attacks]]
    rows: list[dict[str, Any]] = []
    profiles: dict[tuple[float, str], list[float]] = {}
    cases = [(lag, label, drives, StrategySpec(strategy) if strategy == "naive_cacc"
              else RacconFactory(bundle, mode=strategy))
             for lag in lags for label, strategy, drives in CONFIGS]
    tasks = [(ctx.world.with_lag(lag).model_copy(update={
        "platoon_size": PLATOON_SIZE, "ego_index": 1, "strategy_drives": drives}), make)
        for lag, _, drives, make in cases]
    with shards(ctx.workers) as pool:
        results = pool.each(_drive_string, tasks, scen, ctx.minutes * 60.0,
                            progress=ctx.report)
    for (lag, label, _, _), runs in zip(cases, results, strict=True):
        rows.append(platoon_rows(runs, label, lag))
        per = [r["string"]["speed_error_rms_mps"] for r in runs
               if r["attack"] != "benign" and not r["collision"]]
        if per:
            profiles[(lag, label)] = list(np.median(np.array(per), axis=0))
    fig = Figure(figsize=(9, 3.6), dpi=90)
    axes = fig.subplots(1, len(lags), squeeze=False)[0]
    for ax, lag in zip(axes, lags, strict=True):
        for label, _, _ in CONFIGS:
            prof = profiles.get((lag, label))
            if prof is not None:
                ax.plot(range(1, len(prof) + 1), prof, "o-", label=label)
        ax.set_xticks(range(1, PLATOON_SIZE))
        ax.set_xlabel("follower (1 = the attacked ego)")
        ax.set_ylabel("speed error RMS (m/s), median")
        ax.set_title(f"lag {lag:g} s (runs without collision)", fontsize=9)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle("Attacks on the first follower's link: do they spread down the string?",
                 fontsize=10)
    fig.tight_layout()
    path = ctx.out_dir / "platoon.png"
    fig.savefig(path)
    n = len(scen)
    from raccon.data.dataset import load_manifest

    behind = [w for w in load_manifest(ctx.data_dir).get("worlds") or []
              if w["world"].get("ego_index") not in (None, 1)]
    note = ("" if behind else " The bundle here was trained behind leaders only: the "
            "detectors behind the ego meet a CACC car ahead for the first time, and their "
            "time in mitigation shows it; `raccon data build`'s default mix now also drives "
            "behind CACC followers.")
    return ExperimentResult(
        "platoon", "A string of five under attack (beyond the paper)",
        f"The leader and four followers in {len(envs)} environment(s); the "
        f"{len(camp.attacks)} paper-collision attacks (and a benign run) forge what the "
        f"first follower receives; {n} drives of {ctx.minutes:g} min per strategy and lag. "
        "`string_gain` is the last follower's speed-error RMS over the first's over the "
        "whole drive (above 1: disturbances grow down the string; the leader's own "
        "manoeuvres count too, so compare with `benign_string_gain_median`, the same drives "
        "without the attack). Every follower runs on its own noisy sensors in every row "
        "(naive CACC too); the mitigation columns are the median time the followers behind "
        "the ego spent in mitigation, where they run a detector." + note,
        [ResultTable("platoon", "Strings of five: collisions, headways, string gain", rows,
                     "the paper has one ego behind one leader")],
        [path])


def _drive_string(task: tuple[Any, Any], scen: list[Scenario], duration_s: float
                  ) -> list[dict[str, Any]]:
    """One (world, strategy factory) over the scenarios: a worker's task."""
    world, make = task
    return summarize_batch(simulate(scen, make(), world, duration_s))
