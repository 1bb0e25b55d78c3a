"""Throughput of RACCON in the loop, against naive CACC in the same run.

The taxonomy suite over the bundle's environments (every mechanism of the taxonomy, plus a
benign run each), driven once by naive CACC (the world's compiled law) and once by RACCON
(the on-board runtime stepping the whole batch each control step: the Predictor, Comparator,
Message Checker, Mitigator and Plausibility Checker for every row). Compilation is excluded
(a warm-up run of each first).

    python bench/raccon_loop.py [--model DIR] [--minutes M]

Without ``--model`` it builds a small data set over every environment and trains a quick
bundle first (torch needed for that). Prints both rates, the ratio RACCON / naive and, last,
``raccon vehicle-steps/s: N`` (issue 11 asks for 3 M on one core for campaigns).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from raccon.attacks.spec import builtin_campaign
from raccon.evaluation.campaign import build_scenarios
from raccon.onboard import fuzz
from raccon.onboard.bundle import load_bundle
from raccon.onboard.strategy import RacconStrategy
from raccon.world.config import WorldConfig
from raccon.world.simulation import simulate
from raccon.world.strategies import Strategy, make_strategy


def _quick_bundle(tmp: Path) -> Path:
    from raccon.data.dataset import build_dataset
    from raccon.training.train import train_bundle
    from raccon.world.environments import parse_env_list

    build_dataset(tmp / "ds", parse_env_list("all"), minutes=2.0)
    return train_bundle(tmp / "ds", tmp / "model", epochs=5)


def _rate(scenarios: list, strategy: Strategy, world: WorldConfig, duration_s: float
          ) -> tuple[float, float]:
    t0 = time.perf_counter()
    res = simulate(scenarios, strategy, world, duration_s)
    wall = time.perf_counter() - t0
    steps = float(res.metrics[:, 0].sum()) * (world.platoon_size - 1)
    return steps / wall, wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", type=Path)
    ap.add_argument("--minutes", type=float, default=2.0)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        bundle = load_bundle(args.model or _quick_bundle(Path(d)))
        world = WorldConfig()
        campaign = builtin_campaign("taxonomy")
        scenarios = build_scenarios(campaign, fuzz.bundle_envs(bundle), seeds=[0])
        duration = args.minutes * 60.0
        simulate(scenarios[:4], make_strategy("naive_cacc"), world, 2.0)  # warm-up
        simulate(scenarios[:4], RacconStrategy(bundle, record=False), world, 2.0)
        naive, t_naive = _rate(scenarios, make_strategy("naive_cacc"), world, duration)
        raccon, t_raccon = _rate(scenarios, RacconStrategy(bundle, record=False), world,
                                 duration)
    print(f"scenarios: {len(scenarios)} ({len(campaign.attacks)} attacks + benign x "
          f"{len(scenarios) // (len(campaign.attacks) + 1)} environments), "
          f"{duration:.0f} s each at 100 Hz")
    print(f"naive CACC: {naive:.3e} vehicle-steps/s ({t_naive:.1f} s)")
    print(f"raccon:     {raccon:.3e} vehicle-steps/s ({t_raccon:.1f} s)")
    print(f"ratio raccon / naive CACC: {raccon / naive:.3f}")
    print(f"raccon vehicle-steps/s: {raccon:.0f}")


if __name__ == "__main__":
    main()
