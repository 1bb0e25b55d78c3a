"""The 24 driving environments of the paper (section V-A): terrain x weather x time of day.

Each environment is a frozen, validated spec. It sets the road friction (and with it the
deceleration capability ``d_max_mps2`` shared by the ego and the preceding vehicle), the
speed regime and events of the preceding vehicle's driving, wind disturbances and the
radar noise multiplier.

Sources for the defaults:

* Tyre-road friction: dry asphalt 0.8-0.9, wet 0.5-0.6, packed snow 0.2-0.3 (Wong,
  *Theory of Ground Vehicles*, 4th ed., table 1.3; Rajamani, *Vehicle Dynamics and Control*,
  2nd ed., ch. 13). The achievable deceleration is taken as 0.9 * mu * g (brake efficiency).
* Speed limits: 29 m/s (105 km/h) highway, 17 m/s (60 km/h) suburban arterial, 13.9 m/s
  (50 km/h) city. Weather speed reductions after FHWA's *Road Weather Management* figures
  (free-flow speed -3 to -13 % in rain, -5 to -40 % in snow); night -5 %.
* Signal spacing: 250 m (city grid) and 600 m (suburban arterials).
* Event rates were checked against the real leaders in ``shared/data/real`` (``raccon data
  validate``): CARMA's 34 minutes of highway driving hold no deceleration beyond -3 m/s^2, so
  hard braking is rare here (2.4 per hour on the highway, 6 per hour in the city); the
  attack suites exercise hard and emergency braking on purpose.
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable
from typing import Any, Literal

from pydantic import ConfigDict, Field

from raccon.validation_errors import NamedErrorsModel, short_repr

GRAVITY_MPS2 = 9.81
BRAKE_EFFICIENCY = 0.9

Terrain = Literal["highway", "suburban", "city"]
Weather = Literal["clear", "windy", "snowy", "rainy"]
TimeOfDay = Literal["day", "night"]

TERRAINS: tuple[Terrain, ...] = ("highway", "suburban", "city")
WEATHERS: tuple[Weather, ...] = ("clear", "windy", "snowy", "rainy")
TIMES: tuple[TimeOfDay, ...] = ("day", "night")


class Environment(NamedErrorsModel):
    """One driving environment. Units are in the field names; errors name field and value."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)
    error_header = "invalid environment"

    name: str
    index: int = Field(ge=0)
    terrain: Terrain
    weather: Weather
    time_of_day: TimeOfDay
    friction_mu: float = Field(gt=0.05, le=1.2)
    speed_limit_mps: float = Field(gt=0)
    speed_factor: float = Field(gt=0, le=1.2)
    signal_spacing_m: float | None = Field(default=None, gt=0)
    red_light_prob: float = Field(ge=0, le=1)
    stop_and_go_rate_per_min: float = Field(ge=0)
    hard_brake_rate_per_min: float = Field(ge=0)
    emergency_brake_share: float = Field(ge=0, le=1)
    wind_gust_std_mps: float = Field(ge=0)
    radar_noise_factor: float = Field(gt=0)
    comfort_accel_mps2: float = Field(gt=0)
    comfort_decel_mps2: float = Field(gt=0)

    @property
    def d_max_mps2(self) -> float:
        """Maximum deceleration the road allows (m/s^2), the same for both vehicles."""
        return BRAKE_EFFICIENCY * self.friction_mu * GRAVITY_MPS2

    @property
    def cruise_speed_mps(self) -> float:
        return self.speed_limit_mps * self.speed_factor

    def describe(self) -> dict[str, float | str | None]:
        d = self.model_dump()
        d["d_max_mps2"] = round(self.d_max_mps2, 3)
        d["cruise_speed_mps"] = round(self.cruise_speed_mps, 3)
        return d


_TERRAIN: dict[str, dict[str, Any]] = {
    # speed limit, signal spacing, red-light probability, stop-and-go waves/min, hard brakes/min
    "highway": dict(speed_limit_mps=29.0, signal_spacing_m=None, red_light_prob=0.0,
                    stop_and_go_rate_per_min=0.05, hard_brake_rate_per_min=0.04),
    "suburban": dict(speed_limit_mps=17.0, signal_spacing_m=600.0, red_light_prob=0.45,
                     stop_and_go_rate_per_min=0.2, hard_brake_rate_per_min=0.08),
    "city": dict(speed_limit_mps=13.9, signal_spacing_m=250.0, red_light_prob=0.5,
                 stop_and_go_rate_per_min=0.4, hard_brake_rate_per_min=0.1),
}
_WEATHER: dict[str, dict[str, Any]] = {
    # friction, speed factor, wind gust std, radar noise factor, comfort accel scale
    "clear": dict(friction_mu=0.9, speed_factor=1.0, wind_gust_std_mps=0.5,
                  radar_noise_factor=1.0, comfort=1.0),
    "windy": dict(friction_mu=0.85, speed_factor=0.95, wind_gust_std_mps=4.0,
                  radar_noise_factor=1.1, comfort=0.95),
    "rainy": dict(friction_mu=0.55, speed_factor=0.88, wind_gust_std_mps=1.5,
                  radar_noise_factor=1.5, comfort=0.85),
    "snowy": dict(friction_mu=0.3, speed_factor=0.7, wind_gust_std_mps=1.5,
                  radar_noise_factor=2.0, comfort=0.6),
}
_TIME: dict[str, dict[str, Any]] = {
    "day": dict(speed_factor=1.0, hard_brake_scale=1.0, comfort=1.0),
    "night": dict(speed_factor=0.95, hard_brake_scale=1.4, comfort=0.9),
}


def _build() -> dict[str, Environment]:
    envs: dict[str, Environment] = {}
    index = 0
    for terrain in TERRAINS:
        for time_of_day in TIMES:
            for weather in WEATHERS:
                t, w, n = _TERRAIN[terrain], _WEATHER[weather], _TIME[time_of_day]
                name = f"{terrain}-{time_of_day}-{weather}"
                comfort = float(w["comfort"]) * float(n["comfort"])
                envs[name] = Environment(
                    name=name,
                    index=index,
                    terrain=terrain,
                    weather=weather,
                    time_of_day=time_of_day,
                    friction_mu=w["friction_mu"],
                    speed_limit_mps=t["speed_limit_mps"],
                    speed_factor=float(w["speed_factor"]) * float(n["speed_factor"]),
                    signal_spacing_m=t["signal_spacing_m"],
                    red_light_prob=t["red_light_prob"],
                    stop_and_go_rate_per_min=t["stop_and_go_rate_per_min"],
                    hard_brake_rate_per_min=float(t["hard_brake_rate_per_min"])
                    * float(n["hard_brake_scale"]),
                    emergency_brake_share=0.15,
                    wind_gust_std_mps=w["wind_gust_std_mps"],
                    radar_noise_factor=w["radar_noise_factor"],
                    comfort_accel_mps2=2.4 * comfort,
                    comfort_decel_mps2=2.5 * comfort,
                )
                index += 1
    return envs


ENVIRONMENTS: dict[str, Environment] = _build()


def _unknown(name: object, allow_all: bool = True) -> str:
    close = difflib.get_close_matches(name, list(ENVIRONMENTS), n=1, cutoff=0.8) if (
        isinstance(name, str)) else []
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    expected = "'all' or one of" if allow_all else "one of"
    return (f"unknown environment {short_repr(name)}{hint}; expected {expected}: "
            f"{', '.join(ENVIRONMENTS)}")


def get_environment(name: str) -> Environment:
    """Look an environment up by name (``terrain-time-weather``).

    Raises ``ValueError`` naming the value, a close match and the known names.
    """
    try:
        return ENVIRONMENTS[name]
    except (KeyError, TypeError):
        raise ValueError(f"environment: got {short_repr(name)}; {_unknown(name, False)}"
                         ) from None


def radar_noise_table() -> dict[str, float]:
    """Per environment, the factor on the radar noise (what a bundle made now records as its
    sensor model: the vehicle reads it from there, never from this table)."""
    return {name: env.radar_noise_factor for name, env in ENVIRONMENTS.items()}


def parse_env_list(value: str | Iterable[str]) -> list[Environment]:
    """Parse ``all``, one name, or a comma-separated list of names (or an iterable of names).

    Raises ``ValueError`` as ``environment list: got VALUE; reason`` (the whole value, then
    the item at fault): empty, an empty item (``a,,b``, ``a,``), an unknown or non-string
    name, or ``all`` mixed with names.
    """
    if isinstance(value, str):
        items: list[Any] = [v.strip() for v in value.split(",")]
        if not any(items):
            items = []  # "" or " , ": nothing given (below)
        blank = [i for i, v in enumerate(items) if not v]
        if blank:  # "a,,b" or "a,": a slip, not a shorter list
            raise ValueError(f"environment list: got {short_repr(value)} (item {blank[0] + 1} "
                             f"of {len(items)}); an empty name; use a name, a comma-separated "
                             "list, or 'all'")
    else:
        try:
            items = list(value)
        except TypeError:
            raise ValueError(f"environment list: got {short_repr(value)}; expected a name, a "
                             "comma-separated list of names, or 'all'") from None
    got = f"environment list: got {short_repr(value)}"
    if not items:
        raise ValueError(f"{got}; no environment given; use a name, a comma-separated list, "
                         "or 'all'")
    if items == ["all"]:
        return list(ENVIRONMENTS.values())
    out: list[Environment] = []
    for i, item in enumerate(items):
        if item == "all":
            raise ValueError(f"{got}; 'all' cannot be combined with other names")
        if not isinstance(item, str) or item not in ENVIRONMENTS:
            where = f" (item {i + 1} of {len(items)})" if len(items) > 1 else ""
            raise ValueError(f"{got}{where}; {_unknown(item)}")
        env = ENVIRONMENTS[item]
        if env not in out:
            out.append(env)
    return out
