"""Throughput of the closed-loop world: a campaign of many attacks x environments at once.

Everything is in the loop: the leader's trajectory, radar and on-board sensors with AR(1)
noise, the V2V channel (10 Hz messages, latency, loss, receiver checks), every attack
mechanism of the taxonomy suite, the ACM, and the online metrics. Compilation is excluded
(a warm-up run first). As a baseline measured in the same run, the bare CACC law stepped in
numpy over 1000 pairs (no sensors, no channel, no actuator).

    python bench/world.py [--minutes M] [--envs all]

The last line is ``vehicle-steps/s: N`` (controlled vehicles x control steps per second of
wall time, for the whole ``simulate`` call, setup included).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from raccon.attacks.spec import builtin_campaign
from raccon.evaluation.campaign import build_scenarios
from raccon.world.config import WorldConfig
from raccon.world.environments import parse_env_list
from raccon.world.simulation import simulate
from raccon.world.strategies import make_strategy


def numpy_cacc_baseline(pairs: int = 1000, steps: int = 3000) -> float:
    """Vehicle-steps/s of the bare CACC law with kinematic integration, numpy over pairs."""
    rng = np.random.default_rng(0)
    v_p = rng.uniform(10, 30, pairs)
    v_e = v_p.copy()
    gap = 1 + 0.55 * v_e
    a_p = np.zeros(pairs)
    dt = 0.01
    t0 = time.perf_counter()
    for _ in range(steps):
        a = 0.66 * a_p + 0.99 * (v_p - v_e) + 4.08 * (gap - 0.55 * v_e - 1.0)
        np.clip(a, -8.0, 2.5, out=a)
        gap += (v_p - v_e) * dt
        v_e += a * dt
    return pairs * steps / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=5.0)
    ap.add_argument("--envs", default="all")
    args = ap.parse_args()
    world = WorldConfig()
    campaign = builtin_campaign("taxonomy")
    envs = parse_env_list(args.envs)
    scenarios = build_scenarios(campaign, envs, seeds=[0])
    duration = args.minutes * 60.0
    simulate(scenarios[:4], make_strategy("naive_cacc"), world, 2.0)  # compile / load cache
    t0 = time.perf_counter()
    res = simulate(scenarios, make_strategy("naive_cacc"), world, duration)
    wall = time.perf_counter() - t0
    steps = float(res.metrics[:, 0].sum())  # steps actually simulated (collisions stop early)
    vehicle_steps = steps * (world.platoon_size - 1)
    base = numpy_cacc_baseline()
    rate = vehicle_steps / wall
    print(f"scenarios: {len(scenarios)} ({len(campaign.attacks)} attacks + benign "
          f"x {len(envs)} environments), {duration:.0f} s each at 100 Hz")
    print(f"wall time: {wall:.2f} s for {vehicle_steps:.3e} vehicle-steps")
    print(f"baseline (bare CACC law, numpy over 1000 pairs): {base:.3e} vehicle-steps/s")
    print(f"ratio world / bare-law baseline: {rate / base:.2f}")
    print(f"vehicle-steps/s: {rate:.0f}")


if __name__ == "__main__":
    main()
