"""Closed-loop results of the built-in suites, to compare two versions of the on-board code.

    python bench/onboard_equivalence.py dump --model DIR --out before.json
    python bench/onboard_equivalence.py compare before.json after.json

``dump`` drives RACCON (both predictors) and degrade-to-ACC through every built-in suite in
three environments (2-minute drives, seed 1) and records, per run, the summary metrics and a
hash of its whole recorded trace (gap, speeds, commanded acceleration, ...). ``compare``
lists every run whose result differs, with the largest metric difference, so a rebuild can
show that its behaviour is unchanged or explain each change.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

SUITES = ("paper-collision", "paper-efficiency", "paper-random-dp", "paper-nday",
          "paper-impact", "closed-loop")
ENVS = "highway-day-clear,suburban-night-rainy,city-day-snowy"
STRATEGIES = (("raccon", None), ("raccon", "paper"), ("degrade_acc", None))


def dump(model: Path, out: Path, minutes: float) -> None:
    from raccon.attacks.spec import builtin_campaign
    from raccon.evaluation.campaign import build_scenarios, summarize_batch
    from raccon.world.config import WorldConfig
    from raccon.world.environments import parse_env_list
    from raccon.world.layout import T_A_DES
    from raccon.world.simulation import simulate
    from raccon.world.strategies import make_strategy

    envs = parse_env_list(ENVS)
    world = WorldConfig()
    rows: dict[str, Any] = {}
    for suite in SUITES:
        scenarios = build_scenarios(builtin_campaign(suite), envs, [1], None)
        for mode, predictor in STRATEGIES:
            strat = make_strategy(mode, model=model, predictor=predictor)
            res = simulate(scenarios, strat, world, minutes * 60.0, record_traces=True)
            runs = summarize_batch(res)
            for b, (sc, run) in enumerate(zip(scenarios, runs, strict=True)):
                trace = np.ascontiguousarray(res.trace(b), dtype=np.float64)
                key = f"{suite}|{sc.env.name}|{sc.attack_name}|{strat.name}"
                rows[key] = {
                    **_flat(run),
                    "cmd_sha": hashlib.sha256(trace.tobytes()).hexdigest()[:16],
                    "cmd_mean": float(trace[:, T_A_DES].mean()),
                }
            print(f"{suite} {strat.name}: {len(scenarios)} runs", file=sys.stderr)
    out.write_text(json.dumps(rows, indent=1, sort_keys=True, default=float))


def _flat(d: Any, prefix: str = "") -> dict[str, float]:
    out: dict[str, float] = {}
    if isinstance(d, dict):
        for k, v in d.items():
            out.update(_flat(v, f"{prefix}{k}."))
    elif isinstance(d, bool | int | float) or d is None:
        out[prefix[:-1]] = float("nan") if d is None else float(d)
    return out


def compare(a_path: Path, b_path: Path) -> int:
    a, b = json.loads(a_path.read_text()), json.loads(b_path.read_text())
    same = changed = 0
    for key in sorted(set(a) | set(b)):
        if key not in a or key not in b:
            print(f"only in {'after' if key in b else 'before'}: {key}")
            changed += 1
            continue
        if a[key]["cmd_sha"] == b[key]["cmd_sha"]:
            same += 1
            continue
        changed += 1
        fa, fb = _flat(a[key]), _flat(b[key])
        diffs = sorted(((abs(fa[k] - fb[k]), k) for k in fa if k in fb and k != "cmd_sha"
                        and not (np.isnan(fa[k]) and np.isnan(fb[k]))), reverse=True)
        top = ", ".join(f"{k} {fa[k]:.4g}->{fb[k]:.4g}" for d, k in diffs[:3] if d > 0)
        print(f"differs: {key}: {top or 'commands differ, metrics equal'}")
    print(f"{same} runs identical step by step, {changed} differ")
    return 0


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    d = sub.add_parser("dump")
    d.add_argument("--model", type=Path, required=True)
    d.add_argument("--out", type=Path, required=True)
    d.add_argument("--minutes", type=float, default=2.0)
    c = sub.add_parser("compare")
    c.add_argument("before", type=Path)
    c.add_argument("after", type=Path)
    args = ap.parse_args()
    if args.cmd == "dump":
        dump(args.model, args.out, args.minutes)
    else:
        sys.exit(compare(args.before, args.after))
