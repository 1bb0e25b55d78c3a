"""Attacks evaluated per second by ``raccon redteam``: the search beside random search, RACCON
in the loop, five-minute drives, in the same run.

Both methods' populations share each generation's batch, so their simulation cost per drive is
the same; what differs is the optimiser's own cost (ask, decode, tell), which is timed apart.
Compilation is excluded (a warm-up generation first).

    python bench/redteam.py [--model DIR] [--budget N] [--envs LIST] [--minutes M]
                            [--workers 1,2]

Without ``--model`` it trains a quick bundle over the environments first (torch needed).
Prints each method's attacks per second and their ratio, and how long a budget of 2,000 drives
per method and environment would take at the run's overall rate (issue 12 asks for at most 10
minutes on 2 cores for 2,000 drives with RACCON in the loop). The same search runs once per
``--workers`` count (processes splitting each generation's batch; the first count is the
baseline): it prints each one's wall time, its speed-up over the baseline, and checks that
every count found the same rows.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from raccon.redteam.search import Defences, RedTeamConfig, run_redteam
from raccon.world.environments import parse_env_list
from raccon.world.executor import cores


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", type=Path)
    ap.add_argument("--budget", type=int, default=100, help="drives per env and method")
    ap.add_argument("--envs", default="highway-day-clear")
    ap.add_argument("--minutes", type=float, default=5.0)
    ap.add_argument("--population", type=int, default=50)
    ap.add_argument("--workers", default=f"1,{cores()}", help="comma-separated counts")
    args = ap.parse_args()
    counts = [int(w) for w in args.workers.split(",")]
    envs = tuple(parse_env_list(args.envs))
    with tempfile.TemporaryDirectory() as tmp:
        model = args.model
        if model is None:
            from raccon.data.dataset import build_dataset
            from raccon.training.train import train_bundle

            build_dataset(Path(tmp) / "ds", list(envs), minutes=2.0)
            model = train_bundle(Path(tmp) / "ds", Path(tmp) / "model", epochs=5)

        factory = Defences(model)
        warm = RedTeamConfig(defences=("raccon",), envs=envs[:1], budget=2, population=2,
                             duration_s=10.0, model=model)
        run_redteam(warm, factory)
        cfg = RedTeamConfig(defences=("raccon",), envs=envs, budget=args.budget,
                            population=args.population, duration_s=args.minutes * 60.0,
                            model=model)
        walls, results = [], []
        for w in counts:
            t0 = time.perf_counter()
            results.append(run_redteam(cfg, factory, workers=w))
            walls.append(time.perf_counter() - t0)
    n = args.budget * len(envs)
    print(f"raccon in the loop, {args.minutes:g}-minute drives, {len(envs)} env(s), budget "
          f"{args.budget} per env and method, population {args.population}")
    for w, wall, res in zip(counts, walls, results, strict=True):
        t = res["timing"]["raccon"]
        rate = {m: n / t[m] for m in ("search", "random")}
        print(f"workers {w}: wall {wall:.1f} s for {2 * n} drives ({2 * n / wall:.2f} drives/s "
              f"overall), speed-up over workers {counts[0]}: {walls[0] / wall:.2f}x")
        print(f"  search {rate['search']:.2f} attacks/s, random {rate['random']:.2f}; ratio "
              f"search / random {rate['search'] / rate['random']:.3f}")
        # the command always runs both methods: 2,000 drives of each per environment
        print(f"  2,000 drives per method and environment ({4000 * len(envs)} drives) at this "
              f"rate: {4000 * len(envs) / (2 * n / wall) / 60:.1f} min")
    same = all(r["rows"] == results[0]["rows"] for r in results)
    print(f"same rows for every worker count: {same}")


if __name__ == "__main__":
    main()
