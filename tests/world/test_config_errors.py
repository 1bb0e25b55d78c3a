"""World options and environment lists: every error names the field and the value it got."""

from __future__ import annotations

import math
import re
from typing import Any

import numpy as np
import pytest
from pydantic import ValidationError

from raccon.validation_errors import NamedValidationError
from raccon.world.config import MAX_LAG_S, SensorConfig, V2VConfig, VehicleConfig, WorldConfig
from raccon.world.environments import ENVIRONMENTS, Environment, get_environment, parse_env_list

WORLD_CASES: list[tuple[str, dict[str, Any], str]] = [
    # as the CLI builds them: --lag-s, --platoon, --ego-index
    ("lag too large", {"vehicle": {"lag_s": 0.9}},
     "vehicle.lag_s: got 0.9; out of range: must be within (0, 0.75] s (at most 0.75 s: the "
     "CACC loop loses stability as the lag approaches (K_v + T_gap^C K_g)/K_g = 0.79 s)"),
    ("lag zero", {"vehicle": {"lag_s": 0}},
     "vehicle.lag_s: got 0; out of range: must be within (0, 0.75] s"),
    ("platoon too large", {"platoon_size": 40},
     "platoon_size: got 40; out of range: must be within [2, 16]"),
    ("platoon of one", {"platoon_size": 1},
     "platoon_size: got 1; out of range: must be within [2, 16]"),
    ("ego beyond the platoon", {"platoon_size": 3, "ego_index": 5},
     "ego_index: got 5; must be below platoon_size = 3 (the ego is one of vehicles 1..2; 0 is "
     "the leader)"),
    ("ego equal to platoon size", {"platoon_size": 4, "ego_index": 4},
     "ego_index: got 4; must be below platoon_size = 4"),
    ("ego is the leader", {"ego_index": 0},
     "ego_index: got 0; out of range: must be within [1, 15]"),
    ("NaN step", {"dt_s": math.nan},
     "dt_s: got nan; not a finite number: must be within [0.001, 0.05] s"),
    ("step too coarse", {"dt_s": 0.1},
     "dt_s: got 0.1; out of range: must be within [0.001, 0.05] s"),
    ("infinite sensor offset", {"sensors": {"gap_offset_m": -math.inf}},
     "sensors.gap_offset_m: got -inf; not a finite number: must be within [-50, 50] m"),
    ("radar rate", {"sensors": {"radar_hz": 1e-300}},
     "sensors.radar_hz: got 1e-300; out of range: must be within [1, 100] Hz"),
    ("AR(1) rho of 1", {"sensors": {"ar1_rho": 1.0}},
     "sensors.ar1_rho: got 1.0; out of range: must be within [0, 1)"),
    ("unknown noise model", {"sensors": {"noise": "pink"}},
     "sensors.noise: got 'pink'; expected one of 'white', 'ar1'"),
    ("latencies inverted", {"v2v": {"latency_min_s": 0.2, "latency_max_s": 0.1}},
     "v2v.latency_max_s: got 0.1; latency_max_s must be >= latency_min_s = 0.2"),
    ("certain loss", {"v2v": {"loss_prob": 1.0}},
     "v2v.loss_prob: got 1.0; out of range: must be within [0, 1)"),
    ("unknown option", {"vehicle": {"colour": "red"}},
     "vehicle.colour: got 'red'; unknown field 'colour'"),
    ("platoon as text", {"platoon_size": "four"},
     "platoon_size: got 'four'; expected a valid integer, unable to parse string as an "
     "integer"),
]


@pytest.mark.parametrize(("kwargs", "line"), [(k, line) for _, k, line in WORLD_CASES],
                         ids=[c[0] for c in WORLD_CASES])
def test_world_option_errors_name_field_and_value(kwargs: dict[str, Any], line: str) -> None:
    with pytest.raises(NamedValidationError) as exc:
        WorldConfig(**kwargs)
    text = str(exc.value)
    assert text.splitlines()[0] == "invalid world option:"
    assert any(x.strip().startswith(line) for x in text.splitlines()[1:]), text
    # still a pydantic ValidationError (and so a ValueError): callers catching either work
    assert isinstance(exc.value, ValidationError) and isinstance(exc.value, ValueError)
    assert "input_value" not in text and "errors.pydantic.dev" not in text


def test_every_error_gets_a_line() -> None:
    with pytest.raises(ValueError) as exc:
        WorldConfig(dt_s=1.0, platoon_size=99, sensors={"gap_noise_m": -1})
    lines = str(exc.value).splitlines()[1:]
    assert [x.split(":")[0].strip() for x in lines] == ["dt_s", "platoon_size",
                                                        "sensors.gap_noise_m"]


def test_cli_style_construction_names_the_option() -> None:
    """The CLI builds VehicleConfig(lag_s=...) then WorldConfig(platoon_size, ego_index)."""
    with pytest.raises(ValueError, match=r"^invalid vehicle option:\n  lag_s: got 1\.5; "):
        VehicleConfig(lag_s=1.5)
    with pytest.raises(ValueError, match=r"ego_index: got 2; must be below platoon_size = 2"):
        WorldConfig(platoon_size=2, ego_index=2)
    with pytest.raises(ValueError, match=r"^invalid sensor option:\n  radar_hz: got 0; "):
        SensorConfig(radar_hz=0)
    with pytest.raises(ValueError, match=r"^invalid V2V option:\n  rate_hz: got 1000; "):
        V2VConfig(rate_hz=1000)


def test_valid_worlds_still_build() -> None:
    w = WorldConfig(platoon_size=16, ego_index=15, dt_s=0.005,
                    vehicle=VehicleConfig(lag_s=MAX_LAG_S, brake_lag_s=0.1))
    assert w.ego == 15 and w.vehicle.lag_s == MAX_LAG_S
    assert WorldConfig().with_lag(0.2).vehicle.lag_s == 0.2
    assert WorldConfig.model_validate(WorldConfig().model_dump()) == WorldConfig()
    with pytest.raises(ValueError, match=r"lag_s: got 0\.9"):
        WorldConfig().with_lag(0.9)


def test_model_validate_errors_format_too() -> None:
    from raccon.validation_errors import format_validation_error

    with pytest.raises(ValidationError) as exc:
        WorldConfig.model_validate({"vehicle": {"mass_kg": -5}})
    assert format_validation_error(exc.value, "world") == (
        "world:\n  vehicle.mass_kg: got -5; out of range: must be within [100, 100000] kg")


# --------------------------------------------------------------------------- environments


@pytest.mark.parametrize(("value", "parts"), [
    ("moon-day-clear", ["environment list: got 'moon-day-clear'; unknown environment "
                        "'moon-day-clear'; expected 'all' or one of: highway-day-clear"]),
    ("highway-day-clear,hihgway-day-rainy",
     ["environment list: got 'highway-day-clear,hihgway-day-rainy' (item 2 of 2); unknown "
      "environment 'hihgway-day-rainy' (did you mean 'highway-day-rainy'?)"]),
    ("", ["environment list: got ''; no environment given"]),
    (" , ", ["environment list: got ' , '; no environment given"]),
    ("all,city-day-clear", ["environment list: got 'all,city-day-clear'; 'all' cannot be "
                            "combined with other names"]),
    # an empty item is a slip, not a shorter list: refused, naming its position
    ("highway-day-clear,,", ["environment list: got 'highway-day-clear,,' (item 2 of 3); an "
                             "empty name"]),
    ("city-day-clear, ,highway-day-rainy", ["(item 2 of 3); an empty name"]),
    (",city-day-clear", ["(item 1 of 2); an empty name"]),
    (["city-day-clear", 5], ["environment list: got ['city-day-clear', 5] (item 2 of 2); "
                             "unknown environment 5"]),
    (7, ["environment list: got 7; expected a name, a comma-separated list of names, or "
         "'all'"]),
])
def test_env_list_errors_name_the_value(value: Any, parts: list[str]) -> None:
    with pytest.raises(ValueError) as exc:
        parse_env_list(value)
    for part in parts:
        assert part in str(exc.value)


def test_env_list_valid_forms() -> None:
    assert len(parse_env_list("all")) == len(ENVIRONMENTS) == 24
    assert [e.name for e in parse_env_list(" city-day-clear , highway-day-rainy,city-day-clear")
            ] == ["city-day-clear", "highway-day-rainy"]
    assert [e.name for e in parse_env_list(["highway-day-clear"])] == ["highway-day-clear"]


def test_get_environment_names_the_value() -> None:
    with pytest.raises(ValueError, match=r"^environment: got 'x'; unknown environment 'x'; "
                                         r"expected one of: highway-day-clear"):
        get_environment("x")


def test_environment_errors_name_field_and_value() -> None:
    base = ENVIRONMENTS["city-day-clear"].model_dump()
    with pytest.raises(ValueError, match=r"friction_mu: got nan; expected a finite number"):
        Environment(**{**base, "friction_mu": math.nan})
    with pytest.raises(ValueError, match=r"friction_mu: got 2\.0; expected less than or equal "
                                         r"to 1\.2"):
        Environment(**{**base, "friction_mu": 2.0})


# --------------------------------------------------------------------------- bounds


@pytest.mark.parametrize(("value", "why"), [
    (10**400, "out of range: must be within [2, 16]"),  # an int too large for a float
    (-(10**400), "out of range: must be within [2, 16]"),
    (1, "out of range: must be within [2, 16]"),
])
def test_huge_integers_are_out_of_range_not_an_overflow(value: int, why: str) -> None:
    with pytest.raises(ValueError) as exc:
        WorldConfig(platoon_size=value)
    text = str(exc.value)
    assert "platoon_size: got " in text and why in text
    assert len(text.split("got ")[1].split(";")[0]) <= 80  # the value, cut to 80 characters


def test_range_takes_any_int_and_states_exact_int_bounds() -> None:
    from raccon.validation_errors import Range

    seeds = Range(0, 2**63, hi_open=True)
    assert 2**63 - 1 in seeds and 2**63 not in seeds and 10**400 not in seeds
    assert seeds.problem(10**400) == ("out of range: must be within "
                                      "[0, 9223372036854775808)")
    assert seeds.problem(float("nan")) == ("not a finite number: must be within "
                                           "[0, 9223372036854775808)")
    assert Range(1, 1_000_000).text == "[1, 1e6]"  # small bounds keep their short form
    with pytest.raises(ValueError, match=r"^seed: got -1; out of range"):
        seeds.require(-1, "seed")


@pytest.mark.parametrize(("duration", "why"), [
    (math.inf, "not a finite number"), (math.nan, "not a finite number"),
    (1e9, "out of range"), (0.0, "out of range"), (-1.0, "out of range"),
])
def test_drive_durations_are_bounded_at_24_hours(duration: float, why: str) -> None:
    from raccon.world.leader import generate_leader
    from raccon.world.simulation import Scenario, simulate
    from raccon.world.strategies import make_strategy

    env = ENVIRONMENTS["highway-day-clear"]
    expected = "^" + re.escape(f"duration_s: got {duration!r}; {why}: must be within "
                               "(0, 86400] s (at most 24 h)") + "$"
    with pytest.raises(ValueError, match=expected):
        simulate([Scenario(env)], make_strategy("naive_cacc"), duration_s=duration)
    with pytest.raises(ValueError, match=expected):
        generate_leader(env, duration, np.random.default_rng(0))
