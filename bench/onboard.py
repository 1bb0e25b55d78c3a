"""Latency of one full on-board RACCON step for one vehicle (batch size 1).

The compiled step (Predictor, Comparator, Mitigator forced into mitigation on part of the
steps, so the Plausibility Checker and the Response Estimator run) and the Data Collector,
called through OnboardRuntime.step as a vehicle would, fed with the observations of a real
benign drive. Needs a model bundle; without ``--model`` it builds a
small data set and a quickly trained bundle first (torch needed for that).

    python bench/onboard.py [--model DIR] [--steps N]

The baseline, timed in the same loop (each RACCON step followed by it, so that both meet
the same state of the machine, whose timing here changes by 2x from minute to minute): the
naive CACC law on the same observation row, as a vehicle without RACCON computes it, called
from Python the same way. Prints p50/p99 for the normal path, the mitigation path and both,
the baseline's and the ratios, then, last, ``p99 step latency us: N``.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from raccon.onboard.bundle import load_bundle
from raccon.onboard.collector import DataCollector
from raccon.onboard.runtime import OnboardRuntime
from raccon.world.config import WorldConfig
from raccon.world.environments import ENVIRONMENTS
from raccon.world.simulation import Scenario, simulate
from raccon.world.strategies import Strategy


class _Recorder(Strategy):
    name = "recorder"

    def __init__(self) -> None:
        self.rows: list[np.ndarray] = []
        from raccon.world.control import CONTROLLERS

        self.law = CONTROLLERS["cacc"]

    def act(self, obs: np.ndarray) -> np.ndarray:
        from raccon.world import layout as lay

        self.rows.append(obs[0].copy())
        return self.law(obs[:, lay.O_V2V_A], obs[:, lay.O_VP], obs[:, lay.O_VE],
                        obs[:, lay.O_GAP], obs[:, lay.O_D_MAX], obs[:, lay.O_D_MAX])


def _quick_bundle(tmp: Path) -> Path:
    from raccon.data.dataset import build_dataset
    from raccon.training.train import train_bundle
    from raccon.world.environments import parse_env_list

    build_dataset(tmp / "ds", parse_env_list("highway-day-clear,city-day-clear"), minutes=2.0)
    return train_bundle(tmp / "ds", tmp / "model", epochs=3)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", type=Path)
    ap.add_argument("--steps", type=int, default=20000)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        model = args.model or _quick_bundle(Path(d))
        bundle = load_bundle(model)
        env = ENVIRONMENTS["highway-day-clear"]
        rec = _Recorder()
        simulate([Scenario(env, None, 0)], rec, WorldConfig(), args.steps * 0.01)
        obs = np.array(rec.rows)
        coll = DataCollector(1, args.steps + 10, ["bench-vehicle"], [env.name], bundle.version)
        rt = OnboardRuntime.from_bundle(bundle, collector=coll).reset([env.name])
        # force mitigation on a fifth of the drive: every 10 s, 2 s without V2V
        from raccon.world import layout as lay

        t = obs[:, lay.O_T]
        forced = (t % 10.0) < 2.0
        obs[forced, lay.O_NO_COMM] = 1.0
        lat = np.empty(len(obs))
        base = np.empty(len(obs))
        law = rec.law
        for i in range(len(obs)):
            row = obs[i : i + 1]
            t0 = time.perf_counter_ns()
            rt.step(row)
            t1 = time.perf_counter_ns()
            law(row[:, lay.O_V2V_A], row[:, lay.O_VP], row[:, lay.O_VE], row[:, lay.O_GAP],
                row[:, lay.O_D_MAX], row[:, lay.O_D_MAX])
            t2 = time.perf_counter_ns()
            lat[i] = (t1 - t0) / 1000.0
            base[i] = (t2 - t1) / 1000.0
        lat = lat[200:]
        base = base[200:]
        mit = forced[200:]
        for name, sel in (("normal", ~mit), ("mitigation", mit), ("all", np.ones_like(mit))):
            x = lat[sel]
            print(f"{name:10s} steps {x.size:6d}  p50 {np.percentile(x, 50):6.1f} us  "
                  f"p99 {np.percentile(x, 99):6.1f} us")
        b50, b99 = np.percentile(base, 50), np.percentile(base, 99)
        print(f"naive CACC law (baseline, same loop)  p50 {b50:6.1f} us  p99 {b99:6.1f} us")
        print(f"ratio RACCON / naive CACC: p50 {np.percentile(lat, 50) / b50:.1f}x  "
              f"p99 {np.percentile(lat, 99) / b99:.1f}x")
        print(f"p99 step latency us: {np.percentile(lat, 99):.1f}")


if __name__ == "__main__":
    main()
