"""Attacks evaluated per second by ``raccon redteam``: the search beside random search, RACCON
in the loop, five-minute drives, in the same run.

Both methods' populations share each generation's batch, so their simulation cost per drive is
the same; what differs is the optimiser's own cost (ask, decode, tell), which is timed apart.
Compilation is excluded (a warm-up generation first).

    python bench/redteam.py [--model DIR] [--budget N] [--envs LIST] [--minutes M]

Without ``--model`` it trains a quick bundle over the environments first (torch needed).
Prints each method's attacks per second and their ratio, and how long a budget of 2,000 drives
per method and environment would take at the run's overall rate (issue 12 asks for at most 10
minutes on 2 cores for 2,000 drives with RACCON in the loop).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from raccon.redteam.search import RedTeamConfig, run_redteam
from raccon.world.environments import parse_env_list
from raccon.world.strategies import make_strategy


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", type=Path)
    ap.add_argument("--budget", type=int, default=100, help="drives per env and method")
    ap.add_argument("--envs", default="highway-day-clear")
    ap.add_argument("--minutes", type=float, default=5.0)
    ap.add_argument("--population", type=int, default=50)
    args = ap.parse_args()
    envs = tuple(parse_env_list(args.envs))
    with tempfile.TemporaryDirectory() as tmp:
        model = args.model
        if model is None:
            from raccon.data.dataset import build_dataset
            from raccon.training.train import train_bundle

            build_dataset(Path(tmp) / "ds", list(envs), minutes=2.0)
            model = train_bundle(Path(tmp) / "ds", Path(tmp) / "model", epochs=5)

        def factory(name: str):  # type: ignore[no-untyped-def]
            return make_strategy(name, model=model)

        warm = RedTeamConfig(defences=("raccon",), envs=envs[:1], budget=2, population=2,
                             duration_s=10.0, model=model)
        run_redteam(warm, factory)
        cfg = RedTeamConfig(defences=("raccon",), envs=envs, budget=args.budget,
                            population=args.population, duration_s=args.minutes * 60.0,
                            model=model)
        t0 = time.perf_counter()
        res = run_redteam(cfg, factory)
        wall = time.perf_counter() - t0
    n = args.budget * len(envs)
    t = res["timing"]["raccon"]
    rate = {m: n / t[m] for m in ("search", "random")}
    print(f"raccon in the loop, {args.minutes:g}-minute drives, {len(envs)} env(s), budget "
          f"{args.budget} per env and method, population {args.population}")
    print(f"wall {wall:.1f} s for {2 * n} drives ({2 * n / wall:.2f} drives/s overall)")
    for m in ("search", "random"):
        print(f"{m}: {rate[m]:.2f} attacks/s")
    print(f"ratio search / random: {rate['search'] / rate['random']:.3f}")
    # the command always runs both methods: 2,000 drives of each per environment
    print(f"2,000 drives per method and environment ({4000 * len(envs)} drives) at this rate: "
          f"{4000 * len(envs) / (2 * n / wall) / 60:.1f} min")


if __name__ == "__main__":
    main()
