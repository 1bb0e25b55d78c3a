"""The online lag identification: the ego's own actuator lag, from its commands and its
accelerometer, in closed loop (the world's ACM, not hand-written rows)."""

from __future__ import annotations

import numpy as np
import pytest

from raccon.onboard.lag_id import (
    LAG_FIRST_S,
    LAG_GAIN_MAX,
    LAG_GAIN_MIN,
    LAG_GAIN_SPREAD,
    LAG_GRID_S,
    LagIdentifier,
    brake_share,
)
from raccon.onboard.runtime import OnboardRuntime
from raccon.onboard.strategy import RacconStrategy
from raccon.world import layout as lay
from raccon.world.config import SensorConfig, WorldConfig
from raccon.world.environments import parse_env_list
from raccon.world.simulation import Scenario, simulate


class _Watch(RacconStrategy):
    """RACCON that records, each step, the lag its guard uses."""

    def __init__(self, *a, lag_id=None, stuck_accel: bool = False, **k) -> None:  # type: ignore[no-untyped-def]
        super().__init__(*a, make_runtime=lambda b, c: OnboardRuntime.from_bundle(
            b, collector=c, lag_id=lag_id), **k)
        self.stuck_accel = stuck_accel
        self.used: list[np.ndarray] = []

    def act(self, obs: np.ndarray) -> np.ndarray:
        if self.stuck_accel:  # an accelerometer that reads 0 whatever the car does
            obs = obs.copy()
            obs[:, lay.O_AE] = 0.0
        cmd = super().act(obs)
        self.used.append(self.runtime.lag_s_)
        return cmd


def _drive(bundle, lag_s: float, seconds: float = 30.0, **kw):  # type: ignore[no-untyped-def]
    envs = parse_env_list("highway-day-clear,city-day-rainy")
    strat = _Watch(bundle, **kw)
    simulate([Scenario(e, None, 3) for e in envs], strat, WorldConfig().with_lag(lag_s),
             seconds)
    return strat, np.array(strat.used)


@pytest.mark.parametrize("lag_s", [0.15, 0.45, 0.6])
def test_the_lag_is_identified_in_closed_loop(bundle, lag_s) -> None:
    """A benign drive at a lag the bundle was not made for (its nominal lag is 0.3 s): the
    estimate is within 0.03 s after 10 s, and the guard uses it plus the 0.05 s margin."""
    strat, used = _drive(bundle, lag_s)
    est = strat.runtime.lag_estimate_s_
    assert np.all(np.abs(est - lag_s) < 0.03), est
    assert np.allclose(used[-1], est + 0.05)
    assert np.all(np.abs(used[1000:] - lag_s - 0.05) < 0.03)  # from 10 s on


def test_early_on_only_a_longer_lag_than_the_nominal_one_is_believed(bundle) -> None:
    """The first second: the nominal lag; until 5 s of samples: the larger of the nominal and
    the identified one (a short lag is not yet believed, a long one is)."""
    nominal = bundle.world.vehicle.lag_s
    _, short = _drive(bundle, 0.15, seconds=8.0)
    _, long = _drive(bundle, 0.6, seconds=8.0)
    assert np.all(short[:50] == nominal) and np.all(long[:50] == nominal)
    assert np.all(short[200:400] == nominal)  # 2-4 s: 0.15 s is not believed yet
    assert np.all(long[300:400] > 0.55)  # 3-4 s: 0.6 s is
    assert np.all(short[-50:] < 0.25)  # after 5 s of samples the short lag is used


def test_a_car_that_does_not_follow_its_commands_is_treated_as_the_slowest(bundle) -> None:
    """An accelerometer stuck at 0 (plausible, so no sensor fault) while the commands vary:
    no lag explains it, the bank settles at its slowest model and the guard assumes the
    longest reaction: the safe error."""
    strat, used = _drive(bundle, 0.3, stuck_accel=True)
    assert np.all(used[-100:] >= LAG_GRID_S[-2])
    # the fit explains nothing of what it reads: the gain does not move the brake share
    # (it would have been driven to its floor, half the brakes, and the guard with it)
    np.testing.assert_array_equal(strat.runtime.brake_share_, 1.0)


def test_disabled_it_uses_the_bundles_nominal_lag(bundle) -> None:
    _, used = _drive(bundle, 0.6, seconds=10.0, lag_id=LagIdentifier(enabled=False))
    assert np.all(used == bundle.world.vehicle.lag_s)


def test_attacks_on_messages_cannot_move_it(bundle) -> None:
    """It reads only the ego's own command and accelerometer: a forged message changes the
    commands (so the excitation), not what the lag is identified to be."""
    from raccon.attacks.spec import AttackSpec

    ramp = AttackSpec(name="ramp", operation="mutation", frequency="continuous", start_s=5,
                      bias={"kind": "linear", "b": 0.3}, mechanism="mitm")
    envs = parse_env_list("highway-day-clear,city-day-rainy")
    strat = _Watch(bundle)
    simulate([Scenario(e, ramp, 3) for e in envs], strat, WorldConfig().with_lag(0.45), 30.0)
    assert np.all(np.abs(strat.runtime.lag_estimate_s_ - 0.45) < 0.03)


def test_noisier_accelerometer_still_identifies(bundle) -> None:
    """Four times the accelerometer noise (0.2 m/s^2), a 0.5 s lag, 30 s: never more than
    0.04 s short (what would shorten the guard's stop: it adds ``margin_s``, 0.05 s) and at
    most 0.08 s long (measured over 12 seeds x these 2 roads: 0.482 to 0.552 s; seeds 3 and
    5 give the longest)."""
    world = WorldConfig(sensors=SensorConfig(ego_accel_noise_mps2=0.2)).with_lag(0.5)
    envs = parse_env_list("highway-day-clear,city-day-rainy")
    for seed in (1, 3, 5):
        strat = _Watch(bundle)
        simulate([Scenario(e, None, seed) for e in envs], strat, world, 30.0)
        est = strat.runtime.lag_estimate_s_
        assert np.all(est > 0.5 - 0.04) and np.all(est < 0.5 + 0.08)


@pytest.mark.parametrize("mass_kg", [1200.0, 1800.0])
def test_a_load_the_feed_forward_does_not_know_does_not_fool_it(bundle, mass_kg) -> None:
    """Mass -20 % or +20 % with the feed-forward at 1500 kg: the car follows its commands
    with a gain of 1.25 or 0.83 (and an offset); the gain is fitted, so a lighter car does
    not look like a faster actuator (unity-gain models read 0.45 s as 0.32-0.37 s).
    Measured over seeds 1-8 x these 2 roads after 30 s: the heavier car's gain within 0.013
    of 0.833 and its lag within 0.01 s; the lighter car's gain -0.068 to +0.014 off 1.25 (it
    moves no share: a lighter car's brakes are counted whole) and its lag 0.042 s short to
    0.01 s long (within the guard's 0.05 s margin)."""
    from raccon.world.config import VehicleConfig

    world = WorldConfig(vehicle=VehicleConfig(mass_kg=mass_kg, controller_mass_kg=1500.0,
                                              lag_s=0.45))
    heavy = mass_kg > 1500.0
    envs = parse_env_list("highway-day-clear,city-day-rainy")
    for seed in (1, 3, 5):
        strat = _Watch(bundle)
        simulate([Scenario(e, None, seed) for e in envs], strat, world, 30.0)
        lag = strat.runtime.lag_estimate_s_
        assert np.all(np.abs(lag - 0.45) < (0.02 if heavy else 0.05)), lag
        # the gain is the feed-forward's mass over the true one; the guard counts on brakes
        # that deliver that share of a command, and no more than the command (a lighter car)
        gain = strat.runtime.state_["lag_gain"]
        assert np.all(np.abs(gain - 1500.0 / mass_kg) < (0.02 if heavy else 0.08)), gain
        share = strat.runtime.brake_share_
        np.testing.assert_allclose(share, gain if heavy else 1.0, rtol=0, atol=1e-12)


@pytest.mark.parametrize("lag_s", [0.1, 0.3, 0.6])
def test_at_the_nominal_mass_the_guard_counts_on_the_whole_brake(bundle, lag_s) -> None:
    """The fitted gain spreads by about 1 % around 1 at the nominal mass; within
    ``LAG_GAIN_SPREAD`` it is not believed, so the guard does not keep a longer gap for a
    car that brakes as it should."""
    strat, _ = _drive(bundle, lag_s)
    gain = strat.runtime.state_["lag_gain"]
    assert np.all(np.abs(gain - 1.0) < LAG_GAIN_SPREAD), gain
    np.testing.assert_array_equal(strat.runtime.brake_share_, 1.0)


def test_a_heavier_cars_share_is_phased_in_from_the_first_second_to_min_s(bundle) -> None:
    """Mass +20 %: the guard counts on the whole brake until 1 s of samples, then on a share
    that falls step by step to ``brake_share(gain)`` at ``min_s`` (5 s), and on that share
    after. A step moves the share by the phase-in's weight times the gain's move, and the
    early gain can move by a tenth in a step: over seeds 1-8 the largest step is 2.3 % of
    the brake (0.1-2.3 % per seed; a jump straight to ``brake_share(gain)`` at 5 s moved it
    by 17 %)."""
    from raccon.world.config import VehicleConfig

    world = WorldConfig(vehicle=VehicleConfig(mass_kg=1800.0, controller_mass_kg=1500.0))

    class _Share(_Watch):
        def act(self, obs: np.ndarray) -> np.ndarray:
            cmd = super().act(obs)
            s = self.runtime.state_
            self.rows.append((s["lag_n_s"].copy(), self.runtime.brake_share_, s["lag_gain"].copy()))
            return cmd

    envs = parse_env_list("highway-day-clear,city-day-rainy")
    for seed in (1, 3, 6):
        strat = _Share(bundle)
        strat.rows = []
        simulate([Scenario(e, None, seed) for e in envs], strat, world, 20.0)
        n = np.array([r[0] for r in strat.rows])
        share = np.array([r[1] for r in strat.rows])
        gain = np.array([r[2] for r in strat.rows])
        assert np.all(share[n < LAG_FIRST_S] == 1.0)
        assert np.all(np.abs(np.diff(share, axis=0)) < 0.03)
        late = n >= 5.0
        assert late.any(axis=0).all()
        np.testing.assert_allclose(share[late], [brake_share(g) for g in gain[late]],
                                   atol=1e-12)
        assert np.all(np.abs(share[-1] - 1500.0 / 1800.0) < 0.02)


def test_the_runtime_takes_the_feed_forwards_resistance_from_the_controllers_vehicle() -> None:
    """A bundle whose vehicle's feed-forward assumes another mass and drag area: the lag
    bank's resistance per kilogram is the feed-forward's (what it adds to the command), not
    the true vehicle's, which the vehicle does not know."""
    from raccon.onboard.runtime import SensorModel
    from raccon.world.config import VehicleConfig

    class _B:
        world = WorldConfig(vehicle=VehicleConfig(mass_kg=1800.0, controller_mass_kg=1500.0,
                                                  cda_m2=0.9, controller_cda_m2=0.6))
        kalman_jerk_psd = 1.0
        radar_noise_factor: dict[str, float] = {}

    sen = SensorModel.from_bundle(_B())  # type: ignore[arg-type]
    assert sen.drag_per_kg == pytest.approx(0.5 * 1.225 * 0.6 / 1500.0, rel=1e-3)
    assert sen.power_per_kg == pytest.approx(_B.world.vehicle.power_w / 1500.0)


def test_the_brake_share_is_continuous_and_believes_a_clear_gain() -> None:
    """1 within the spread, the gain itself beyond twice the spread, a line between: never
    above 1, never below the gain, and no step anywhere (the guard's gap moves with it)."""
    g = np.linspace(LAG_GAIN_MIN, LAG_GAIN_MAX, 60001)
    share = np.array([brake_share(x) for x in g])
    assert np.all(share <= 1.0) and np.all(share >= np.minimum(g, 1.0) - 1e-15)
    assert np.all(share[g <= 1.0 - 2 * LAG_GAIN_SPREAD] == g[g <= 1.0 - 2 * LAG_GAIN_SPREAD])
    assert np.all(share[g >= 1.0 - LAG_GAIN_SPREAD] == 1.0)
    assert np.all(np.diff(share) >= 0.0) and np.max(np.diff(share)) < 3 * (g[1] - g[0])


@pytest.mark.parametrize(("kw", "needle"), [
    ({"window_s": 0.0}, r"LagIdentifier.window_s: got 0.0; expected more than the control"),
    ({"min_s": np.nan}, r"LagIdentifier.min_s: got nan; expected >= 0"),
    ({"margin_s": 2.0}, r"LagIdentifier.margin_s: got 2.0; expected within \[0, 1\] s"),
])
def test_bad_settings_are_refused_by_name(bundle, kw, needle) -> None:
    with pytest.raises(ValueError, match=needle):
        OnboardRuntime.from_bundle(bundle, lag_id=LagIdentifier(**kw)).reset(
            ["highway-day-clear"])


def test_a_bad_noise_allowance_is_refused_by_name(bundle) -> None:
    from raccon.onboard.plausibility import PlausibilityChecker

    with pytest.raises(ValueError, match=r"PlausibilityChecker.noise_sigmas: got -1.0"):
        OnboardRuntime.from_bundle(bundle, checker=PlausibilityChecker(
            noise_sigmas=-1.0)).reset(["highway-day-clear"])
