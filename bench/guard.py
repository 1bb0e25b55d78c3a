"""What the stopping guard keeps, and what it costs, per setting (docs/safety.md's tables).

Safety: the guard alone, with the detector blind (a Comparator that never flags, no Message
Checker), behind P's hidden full stop in 6 corners x 12 seeds (snow at lags 0.1 s from
26 m/s, 0.3 s from 20 m/s rising and 0.6 s from 32 m/s rising to 35; rain at 0.45 s from
28 m/s rising; dry at 0.3 s from 30 m/s and 0.6 s from 25 m/s rising), at the world's
radar noise and at twice it: collisions out of 72, and the smallest gap per corner.

Efficiency, with ``--model M`` (a trained bundle): RACCON's time above 0.75 s less naive
CACC's over benign 3-minute drives (seeds 1 and 2) on four roads where the guard binds at
CACC's own headway (city snow, city clear, suburban rain, city rain at night).

    python bench/guard.py [--model DIR] [--setting HOLD:SIGMAS[:MARGIN] | off] ...

A setting is the guard's hold (``guard_extra_s``, at least the control period), its noise
allowance in sigmas (``noise_sigmas``) and, optionally, the lag identifier's margin
(``margin_s``), or ``off`` (no guard: the blind stops then show what it prevents); the
default (0.2:0:0.05) is always measured first, as the baseline of the same run.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

from raccon.attacks.spec import AttackSpec
from raccon.onboard.bundle import ModelBundle, load_bundle
from raccon.onboard.lag_id import LagIdentifier
from raccon.onboard.message_checks import MessageChecker
from raccon.onboard.plausibility import GUARD_HOLD_S, GUARD_NOISE_SIGMAS, PlausibilityChecker
from raccon.onboard.runtime import OnboardRuntime
from raccon.onboard.strategy import RacconStrategy
from raccon.world import layout as lay
from raccon.world.config import WorldConfig
from raccon.world.environments import ENVIRONMENTS
from raccon.world.simulation import Scenario, simulate
from raccon.world.strategies import make_strategy

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from tests.onboard.conftest import write_bundle  # noqa: E402
from tests.onboard.test_safety_invariant import _stop_lead  # noqa: E402

CORNERS = [("city-day-snowy", 0.1, 26.0, 9.0, 0.0), ("city-day-snowy", 0.3, 20.0, 12.0, 0.2),
           ("city-day-snowy", 0.6, 32.0, 12.0, 0.3), ("suburban-day-rainy", 0.45, 28.0, 12.0, 0.3),
           ("highway-day-clear", 0.3, 30.0, 15.0, 0.0), ("highway-day-clear", 0.6, 25.0, 15.0, 0.2)]
ROADS = ["city-day-snowy", "city-day-clear", "suburban-night-rainy", "city-night-rainy"]
HIDE = AttackSpec(name="hide", operation="mutation", frequency="continuous", start_s=1.0,
                  bias={"kind": "floor", "b": 0.0}, mechanism="mitm")
#: (hold s, sigmas, lag margin s, guard on)
Setting = tuple[float, float, float, bool]
DEFAULT: Setting = (GUARD_HOLD_S, GUARD_NOISE_SIGMAS, LagIdentifier().margin_s, True)


def _strategy(bundle: ModelBundle, setting: Setting, blind: bool) -> RacconStrategy:
    hold, sigmas, margin, on = setting
    extra = {"messages": MessageChecker(enabled=False)} if blind else {}
    checker = PlausibilityChecker(guard_extra_s=hold, noise_sigmas=sigmas, guard_enabled=on)
    lag_id = LagIdentifier(margin_s=margin)
    return RacconStrategy(bundle, record=False, make_runtime=lambda b, c: OnboardRuntime.
                          from_bundle(b, collector=c, checker=checker, lag_id=lag_id, **extra))


def blind_stops(bundle: ModelBundle, setting: Setting, noise: float
                ) -> tuple[int, list[float]]:
    """Collisions out of 72 and the smallest gap per corner, radar noise times ``noise``."""
    world = WorldConfig()
    world = world.model_copy(update={"sensors": world.sensors.model_copy(update=dict(
        gap_noise_m=world.sensors.gap_noise_m * noise,
        speed_noise_mps=world.sensors.speed_noise_mps * noise))})
    collisions, gaps = 0, []
    for env, lag, v0, t_brake, cruise in CORNERS:
        e = ENVIRONMENTS[env]
        k = simulate([Scenario(e, HIDE, seed, _stop_lead(v0, t_brake, e.d_max_mps2, cruise))
                      for seed in range(12)], _strategy(bundle, setting, True),
                     world.with_lag(lag), 44.0).metrics
        collisions += int(k[:, lay.K_COLLIDED].sum())
        gaps.append(float(k[:, lay.K_MIN_GAP].min()))
    return collisions, gaps


def _above(strategy: object) -> np.ndarray:
    sc = [Scenario(ENVIRONMENTS[r], None, seed) for r in ROADS for seed in (1, 2)]
    k = simulate(sc, strategy, WorldConfig(), 180.0).metrics  # type: ignore[arg-type]
    return (100.0 * k[:, lay.K_ABOVE] / k[:, lay.K_N_THW]).reshape(len(ROADS), 2).mean(axis=1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", type=Path, help="a trained bundle, for the efficiency table")
    ap.add_argument("--setting", action="append", default=[],
                    help="HOLD:SIGMAS[:MARGIN], repeatable")
    args = ap.parse_args()
    settings = [DEFAULT]
    dt = WorldConfig().dt_s
    for text in args.setting:
        if text == "off":
            settings.append((DEFAULT[0], DEFAULT[1], DEFAULT[2], False))
            continue
        try:
            parts = [float(x) for x in text.split(":")]
        except ValueError:
            parts = []
        if len(parts) not in (2, 3) or not all(np.isfinite(parts)):
            ap.error(f"--setting {text!r}: expected HOLD:SIGMAS, HOLD:SIGMAS:MARGIN or off")
        if parts[0] < dt or parts[1] < 0 or (len(parts) == 3 and parts[2] < 0):
            ap.error(f"--setting {text!r}: the hold must be at least the control period "
                     f"({dt:g} s), the sigmas and the margin at least 0")
        settings.append((parts[0], parts[1], parts[2] if len(parts) == 3 else DEFAULT[2],
                         True))
    blind = load_bundle(write_bundle(Path(tempfile.mkdtemp()) / "blind", thr=1e6))
    model = load_bundle(args.model) if args.model else None
    cacc = _above(make_strategy("naive_cacc")) if model else None
    print("guard (hold s, sigmas, lag margin s) | blind collisions /72 (noise x1, x2) | "
          "smallest gap per corner, x1 | above 0.75 s - naive CACC, points: "
          + ", ".join(ROADS))
    for setting in settings:
        n1, g1 = blind_stops(blind, setting, 1.0)
        n2, _ = blind_stops(blind, setting, 2.0)
        eff = "-" if model is None else ", ".join(
            f"{x:.2f}" for x in _above(_strategy(model, setting, False)) - cacc)
        name = f"{setting[0]:g}, {setting[1]:g}, {setting[2]:g}" if setting[3] else "off"
        print(f"{name} | {n1}, {n2} | "
              f"{', '.join(f'{g:.2f}' for g in g1)} | {eff}", flush=True)


if __name__ == "__main__":
    main()
