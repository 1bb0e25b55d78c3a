"""What RACCON reports about a run does not depend on who shares its batch."""

from __future__ import annotations

from typing import Any

import numpy as np

from raccon.onboard.strategy import RacconStrategy
from raccon.world import layout as lay
from raccon.world.environments import ENVIRONMENTS
from raccon.world.simulation import Scenario, simulate
from raccon.world.strategies import Strategy, StrategyContext


class _Recording(Strategy):
    """Wraps a strategy and keeps every observation it was given."""

    def __init__(self, inner: RacconStrategy) -> None:
        self.inner, self.name, self.obs = inner, inner.name, []

    def start(self, context: StrategyContext) -> None:
        self.inner.start(context)

    def act(self, obs: np.ndarray) -> np.ndarray:
        self.obs.append(obs.copy())
        return self.inner.act(obs)

    def radar_fast(self) -> Any:
        return self.inner.radar_fast()

    def finish(self) -> dict[str, Any]:
        return self.inner.finish()


def _feed(strategy: RacconStrategy, rows: list[np.ndarray], envs: tuple[str, ...]
          ) -> dict[str, Any]:
    strategy.start(StrategyContext(batch_size=len(envs), n_steps=len(rows), dt_s=0.01,
                                   envs=envs))
    for obs in rows:
        strategy.act(obs)
    return strategy.finish()["runs"]


def test_a_row_that_stopped_reports_what_it_did_until_it_stopped(bundle: Any) -> None:
    """A row that collides is still stepped on its last observation until its whole batch
    stops; its anomaly, mitigation and choice shares must count its own steps, as if it had
    driven alone."""
    env = ENVIRONMENTS["highway-day-clear"]
    rec = _Recording(RacconStrategy(bundle))
    simulate([Scenario(env, None, 0)], rec, duration_s=30.0)
    obs = rec.obs
    stop = 1700  # the row "collides" here: alive 0, its observation frozen from then on
    dead = obs[stop - 1].copy()
    dead[:, lay.O_ALIVE] = 0.0
    pair = [np.vstack([o, obs[k] if k < stop else dead]) for k, o in enumerate(obs)]
    both = _feed(RacconStrategy(bundle), pair, (env.name, env.name))
    alone = _feed(RacconStrategy(bundle), obs[:stop], (env.name,))
    full = _feed(RacconStrategy(bundle), obs, (env.name,))
    for key in ("anomaly_steps_pct", "mitigation_pct", "sensor_fault_pct",
                "mitigation_entries", "guard_lag_s", "choice_pct"):
        assert both[1][key] == alone[0][key], key
        assert both[0][key] == full[0][key], key
    # the drive was not idle: the shares above had something to count
    assert sum(v > 0 for v in alone[0]["choice_pct"].values()) >= 1
