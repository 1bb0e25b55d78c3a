"""How much the stopping guard shapes benign driving, and what that does to the residual.

RACCON drives benign drives in open loop (its detector never flags, so the ego runs CACC
through the stopping guard). Per environment: the share of steps in which the guard cut
CACC's command, and the trusted Predictor's Comparator residual |a_E^C - a_E^pred| (its
median where the guard cut and where it did not); then the same drives with the guard off
(the ego drives naive CACC, as the data sets are driven).

    python bench/guard_shapes.py --model DIR [--env NAME ...] [--seeds 3] [--minutes 5]
"""

from __future__ import annotations

import argparse
from typing import Any

import numpy as np

from raccon.experiments.thresholds import open_loop_bundle
from raccon.onboard.bundle import load_bundle
from raccon.onboard.strategy import RacconStrategy
from raccon.world.config import WorldConfig
from raccon.world.environments import ENVIRONMENTS
from raccon.world.simulation import Scenario, simulate

ENVS = ("highway-day-snowy", "highway-day-clear", "suburban-night-rainy", "city-day-clear")
SETTLE_STEPS = 300  # the radar filter's first 3 s are left out


class Probe(RacconStrategy):
    """RACCON noting, each step, whether the guard cut the command, and the residual."""

    def __init__(self, *args: Any, guard: bool = True, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.guard = guard

    def start(self, context: Any) -> None:
        super().start(context)
        if not self.guard:
            self.runtime.config_["guard_enabled"] = 0.0
        self.cut: list[np.ndarray] = []
        self.resid: list[np.ndarray] = []

    def act(self, obs: np.ndarray) -> np.ndarray:
        cmd = super().act(obs)
        out = self.runtime.out_
        self.cut.append(out["cmd_mps2"] < out["comp_mps2"] - 1e-9)
        self.resid.append(np.abs(out["comp_mps2"] - out["pred_mps2"]))
        return cmd


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", required=True)
    ap.add_argument("--env", action="append", default=None)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--minutes", type=float, default=5.0)
    args = ap.parse_args()
    bundle = open_loop_bundle(load_bundle(args.model))
    world = WorldConfig()
    print("environment | guard cut, % of steps | residual median where it cut / did not | "
          "residual median, guard off")
    for name in args.env or ENVS:
        scen = [Scenario(ENVIRONMENTS[name], None, s) for s in range(args.seeds)]
        runs = {}
        for guard in (True, False):
            probe = Probe(bundle, "trusted", record=False, guard=guard)
            simulate(scen, probe, world, args.minutes * 60.0)
            runs[guard] = (np.array(probe.cut)[SETTLE_STEPS:],
                           np.array(probe.resid)[SETTLE_STEPS:])
        cut, resid = runs[True]
        where = np.median(resid[cut]) if cut.any() else float("nan")
        elsewhere = np.median(resid[~cut]) if (~cut).any() else float("nan")
        print(f"{name} | {100 * cut.mean():.0f} | {where:.3f} / {elsewhere:.3f} | "
              f"{np.median(runs[False][1]):.3f}")


if __name__ == "__main__":
    main()
