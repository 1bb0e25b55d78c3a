"""Closed-loop invariants of the world: benign driving, actuator lag, platoons, seeds."""

from __future__ import annotations

import numpy as np
import pytest

from raccon.attacks.spec import AttackSpec
from raccon.metrics.summary import summarize
from raccon.world import layout as lay
from raccon.world.config import VehicleConfig, WorldConfig
from raccon.world.environments import ENVIRONMENTS, parse_env_list
from raccon.world.leader import LeaderTrajectory
from raccon.world.simulation import Scenario, simulate
from raccon.world.strategies import LawStrategy, make_strategy
from tests.leads import emergency_stop_lead

HIGHWAY = ENVIRONMENTS["highway-day-clear"]


@pytest.fixture(scope="module")
def benign_all_envs():
    scenarios = [Scenario(e, None, seed) for e in ENVIRONMENTS.values() for seed in (0, 1)]
    return scenarios, simulate(scenarios, make_strategy("naive_cacc"), duration_s=240.0)


def test_benign_cacc_never_collides_in_any_environment(benign_all_envs) -> None:
    scenarios, res = benign_all_envs
    collided = [s.env.name for s, k in zip(scenarios, res.metrics, strict=True)
                if k[lay.K_COLLIDED]]
    assert collided == []
    assert (res.metrics[:, lay.K_MIN_GAP] > 0.3).all()


def test_benign_cacc_almost_never_in_collision_avoidance_mode(benign_all_envs) -> None:
    _, res = benign_all_envs
    frac = res.metrics[:, lay.K_CA_MODE] / res.metrics[:, lay.K_N_THW]
    assert frac.max() < 0.01, frac


def test_benign_cacc_keeps_the_cacc_headway_on_the_highway(benign_all_envs) -> None:
    scenarios, res = benign_all_envs
    i = next(i for i, s in enumerate(scenarios) if s.env is HIGHWAY)
    run = summarize(res.metrics[i], res.string[i], 0.01, 2, 1)
    assert run["thw"]["below_pct"] < 1.0
    assert 0.55 < run["thw"]["mean_s"] < 0.7
    assert run["thw"]["below_pct"] + run["thw"]["band_pct"] + run["thw"]["above_pct"] == (
        pytest.approx(100.0))


@pytest.mark.parametrize(("lag_s", "collides"), [(0.1, False), (0.3, True)])
def test_hiding_emergency_braking_collides_only_with_a_slow_actuator(lag_s: float,
                                                                     collides: bool) -> None:
    d = HIGHWAY.d_max_mps2
    lead = emergency_stop_lead(d)
    hide = AttackSpec(name="hide-braking", operation="mutation", frequency="continuous",
                      bias={"kind": "constant", "b": d}, start_s=30.0,
                      end_s=30.0 + 25.0 / d + 0.2, mechanism="mitm")
    world = WorldConfig(vehicle=VehicleConfig(lag_s=lag_s))
    res = simulate([Scenario(HIGHWAY, None, 0, lead), Scenario(HIGHWAY, hide, 0, lead)],
                   make_strategy("naive_cacc"), world, 59.0)
    assert res.metrics[0, lay.K_COLLIDED] == 0  # benign emergency stop is survived
    assert bool(res.metrics[1, lay.K_COLLIDED]) is collides


def test_lag_beyond_stability_limit_is_refused() -> None:
    with pytest.raises(ValueError, match=r"lag_s: got 0\.79; out of range: must be within "
                                         r"\(0, 0\.75\] s \(.*loses stability"):
        VehicleConfig(lag_s=0.79)
    with pytest.raises(ValueError, match=r"vehicle\.brake_lag_s: got 0\.8; .*loses stability"):
        WorldConfig(vehicle={"brake_lag_s": 0.8})


def test_acm_follows_a_first_order_lag() -> None:
    """A step in desired acceleration reaches 1 - 1/e of its value after one time constant."""
    dt = 0.01
    v = np.full(int(40 / dt), 20.0)
    lead = LeaderTrajectory(dt, v, np.zeros_like(v), 500 + np.cumsum(v) * dt, "test:const")
    res = simulate([Scenario(HIGHWAY, None, 0, lead)], _StepStrategy(), WorldConfig(), 12.0,
                   record_traces=True, trace_dt_s=dt)
    tr = res.trace(0)
    a = tr[:, lay.T_AE]
    k0 = int(10.0 / dt)
    k_tau = k0 + int(0.3 / dt)
    assert a[k0 - 1] == pytest.approx(0.0, abs=0.02)
    assert a[k_tau] == pytest.approx(1.0 - np.exp(-1.0), abs=0.05)
    assert a[-1] == pytest.approx(1.0, abs=0.03)


class _StepStrategy(LawStrategy):
    """Holds speed for 10 s, then asks for +1 m/s^2."""

    def __init__(self) -> None:
        super().__init__("cacc")
        self.name = "step"

    def act(self, obs: np.ndarray) -> np.ndarray:
        return np.where(obs[:, lay.O_T] >= 10.0 - 1e-9, 1.0, 0.0)


def test_python_step_path_matches_fused_path() -> None:
    attack = AttackSpec(name="c", operation="mutation", frequency="cluster", period_s=20,
                        duration_s=5, start_s=10, bias={"kind": "random", "low": -2, "high": 2},
                        mechanism="mitm")
    sc = [Scenario(e, a, 3) for e in parse_env_list("highway-night-rainy,city-day-clear")
          for a in (None, attack)]
    fused = simulate(sc, make_strategy("naive_cacc"), duration_s=60.0)
    stepped = simulate(sc, LawStrategy("cacc"), duration_s=60.0)
    # the same world code; the law's last bits can differ where numba fuses a multiply-add
    # in one compiled context and not the other, so equality is to rounding
    np.testing.assert_allclose(fused.metrics, stepped.metrics, rtol=1e-12, atol=1e-9)


def test_seeds_reproduce_and_differ() -> None:
    sc = [Scenario(HIGHWAY, None, 7), Scenario(HIGHWAY, None, 8)]
    a = simulate(sc, make_strategy("naive_cacc"), duration_s=60.0).metrics
    b = simulate(sc, make_strategy("naive_cacc"), duration_s=60.0).metrics
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a[0], a[1])


def test_platoon_reports_string_gain_and_stays_safe() -> None:
    world = WorldConfig(platoon_size=5)
    res = simulate([Scenario(HIGHWAY, None, 0)], make_strategy("naive_cacc"), world, 180.0)
    run = summarize(res.metrics[0], res.string[0], world.dt_s, 5, world.ego)
    assert not run["collision"]
    s = run["string"]
    assert len(s["speed_error_rms_mps"]) == 4
    assert run["string_gain"] == pytest.approx(s["speed_error_rms_mps"][-1]
                                               / s["speed_error_rms_mps"][0])
    assert all(x > 0 for x in s["speed_error_rms_mps"])


def test_ego_inside_platoon_is_the_attacked_vehicle() -> None:
    attack = AttackSpec(name="ramp", operation="mutation", frequency="continuous", start_s=10,
                        bias={"kind": "linear", "b": 1.0}, mechanism="falsification")
    world = WorldConfig(platoon_size=4, ego_index=2)
    res = simulate([Scenario(HIGHWAY, None, 0), Scenario(HIGHWAY, attack, 0)],
                   make_strategy("naive_cacc"), world, 120.0)
    # the ego's own headway collapses (down to the collision-avoidance floor g_safe)
    assert res.metrics[0, lay.K_THW_MIN] > 0.5
    assert res.metrics[1, lay.K_THW_MIN] < 0.2
    assert res.metrics[1, lay.K_HELD_TAMPERED] > 0.9 * res.metrics[1, lay.K_STEPS] * 110 / 120


def test_acc_strategy_ignores_v2v_attacks() -> None:
    attack = AttackSpec(name="ramp", operation="mutation", frequency="continuous", start_s=10,
                        bias={"kind": "linear", "b": 0.5}, mechanism="falsification")
    res = simulate([Scenario(HIGHWAY, None, 0), Scenario(HIGHWAY, attack, 0)],
                   make_strategy("acc"), duration_s=120.0)
    k = res.metrics
    for c in (lay.K_THW_MIN, lay.K_THW_SUM, lay.K_ACC_SQ, lay.K_COLLIDED):
        assert k[0, c] == k[1, c]
    assert k[0, lay.K_THW_SUM] / k[0, lay.K_N_THW] > 1.2


def test_recorded_lead_trace_shorter_than_drive_is_an_error() -> None:
    lead = emergency_stop_lead(HIGHWAY.d_max_mps2, total_s=20.0)
    with pytest.raises(ValueError, match="shorter than"):
        simulate([Scenario(HIGHWAY, None, 0, lead)], make_strategy("naive_cacc"),
                 duration_s=30.0)
