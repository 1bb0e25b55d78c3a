"""Throughput of the Gymnasium interface against the batch world it steps.

The vectorised ``raccon/CACC-v0`` (attacker's view, a silent attacker, naive CACC) over
``--envs`` drives; the baseline, measured in the same run, is the world's own
:func:`~raccon.world.simulation.simulate` of as many benign drives with the same law stepped
from Python (``LawStrategy``, the step-by-step path). Both count control steps of one ego.

    python bench/rl.py [--envs 16] [--seconds 30]
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np

import raccon.rl
from raccon.world.config import WorldConfig
from raccon.world.environments import parse_env_list
from raccon.world.simulation import Scenario, simulate
from raccon.world.strategies import LawStrategy


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--envs", type=int, default=16)
    ap.add_argument("--seconds", type=float, default=30.0)
    args = ap.parse_args()
    n, secs = args.envs, args.seconds
    world = WorldConfig()
    decisions = int(round(secs / 0.1))  # of 0.1 s, 10 control steps each
    steps = n * decisions * 10
    envs = parse_env_list("all")
    scenarios = [Scenario(envs[i % len(envs)], None, i) for i in range(n)]
    simulate(scenarios[:1], LawStrategy("cacc"), world, 1.0)
    t0 = time.perf_counter()
    simulate(scenarios, LawStrategy("cacc"), world, secs)
    base_s = time.perf_counter() - t0
    print(f"{n} drives x {secs:g} s at 100 Hz ({steps} ego control steps)")
    print(f"baseline, simulate() stepping the same law from Python: {base_s:.2f} s "
          f"({steps / base_s:.3e} steps/s)")
    for view, opts in (("defender", {"attacks": None}), ("attacker", {})):
        vec = gym.make_vec(raccon.rl.ENV_ID, num_envs=n,
                           vectorization_mode="vector_entry_point", view=view, envs="all",
                           episode_s=secs + 1.0, **opts)  # no reset in the timed steps
        vec.reset(seed=0)
        vec.step(np.zeros((n, 1)))  # kernels loaded
        t0 = time.perf_counter()
        for _ in range(decisions):
            vec.step(np.zeros((n, 1)))
        gym_s = time.perf_counter() - t0
        print(f"gymnasium vector env, {view}'s view, a decision every 0.1 s: {gym_s:.2f} s "
              f"({steps / gym_s:.3e} steps/s, {n * decisions / gym_s:.0f} decisions/s), "
              f"ratio to the baseline {base_s / gym_s:.2f}")

if __name__ == "__main__":
    main()
