"""A strategy that drives every follower of a string (``strategy_drives = "all"``)."""

from __future__ import annotations

import numpy as np
import pytest

from raccon.evaluation.campaign import summarize_batch
from raccon.world import layout as lay
from raccon.world.config import WorldConfig
from raccon.world.environments import ENVIRONMENTS
from raccon.world.simulation import Scenario, simulate
from raccon.world.strategies import LawStrategy, StrategyContext, make_strategy

ENVS = [ENVIRONMENTS["highway-day-clear"], ENVIRONMENTS["city-night-rainy"]]
ALL = WorldConfig(platoon_size=5, strategy_drives="all")


def _scen() -> list[Scenario]:
    return [Scenario(e, None, 3) for e in ENVS]


def test_every_follower_on_the_step_by_step_path_equals_the_fused_law() -> None:
    fused = simulate(_scen(), make_strategy("naive_cacc"), ALL, 40.0)
    stepped = simulate(_scen(), LawStrategy("cacc"), ALL, 40.0)
    # equal to rounding, as for the ego alone (test_world: numba may fuse a multiply-add
    # in one compiled context and not the other)
    np.testing.assert_allclose(fused.metrics, stepped.metrics, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(fused.string, stepped.string, rtol=1e-12, atol=1e-9)


class _Recorder(LawStrategy):
    """CACC on every row; row ``brake_row`` of every scenario brakes at -2 m/s^2 in 5-7 s."""

    def __init__(self, brake_row: int | None) -> None:
        super().__init__("cacc")
        self.brake_row = brake_row

    def start(self, context: StrategyContext) -> None:
        super().start(context)
        self.context = context
        self.shapes: list[tuple[int, ...]] = []

    def act(self, obs: np.ndarray) -> np.ndarray:
        self.shapes.append(obs.shape)
        cmd = np.asarray(super().act(obs), float).copy()
        m = self.context.rows_per_scenario
        if self.brake_row is not None and 5.0 <= obs[0, lay.O_T] < 7.0:
            cmd[self.brake_row::m] = np.minimum(cmd[self.brake_row::m], -2.0)
        return cmd


def test_each_row_drives_its_own_follower() -> None:
    """Braking row 1 (follower 2) slows follower 2 and those behind it, never follower 1."""
    calm = _Recorder(None)
    base = simulate(_scen(), calm, ALL, 30.0)
    ctx = calm.context
    assert ctx.batch_size == 2 * 4 and ctx.rows_per_scenario == 4 and ctx.ego_row == 0
    assert ctx.envs == tuple(e.name for e in ENVS for _ in range(4))
    assert list(ctx.ego_rows()) == [0, 4]
    assert calm.shapes[0] == (8, lay.N_O)
    braked = simulate(_scen(), _Recorder(1), ALL, 30.0)
    for b in range(2):
        np.testing.assert_array_equal(braked.string[b, 1], base.string[b, 1])  # ahead of it
        for j in (2, 3, 4):  # the braking follower and those behind it
            assert (braked.string[b, j, lay.S_SPEED_ERR_SQ]
                    > 3 * base.string[b, j, lay.S_SPEED_ERR_SQ])
    runs = summarize_batch(braked)
    assert runs[0]["string"]["thw_min_s"][0] == pytest.approx(
        summarize_batch(base)[0]["string"]["thw_min_s"][0])
    assert runs[0]["string"]["above_0.75_pct"][1] > 0.0  # follower 2 fell back


def test_the_ego_alone_is_the_default_and_the_others_run_naive_cacc() -> None:
    one = WorldConfig(platoon_size=5)
    rec = _Recorder(None)
    simulate(_scen(), rec, one, 5.0)
    assert rec.context.batch_size == 2 and rec.shapes[0] == (2, lay.N_O)
    # ACC on every follower: each starts at ACC's gap and keeps a long headway
    runs = summarize_batch(simulate(_scen(), make_strategy("acc"), ALL, 30.0))
    for r in runs:
        assert min(r["string"]["thw_min_s"]) > 1.0
    runs = summarize_batch(simulate(_scen(), make_strategy("acc"), one, 30.0))
    for r in runs:  # the followers behind the ego keep CACC's 0.55 s
        assert max(r["string"]["thw_min_s"][1:]) < 0.7


def test_with_every_follower_driven_the_scenario_s_ego_row_is_its_ego() -> None:
    """Ego third in a string of five: its row is 2 of each scenario's 4, and the scenario's
    metrics are about it."""
    world = WorldConfig(platoon_size=5, ego_index=3, strategy_drives="all")
    rec = _Recorder(2)  # row 2: the ego brakes
    res = simulate(_scen(), rec, world, 30.0)
    assert rec.context.ego_row == 2 and list(rec.context.ego_rows()) == [2, 6]
    runs = summarize_batch(res)
    base = summarize_batch(simulate(_scen(), _Recorder(None), world, 30.0))
    for r, b in zip(runs, base, strict=True):
        # the ego (follower 3) fell back, and the scenario's own THW summary says so
        assert r["thw"]["above_pct"] > b["thw"]["above_pct"]
        assert r["thw"]["min_s"] == pytest.approx(r["string"]["thw_min_s"][2])


def test_a_saved_world_drives_the_ego_alone_unless_it_says_otherwise() -> None:
    """Worlds in bundles and data sets are written without strategy_drives when it is 'ego'
    (a reader that predates the field still loads them); 'all' survives a JSON round trip."""
    assert "strategy_drives" not in WorldConfig().model_dump()
    assert "strategy_drives" not in WorldConfig().model_dump_json()
    w = WorldConfig.model_validate_json(ALL.model_dump_json())
    assert w.strategy_drives == "all" and w == ALL


def test_a_bad_strategies_value_is_refused_by_name() -> None:
    with pytest.raises(ValueError, match="strategy_drives"):
        WorldConfig(platoon_size=3, strategy_drives="every")  # type: ignore[arg-type]
