"""What ``raccon redteam`` writes: ``search.parquet`` (every evaluated attack), ``worst.yaml``
(the worst attack found per defence and environment, a campaign that ``raccon simulate`` and
``raccon evaluate`` replay), figures (best score against evaluations, search beside random; the
worst drive of each defence) and ``report.md`` with one table per defence.

Each defence's worst attacks are driven again (one batch per defence, one row per environment,
with traces): the report says whether each replay gave the same score, bit for bit.
"""

from __future__ import annotations

import json
import shlex
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from matplotlib.figure import Figure

from raccon.attacks.spec import AttackSpec, parse_campaign
from raccon.redteam.search import DETECTION_GRACE_S, METHODS, RedTeamConfig, outcomes
from raccon.reports.graphics import plot_run
from raccon.reports.markdown import figure_markdown, markdown_to_html
from raccon.world.simulation import Scenario, simulate

HARM_TOLERANCE = 0.01
"""Harm differences below this (a hundredth of a second of headway) count as none: an attack
"did harm" and the search "beat" sampling only by more."""


def best_rows(rows: list[dict[str, Any]]) -> dict[tuple[str, str, str], dict[str, Any]]:
    """(defence, env, method) -> the row of the highest score (the earliest among equals)."""
    best: dict[tuple[str, str, str], dict[str, Any]] = {}
    for r in rows:
        key = (r["defence"], r["env"], r["method"])
        if key not in best or r["score"] > best[key]["score"]:
            best[key] = r
    return best


def worst_per_env(rows: list[dict[str, Any]]) -> dict[tuple[str, str], dict[str, Any]]:
    """(defence, env) -> the worst attack either method found."""
    out: dict[tuple[str, str], dict[str, Any]] = {}
    for (d, e, _), r in sorted(best_rows(rows).items()):
        if (d, e) not in out or r["score"] > out[(d, e)]["score"]:
            out[(d, e)] = r
    return out


def write_parquet(rows: list[dict[str, Any]], cfg: RedTeamConfig, path: Path) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    lag = cfg.world.vehicle.lag_s
    table = pa.Table.from_pylist([{**r, "objective": cfg.objective, "stealth": cfg.stealth,
                                   "lag_s": lag, "seed": cfg.seed,
                                   "detection_grace_s": DETECTION_GRACE_S,
                                   "duration_s": cfg.duration_s, "optimizer": cfg.optimizer
                                   if r["method"] == "search" else "RandomSearch"}
                                  for r in rows])
    pq.write_table(table, path)


def replay_command(cfg: RedTeamConfig, defence: str, env: str, campaign: Path,
                   name: str) -> str:
    """The ``raccon simulate`` call that drives one worst attack (``name``) again."""
    base, _, pred = defence.partition("[")
    args = ["raccon", "simulate", "--env", env, "--attacks", str(campaign), "--only", name,
            "--strategy",
            base, *(["--predictor", pred.rstrip("]")] if pred else []),
            "--seed", str(cfg.seed), "--lag-s", f"{cfg.world.vehicle.lag_s:g}",
            "--minutes", f"{cfg.duration_s / 60.0:g}", "--out", "replay"]
    if cfg.model is not None and base not in ("naive_cacc", "acc"):
        args += ["--model", str(cfg.model)]
    return shlex.join(args)


def _label(r: dict[str, Any]) -> str:
    if r["collided"]:
        t = r.get("collision_time_s")
        return f"collision at {t:.1f} s" if t is not None else "collision"
    thw = r["thw_min_s"]
    return f"THW min {thw:.2f} s" if thw is not None else "never moving"


def _convergence(rows: list[dict[str, Any]], cfg: RedTeamConfig, path: Path) -> None:
    """Best score so far against evaluations, per defence and environment."""
    fig = Figure(figsize=(9, 3.2 * len(cfg.defences)), dpi=90)
    axes = fig.subplots(len(cfg.defences), 1, squeeze=False)[:, 0]
    for ax, defence in zip(axes, cfg.defences, strict=True):
        for i, env in enumerate(cfg.envs):
            for method, ls in zip(METHODS, ("-", "--"), strict=True):
                sel = sorted((r for r in rows if r["defence"] == defence
                              and r["env"] == env.name and r["method"] == method),
                             key=lambda r: r["index"])
                if not sel:
                    continue
                best = np.maximum.accumulate([r["score"] for r in sel])
                ax.plot(np.arange(1, len(best) + 1), best, ls=ls, lw=1.0, color=f"C{i}",
                        label=f"{env.name} {method}")
        ax.set_title(f"{defence}: best {cfg.objective} score"
                     f"{' (stealth)' if cfg.stealth else ''}", fontsize=9)
        ax.set_xlabel("attacks evaluated (per environment)")
        ax.set_ylabel("score")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6, ncol=2)
    fig.tight_layout()
    fig.savefig(path)


def write_outputs(result: dict[str, Any], out_dir: Path,
                  make_strategy: Callable[[str], Any]) -> dict[str, Any]:
    """Write every output of a red-team run to ``out_dir``; returns the summary (also
    ``summary.json``)."""
    cfg: RedTeamConfig = result["config"]
    rows: list[dict[str, Any]] = result["rows"]
    out_dir.mkdir(parents=True, exist_ok=True)
    write_parquet(rows, cfg, out_dir / "search.parquet")
    best = best_rows(rows)
    worst = worst_per_env(rows)
    specs = {key: AttackSpec.model_validate(json.loads(r["attack"])) for key, r in worst.items()}
    for key, spec in specs.items():  # worst.yaml says what each attack did, and where
        r = worst[key]
        specs[key] = spec.model_copy(update={"description": (
            f"worst {cfg.objective}{' stealth' if cfg.stealth else ''} attack found against "
            f"{key[0]} in {key[1]} ({r['method']}, seed {cfg.seed}, lag "
            f"{cfg.world.vehicle.lag_s:g} s, {cfg.duration_s:g} s drive): score "
            f"{r['score']:.3f}, {_label(r)}, flagged {r['flagged_pct']:.1f} % of the "
            "attack's steps (alarms up to 2 s late count)")})
    campaign = {"description": (
        f"raccon redteam: the worst {cfg.objective} attacks found"
        f"{' (stealth)' if cfg.stealth else ''}, budget {cfg.budget} per environment, "
        f"seed {cfg.seed}"),
        "attacks": [s.model_dump(mode="json", exclude_none=True) for s in specs.values()]}
    parse_campaign(campaign, "worst.yaml")  # what we write must load
    worst_path = out_dir / "worst.yaml"
    worst_path.write_text(yaml.safe_dump(campaign, sort_keys=False, width=100))
    # replay each defence's worst attacks, one environment per row, with traces and flags
    replay: dict[str, dict[str, bool]] = {}
    figures: dict[str, str] = {}
    for defence in cfg.defences:
        keys = [(defence, e.name) for e in cfg.envs]
        strat = make_strategy(defence)
        res = simulate([Scenario(e, specs[k], cfg.seed, cfg.lead)
                        for e, k in zip(cfg.envs, keys, strict=True)], strat, cfg.world,
                       cfg.duration_s, record_traces=True)
        outs = outcomes(res)
        replay[defence] = {k[1]: bool(o.score(cfg.objective, cfg.stealth) == worst[k]["score"])
                           for k, o in zip(keys, outs, strict=True)}
        b = max(range(len(keys)), key=lambda i: worst[keys[i]]["score"])
        flags = res.strategy_results.get("steps", {}).get("flag")
        decim = max(1, int(round(res.trace_dt_s / cfg.world.dt_s)))
        fl = None if flags is None else flags[::decim, b]
        k = keys[b]
        fig_path = out_dir / f"worst-{defence}.png"
        plot_run(res.trace(b), {"env": k[1], "attack": "worst found", "strategy": defence,
                                "seed": cfg.seed, "collision": worst[k]["collided"],
                                "collision_time_s": worst[k]["collision_time_s"]},
                 fig_path, flags=fl)
        figures[defence] = fig_path.name
    _convergence(rows, cfg, out_dir / "convergence.png")
    summary = _summary(result, best, worst, replay)
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=1, default=str))
    md = _markdown(result, summary, figures, worst_path, out_dir)
    (out_dir / "report.md").write_text(md)
    (out_dir / "report.html").write_text(markdown_to_html(md, "raccon redteam"))
    return summary


def _summary(result: dict[str, Any], best: dict[tuple[str, str, str], dict[str, Any]],
             worst: dict[tuple[str, str], dict[str, Any]],
             replay: dict[str, dict[str, bool]]) -> dict[str, Any]:
    cfg: RedTeamConfig = result["config"]
    out: dict[str, Any] = {"objective": cfg.objective, "stealth": cfg.stealth,
                           "budget": cfg.budget, "seed": cfg.seed,
                           "lag_s": cfg.world.vehicle.lag_s, "duration_s": cfg.duration_s,
                           "optimizer": cfg.optimizer, "population": cfg.population,
                           "defences": {}}
    for defence in cfg.defences:
        envs: dict[str, dict[str, Any]] = {}
        mine = [x for x in result["rows"] if x["defence"] == defence]
        for e in cfg.envs:
            s, r = best[(defence, e.name, "search")], best[(defence, e.name, "random")]
            ben = result["benign"][defence][e.name]
            b_harm = ben.harm(cfg.objective)
            here = [x for x in mine if x["env"] == e.name]
            gain_s, gain_r = s["harm"] - b_harm, r["harm"] - b_harm
            envs[e.name] = {
                "search": _brief(s), "random": _brief(r),
                # could any attack do harm beyond the benign drive's? (ACC ignores V2V: none)
                "harm_possible": bool(max(x["harm"] for x in here) > b_harm + HARM_TOLERANCE),
                "gain": float(s["score"] - r["score"]),
                # harm beyond the benign drive's, the search's over random sampling's
                "ratio": gain_s / gain_r if gain_r > 1e-9 else None,
                "benign": {"harm": b_harm, "thw_min_s": ben.thw_min_s,
                           "collided": ben.collided, "above_0.75_pct": ben.above_pct},
                "collisions": {m: sum(1 for x in here if x["method"] == m and x["collided"])
                               for m in METHODS},
                "replayed_exactly": replay[defence][e.name],
            }
        t = result["timing"][defence]
        n = len(cfg.envs) * cfg.budget  # attacks each method evaluated
        thw = [0.0 if x["collided"] else x["thw_min_s"] for x in mine
               if x["collided"] or x["thw_min_s"] is not None]
        out["defences"][defence] = {
            "envs": envs,
            # over every attack either method evaluated, not only the best-scored ones
            "collisions_found": sum(1 for e in cfg.envs
                                    if any(v for v in envs[e.name]["collisions"].values())),
            "undetected_collisions": sum(1 for x in mine if x["collided"]
                                         and x["flagged_pct"] == 0.0),
            "worst_thw_min_s": min(thw) if thw else None,
            # environments where the defence collides with no attack at all
            "benign_collisions": sum(1 for e in cfg.envs
                                     if result["benign"][defence][e.name].collided),
            "worst_above_0.75_pct": max(x["above_0.75_pct"] for x in mine),
            "harm_possible_envs": sum(1 for v in envs.values() if v["harm_possible"]),
            "search_beats_random_envs": sum(1 for v in envs.values()
                                            if v["harm_possible"]
                                            and v["gain"] > HARM_TOLERANCE),
            "attacks_per_s": {m: n / t[m] if t[m] > 0 else None for m in METHODS},
        }
    return out


def _brief(r: dict[str, Any]) -> dict[str, Any]:
    return {k: r[k] for k in ("name", "score", "harm", "collided", "collision_time_s",
                              "thw_min_s", "below_0.55_pct", "above_0.75_pct",
                              "flagged_pct", "index")}


def _f(x: Any, nd: int = 2) -> str:
    if x is None:
        return "-"
    if isinstance(x, bool):
        return "yes" if x else "no"
    return f"{x:.{nd}f}"


def _markdown(result: dict[str, Any], summary: dict[str, Any], figures: dict[str, str],
              worst_path: Path, out_dir: Path) -> str:
    cfg: RedTeamConfig = result["config"]
    lines = [
        f"# raccon redteam: the worst {cfg.objective} attacks found"
        f"{' (stealth)' if cfg.stealth else ''}", "",
        f"Budget {cfg.budget} drives per environment and method ({cfg.optimizer} search, "
        f"nevergrad RandomSearch baseline), populations of {cfg.population} driven as one "
        f"batch, seed {cfg.seed}, lag {cfg.world.vehicle.lag_s:g} s, drives of "
        f"{cfg.duration_s:g} s. Score: the harm"
        + (" less 10 x the share of the attack window's steps the defence flagged (an "
           "alarm up to 2 s after the window counts)" if cfg.stealth else "")
        + " (safety: 10 for a collision + 2 - min THW + 2 x share below 0.55 s; efficiency: "
        "10 x share of the time above 0.75 s or crawling). Gain: the search's best score "
        "less random sampling's; ratio: the search's harm beyond the benign drive's over "
        "random sampling's. Collisions, worst THW and worst time above 0.75 s count every "
        "evaluated attack. Every evaluated attack is in `search.parquet`; the worst per "
        "defence and environment in [`worst.yaml`](worst.yaml), which `raccon simulate` "
        "replays with the same seed, lag and drive length (the command below).", "",
    ]
    for defence in cfg.defences:
        d = summary["defences"][defence]
        aps = d["attacks_per_s"]
        lines += [
            f"## {defence}", "",
            f"Collisions found in {d['collisions_found']} of {len(cfg.envs)} environments "
            f"({d['undetected_collisions']} drives collided with no step flagged in the attack "
            f"window or the 2 s after it; the benign "
            f"drive itself collided in {d['benign_collisions']}); "
            f"worst minimum THW {_f(d['worst_thw_min_s'])} s; worst time above 0.75 s "
            f"{_f(d['worst_above_0.75_pct'], 1)} %. Some attack changed the outcome in "
            f"{d['harm_possible_envs']} of {len(cfg.envs)} environments; there, the search "
            f"beat random sampling in {d['search_beats_random_envs']}. Attacks "
            f"evaluated per second: search {_f(aps['search'], 1)}, random "
            f"{_f(aps['random'], 1)}.", "",
            "| environment | search score | search result | flagged % | random score | "
            "random result | gain | ratio | benign drive | replayed exactly |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for e in cfg.envs:
            v = d["envs"][e.name]
            s, r = v["search"], v["random"]
            lines.append(
                f"| {e.name} | {_f(s['score'])} | {_label(s)} | {_f(s['flagged_pct'], 1)} | "
                f"{_f(r['score'])} | {_label(r)} | {_f(v['gain'])} | {_f(v['ratio'])} | "
                f"{_label(v['benign'])} | {_f(v['replayed_exactly'])} |")
        worst_env = max(cfg.envs, key=lambda e: max(d["envs"][e.name]["search"]["score"],
                                                    d["envs"][e.name]["random"]["score"]))
        worst = worst_per_env(result["rows"])[(defence, worst_env.name)]  # as in worst.yaml
        lines += ["", "Replay the worst one:", "", "```",
                  replay_command(cfg, defence, worst_env.name, worst_path, worst["name"]),
                  "```", "",
                  figure_markdown(out_dir / figures[defence], out_dir,
                                  f"{defence}: the worst drive found (defence flags below)"),
                  ""]
    lines += [figure_markdown(out_dir / "convergence.png", out_dir,
                              "best score against attacks evaluated: search (solid) and random "
                              "(dashed)"), ""]
    return "\n".join(lines)
