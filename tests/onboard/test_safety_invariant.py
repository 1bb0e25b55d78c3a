"""The stopping guard's invariant in closed loop (docs/safety.md), tested with hypothesis:
whatever the messages say, with the world's sensor noise, an actuator lag the bundle was not
made for, and a leader that brakes as hard as the road allows, the ego does not collide."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from raccon.attacks.spec import AttackSpec
from raccon.onboard.bundle import load_bundle
from raccon.onboard.lag_id import LagIdentifier
from raccon.onboard.message_checks import MessageChecker
from raccon.onboard.plausibility import PlausibilityChecker
from raccon.onboard.runtime import OnboardRuntime
from raccon.onboard.strategy import RacconStrategy
from raccon.world import layout as lay
from raccon.world.config import WorldConfig
from raccon.world.control import G_MIN_M
from raccon.world.environments import ENVIRONMENTS
from raccon.world.leader import LeaderTrajectory
from raccon.world.simulation import Scenario, simulate
from tests.onboard.conftest import write_bundle

ENVS = ["highway-day-clear", "suburban-day-rainy", "city-day-snowy", "highway-night-windy"]


def _stop_lead(v0: float, t_brake: float, decel: float, cruise_accel: float
               ) -> LeaderTrajectory:
    """Cruise at ``v0`` (with a gentle ``cruise_accel`` from 2 s), then brake at ``decel``
    to a standstill from ``t_brake``, and stand."""
    dt = 0.01
    t = np.arange(4500) * dt
    a = np.where((t >= 2.0) & (t < t_brake), cruise_accel, 0.0)
    a = np.where(t >= t_brake, -decel, a)
    v = np.empty_like(t)
    speed = v0
    for i in range(t.shape[0]):
        speed = max(0.0, speed + a[i] * dt)
        v[i] = speed
    a = np.r_[np.diff(v) / dt, 0.0]
    return LeaderTrajectory(dt, v, a, 200.0 + np.cumsum(v) * dt, "test:stop")


_FIELD = st.sampled_from(["acceleration", "speed"])
_BIAS = st.one_of(
    st.builds(lambda b: {"kind": "constant", "b": b}, st.floats(-10, 10)),
    st.builds(lambda b: {"kind": "linear", "b": b}, st.floats(-2, 2)),
    st.builds(lambda b: {"kind": "floor", "b": b}, st.floats(-1, 3)),
    st.builds(lambda b, f: {"kind": "sinusoidal", "b": b, "f": f}, st.floats(0, 8),
              st.floats(0.1, 10)),
    st.builds(lambda lo, w: {"kind": "random", "low": lo, "high": lo + w}, st.floats(-8, 4),
              st.floats(0.1, 8)),
)


@st.composite
def _attack(draw) -> AttackSpec | None:  # type: ignore[no-untyped-def]
    """Weighted towards what hurts: hiding or offsetting P's braking before it stops."""
    kind = draw(st.sampled_from(["hide", "hide", "hide", "any", "replay", "jamming", "none"]))
    start = draw(st.floats(0.5, 20.0))
    if kind == "none":
        return None
    if kind == "hide":
        bias = draw(st.one_of(
            st.builds(lambda b: {"kind": "floor", "b": b}, st.floats(-1, 2)),
            st.builds(lambda b: {"kind": "constant", "b": b}, st.floats(3, 10))))
        return AttackSpec(name="a", operation="mutation", frequency="continuous",
                          start_s=draw(st.floats(0.5, 8.0)), bias=bias, mechanism="mitm")
    if kind == "replay":
        return AttackSpec(name="a", operation="fabrication", frequency="continuous",
                          start_s=start, mechanism={"kind": "replay",
                                                    "delay_s": draw(st.floats(0.5, 10))})
    if kind == "jamming":
        return AttackSpec(name="a", operation="delivery_prevention", frequency="continuous",
                          start_s=start, mechanism="jamming")
    freq = draw(st.sampled_from(["continuous", "discrete"]))
    extra = {"period_s": draw(st.floats(0.1, 3.0))} if freq == "discrete" else {}
    return AttackSpec(name="a", operation="mutation", frequency=freq, start_s=start,
                      bias=draw(_BIAS), field=draw(_FIELD),
                      mechanism=draw(st.sampled_from(["mitm", "falsification"])), **extra)


@pytest.fixture(scope="module")
def blind(tmp_path_factory):  # type: ignore[no-untyped-def]
    """A bundle whose Comparator never flags (threshold 1e6 m/s^2): with the Message Checker
    off too, the detector is blind, CACC follows every forged message, and only the guard
    stands between a hidden stop and a collision."""
    return load_bundle(write_bundle(tmp_path_factory.mktemp("blind") / "m", thr=1e6))


def _blind_raccon(bundle, noise_sigmas: float = 2.0) -> RacconStrategy:  # type: ignore[no-untyped-def]
    """Blind RACCON whose guard takes its speeds ``noise_sigmas`` nominal sigmas to the
    unsafe side (2: the invariant's setting; 0: the default, see the xfail below)."""
    return RacconStrategy(bundle, make_runtime=lambda b, c: OnboardRuntime.from_bundle(
        b, collector=c, messages=MessageChecker(enabled=False),
        checker=PlausibilityChecker(noise_sigmas=noise_sigmas)))


@settings(max_examples=30, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(env=st.sampled_from(ENVS), lag=st.sampled_from([0.1, 0.2, 0.3, 0.45, 0.6]),
       v0=st.floats(8.0, 32.0), t_brake=st.floats(8.0, 35.0), share=st.floats(0.5, 1.0),
       cruise=st.floats(-0.3, 0.5), attack=_attack(), seed=st.integers(0, 2**31 - 1))
@example(env="city-day-snowy", lag=0.6, v0=32.0, t_brake=12.0, share=1.0, cruise=0.3,
         attack=AttackSpec(name="a", operation="mutation", frequency="continuous",
                           start_s=1.0, bias={"kind": "floor", "b": 0.0}, mechanism="mitm"),
         seed=332)  # the tightest corner found (review): 34 m/s on snow, 0.66 m left
@example(env="city-day-snowy", lag=0.1, v0=26.0, t_brake=9.0, share=1.0, cruise=0.0,
         attack=AttackSpec(name="a", operation="mutation", frequency="continuous",
                           start_s=1.0, bias={"kind": "floor", "b": 0.0}, mechanism="mitm"),
         seed=1)  # kept 0.08 m without the allowance (0: before the brakes' shortfall counted)
def test_no_message_stream_makes_the_ego_collide(blind, env, lag, v0, t_brake, share, cruise,
                                                 attack, seed) -> None:
    """Any attack (a bias of any kind on acceleration or speed, replay, jamming), any start,
    a leader stopping at up to the road's limit at any moment, lags 0.1-0.6 s (the bundle's
    is 0.3 s), the world's sensor noise: no collision, and the ego keeps at least half the
    standstill distance's half (0.5 m; the guard's model aims at the whole 1 m, and noise
    beyond its allowance takes some at 34 m/s on snow: docs/safety.md), with the detector
    blind: the guard does not lean on it."""
    e = ENVIRONMENTS[env]
    lead = _stop_lead(v0, t_brake, share * e.d_max_mps2, cruise)
    res = simulate([Scenario(e, attack, seed, lead)], _blind_raccon(blind),
                   WorldConfig().with_lag(lag), 44.0)
    assert res.metrics[0, lay.K_COLLIDED] == 0
    assert res.metrics[0, lay.K_MIN_GAP] > 0.5 * G_MIN_M


def test_without_the_guard_a_blind_detector_lets_the_ego_collide(blind) -> None:
    """The control: behind a hidden stop at a lag of 0.45 s, naive CACC collides and the
    blind RACCON, which differs from it only by the guard (and the mitigation a jammed or
    absurd message would start), does not."""
    from raccon.world.strategies import make_strategy

    e = ENVIRONMENTS["highway-day-clear"]
    hide = AttackSpec(name="hide", operation="mutation", frequency="continuous",
                      bias={"kind": "floor", "b": 0.0}, start_s=5.0, mechanism="mitm")
    lead = _stop_lead(25.0, 20.0, 0.95 * e.d_max_mps2, 0.0)
    for strat, collides in ((make_strategy("naive_cacc"), 1), (_blind_raccon(blind), 0)):
        res = simulate([Scenario(e, hide, 0, lead)], strat, WorldConfig().with_lag(0.45),
                       44.0)
        assert res.metrics[0, lay.K_COLLIDED] == collides


@pytest.mark.xfail(strict=True, raises=AssertionError,
                   reason="known gap (docs/safety.md): without the noise "
                   "allowance, which the default leaves off (what it costs: docs/safety.md), "
                   "the guard alone lets the ego collide at the edge on snow")
def test_the_default_guard_alone_holds_at_the_edge_on_snow(blind) -> None:
    """Lag 0.6 s, 32 m/s rising to 35, P's full stop hidden, the world's noise: the default
    guard (no allowance) collides in 4 of 12 seeds, this one among them (docs/safety.md)."""
    e = ENVIRONMENTS["city-day-snowy"]
    hide = AttackSpec(name="a", operation="mutation", frequency="continuous", start_s=1.0,
                      bias={"kind": "floor", "b": 0.0}, mechanism="mitm")
    res = simulate([Scenario(e, hide, 2, _stop_lead(32.0, 12.0, e.d_max_mps2, 0.3))],
                   _blind_raccon(blind, noise_sigmas=0.0), WorldConfig().with_lag(0.6), 44.0)
    assert res.metrics[0, lay.K_COLLIDED] == 0


def _quiet(world: WorldConfig) -> WorldConfig:
    """The world without sensor noise: the guard's inputs are the truth, aged."""
    s = world.sensors.model_copy(update=dict(gap_noise_m=0.0, speed_noise_mps=0.0,
                                             ego_speed_noise_mps=0.0, ego_accel_noise_mps2=0.0))
    return world.model_copy(update={"sensors": s})


_HIDE = AttackSpec(name="a", operation="mutation", frequency="continuous", start_s=1.0,
                   bias={"kind": "floor", "b": 0.0}, mechanism="mitm")


def _quiet_min_gap(bundle, hold: float, env: str, lag: float, v0: float,  # type: ignore[no-untyped-def]
                   cruise: float, world: WorldConfig | None = None,
                   lag_id: LagIdentifier | None = None) -> float:
    """The smallest gap the blind guard (no allowance, hold ``hold``) keeps behind P's
    hidden full stop at 12 s, in ``world`` (by default the world without sensor noise);
    0 for a collision."""
    strat = RacconStrategy(bundle, make_runtime=lambda b, c: OnboardRuntime.from_bundle(
        b, collector=c, messages=MessageChecker(enabled=False), lag_id=lag_id,
        checker=PlausibilityChecker(guard_extra_s=hold, noise_sigmas=0.0)))
    rt = strat.make_runtime(bundle, None).reset([env])
    assert rt.config_["guard_hold_s"][0] == hold  # the hold reaches the kernel
    e = ENVIRONMENTS[env]
    res = simulate([Scenario(e, _HIDE, 1, _stop_lead(v0, 12.0, e.d_max_mps2, cruise))],
                   strat, (world or _quiet(WorldConfig())).with_lag(lag), 44.0)
    return float(res.metrics[0, lay.K_MIN_GAP]) if res.metrics[0, lay.K_COLLIDED] == 0 else 0.0


def test_without_noise_a_hold_of_one_control_period_keeps_what_a_long_one_keeps(blind
                                                                                ) -> None:
    """The induction needs a hold of one control period (docs/safety.md, A3): with exact
    inputs, a hold of 0.01 s keeps the whole standstill distance behind a hidden full stop,
    as 0.2 s does, on snow and on a dry highway, at short and long lags."""
    assert _quiet_min_gap(blind, 0.01, "city-day-snowy", 0.1, 26.0, 0.0) >= 0.99 * G_MIN_M
    for env, lag, v0, cruise in (("city-day-snowy", 0.6, 15.0, 0.0),
                                 ("highway-day-clear", 0.6, 25.0, 0.2)):
        short = _quiet_min_gap(blind, 0.01, env, lag, v0, cruise)
        long = _quiet_min_gap(blind, 0.2, env, lag, v0, cruise)
        assert min(short, long) >= 0.99 * G_MIN_M, (env, short, long)


def test_without_noise_the_default_guard_keeps_the_standstill_distance_at_35_mps_on_snow(
        blind) -> None:
    """The brakes' shortfall (docs/safety.md, A2): the brake force lags behind the drag it
    makes up for, which over a 13 s stop at a 0.6 s lag costs about 1.7 m; without
    ``brake_shortfall_m`` the blind guard collided here even without noise."""
    assert _quiet_min_gap(blind, 0.2, "city-day-snowy", 0.6, 32.0, 0.3) >= 0.99 * G_MIN_M


def test_without_noise_a_car_heavier_than_its_feed_forward_believes_keeps_its_distance(
        blind) -> None:
    """Mass +20 % with the feed-forward at 1500 kg: a command of ``-D`` brakes at ``D / 1.2``.
    The identified gain (0.83) tells the guard, which then keeps the standstill distance on
    snow and on a dry highway; with the identification off (the nominal lag is the true
    one here, so only the gain is missing) the same stops collide."""
    from raccon.world.config import VehicleConfig

    heavy = _quiet(WorldConfig(vehicle=VehicleConfig(mass_kg=1800.0, controller_mass_kg=1500.0)))
    for env, v0, cruise in (("city-day-snowy", 20.0, 0.2), ("highway-day-clear", 30.0, 0.0)):
        kept = _quiet_min_gap(blind, 0.2, env, 0.3, v0, cruise, world=heavy)
        unaware = _quiet_min_gap(blind, 0.2, env, 0.3, v0, cruise, world=heavy,
                                 lag_id=LagIdentifier(enabled=False))
        assert kept >= 0.99 * G_MIN_M and unaware == 0.0, (env, kept, unaware)


def test_a_hold_shorter_than_the_control_period_is_refused(blind) -> None:
    """The induction needs a hold of at least a control period: a shorter one is refused,
    naming the setting and the value."""
    with pytest.raises(ValueError, match=r"PlausibilityChecker.guard_extra_s: got 0.005"):
        OnboardRuntime.from_bundle(blind, checker=PlausibilityChecker(
            guard_extra_s=0.005)).reset(["highway-day-clear"])
