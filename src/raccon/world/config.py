"""World parameters: vehicle (ACM), sensors, V2V channel and platoon, as frozen specs.

Defaults and where they come from:

* Vehicle: a 1500 kg mid-size passenger car, C_d A = 0.66 m^2, rolling resistance 0.01, 100 kW
  (Rajamani, *Vehicle Dynamics and Control*, 2nd ed., ch. 4-5; Gillespie, *Fundamentals of
  Vehicle Dynamics*). The ACM's feed-forward inverts the longitudinal model with the mass and
  drag area its controller assumes (``controller_mass_kg``, ``controller_cda_m2``; by default
  the true ones): a load or a roof box the controller does not know makes the car follow its
  commands with a gain and an offset (the generalization suite's mass and drag variants).
  The powertrain and brake respond as first-order lags. Identified time
  constants range from 0.1 s (Ploeg et al. 2011, a Toyota Prius with a low-level controller)
  through 0.2-0.4 s (Xiao and Gao 2011; Rajamani ch. 5) to 0.5 s (Plexe's default engine lag,
  Segata et al. 2014; VENTOS's CACC controller delay). The default ``lag_s = 0.3`` sits in the
  middle; ``--lag-s`` changes it, and attack impact depends strongly on it.
* The closed loop of the CACC law with a first-order lag ``tau`` loses stability as ``tau``
  approaches ``(K_v + T_gap^C K_g) / K_g`` (about 0.79 s), so larger lags are refused.
* Radar: range noise 0.05 m and range-rate noise 0.05 m/s (1 sigma) on the tracker output,
  within long-range automotive radar data sheets (e.g. Bosch LRR4: range accuracy +-0.12 m,
  speed +-0.12 m/s, raw detections) once the tracker has filtered them, and therefore
  correlated in time (AR(1), rho 0.9 per sample: a correlation time of about 0.4 s); sampled
  at 25 Hz normally (F_normal) and 100 Hz on request (F_max). Rain and snow multiply the noise
  (``Environment.radar_noise_factor``). White noise (``noise="white"``) flatters detectors.
* V2V: 10 Hz Basic Safety Messages (SAE J2735/J2945/1), 10-30 ms latency, 2 % random loss
  (DSRC packet error rates at platooning distances), staleness limit 0.5 s (five periods).

Every number has a range (stated in its description and in the error message); a NaN or
infinite value is refused as "not a finite number". Errors name the field and the value:
``WorldConfig(...)`` raises :class:`~raccon.validation_errors.NamedValidationError` (a
pydantic ``ValidationError``, hence a ``ValueError``) whose text is one line per problem, for
example ``vehicle.lag_s: got 0.9; out of range: must be within (0, 0.75] s (the CACC loop
loses stability ...)``.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import (
    ConfigDict,
    Field,
    SerializerFunctionWrapHandler,
    ValidationInfo,
    field_validator,
    model_serializer,
    model_validator,
)

from raccon.validation_errors import NamedErrorsModel, Range
from raccon.world.control import K_G_PER_S2, K_V_PER_S, T_GAP_CACC_S

#: CACC loses stability as the actuator lag approaches this value (s)
LAG_STABILITY_LIMIT_S = (K_V_PER_S + T_GAP_CACC_S * K_G_PER_S2) / K_G_PER_S2
MAX_LAG_S = 0.75
MAX_PLATOON = 16


_LAG_NOTE = (f"at most {MAX_LAG_S} s: the CACC loop loses stability as the lag approaches "
             f"(K_v + T_gap^C K_g)/K_g = {LAG_STABILITY_LIMIT_S:.2f} s")


def _r(lo: float, hi: float, unit: str = "", *, lo_open: bool = False,
       hi_open: bool = False, note: str = "") -> Range:
    return Range(lo, hi, unit, lo_open=lo_open, hi_open=hi_open, note=note)


class _Spec(NamedErrorsModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)
    error_header = "invalid world option"


class VehicleConfig(_Spec):
    error_header = "invalid vehicle option"

    mass_kg: Annotated[float, _r(100, 100_000, "kg")] = Field(
        1500.0, description="vehicle mass, within [100, 100000] kg")
    cda_m2: Annotated[float, _r(0, 20, "m^2", lo_open=True)] = Field(
        0.66, description="drag coefficient x frontal area, within (0, 20] m^2")
    rolling_resistance: Annotated[float, _r(0, 0.1, hi_open=True)] = Field(
        0.01, description="rolling resistance coefficient, within [0, 0.1)")
    power_w: Annotated[float, _r(1_000, 1e7, "W")] = Field(
        100_000.0, description="engine power, within [1000, 1e7] W")
    max_drive_accel_mps2: Annotated[float, _r(0, 20, "m/s^2", lo_open=True)] = Field(
        3.5, description="largest drive acceleration, within (0, 20] m/s^2")
    length_m: Annotated[float, _r(0, 50, "m", lo_open=True)] = Field(
        4.5, description="vehicle length, within (0, 50] m")
    lag_s: Annotated[float, _r(0, MAX_LAG_S, "s", lo_open=True, note=_LAG_NOTE)] = Field(
        0.3, description=f"powertrain time constant, within (0, {MAX_LAG_S}] s ({_LAG_NOTE})")
    brake_lag_s: Annotated[float, _r(0, MAX_LAG_S, "s", lo_open=True, note=_LAG_NOTE)] | None = (
        Field(None, description=f"brake time constant, within (0, {MAX_LAG_S}] s; default "
              "lag_s"))
    controller_mass_kg: Annotated[float, _r(100, 100_000, "kg")] | None = Field(
        None, description="the mass the ACM's feed-forward assumes, within [100, 100000] kg; "
        "default mass_kg (an unmodelled load makes them differ)")
    controller_cda_m2: Annotated[float, _r(0, 20, "m^2", lo_open=True)] | None = Field(
        None, description="the drag area the ACM's feed-forward assumes, within (0, 20] m^2; "
        "default cda_m2 (a roof box makes them differ)")

    @property
    def controller_mass(self) -> float:
        return self.mass_kg if self.controller_mass_kg is None else self.controller_mass_kg

    @property
    def controller_cda(self) -> float:
        return self.cda_m2 if self.controller_cda_m2 is None else self.controller_cda_m2


class SensorConfig(_Spec):
    error_header = "invalid sensor option"

    gap_noise_m: Annotated[float, _r(0, 10, "m")] = Field(
        0.05, description="radar range noise (1 sigma), within [0, 10] m")
    speed_noise_mps: Annotated[float, _r(0, 10, "m/s")] = Field(
        0.05, description="radar range-rate noise (1 sigma), within [0, 10] m/s")
    noise: Literal["white", "ar1"] = "ar1"
    ar1_rho: Annotated[float, _r(0, 1, hi_open=True)] = Field(
        0.9, description="AR(1) correlation per radar sample, within [0, 1)")
    gap_offset_m: Annotated[float, _r(-50, 50, "m")] = Field(
        0.0, description="radar range bias, within [-50, 50] m")
    speed_offset_mps: Annotated[float, _r(-50, 50, "m/s")] = Field(
        0.0, description="radar range-rate bias, within [-50, 50] m/s")
    radar_hz: Annotated[float, _r(1, 100, "Hz")] = Field(
        25.0, description="normal radar rate, within [1, 100] Hz")
    radar_max_hz: Annotated[float, _r(1, 100, "Hz")] = Field(
        100.0, description="radar rate on request, within [1, 100] Hz")
    ego_speed_noise_mps: Annotated[float, _r(0, 10, "m/s")] = Field(
        0.02, description="ego speed sensor noise, within [0, 10] m/s")
    ego_accel_noise_mps2: Annotated[float, _r(0, 10, "m/s^2")] = Field(
        0.05, description="ego accelerometer noise, within [0, 10] m/s^2")
    reported_accel_offset_mps2: Annotated[float, _r(-20, 20, "m/s^2")] = Field(
        0.0, description="bias of the acceleration a vehicle reports, within [-20, 20] m/s^2")
    reported_accel_noise_mps2: Annotated[float, _r(0, 10, "m/s^2")] = Field(
        0.02, description="noise of the acceleration a vehicle reports, within [0, 10] m/s^2")


class V2VConfig(_Spec):
    error_header = "invalid V2V option"

    rate_hz: Annotated[float, _r(1, 100, "Hz")] = Field(
        10.0, description="message rate, within [1, 100] Hz")
    latency_min_s: Annotated[float, _r(0, 1, "s")] = Field(
        0.01, description="shortest latency, within [0, 1] s")
    latency_max_s: Annotated[float, _r(0, 1, "s")] = Field(
        0.03, description="longest latency, at least latency_min_s, within [0, 1] s")
    loss_prob: Annotated[float, _r(0, 1, hi_open=True)] = Field(
        0.02, description="random loss probability, within [0, 1)")
    staleness_s: Annotated[float, _r(0.01, 60, "s")] = Field(
        0.5, description="age beyond which the last message is stale, within [0.01, 60] s")
    capacity_hz: Annotated[float, _r(1, 1e6, "Hz")] = Field(
        1000.0, description="channel capacity in packets per second, within [1, 1e6] Hz")

    @field_validator("latency_max_s")
    @classmethod
    def _check_latency(cls, value: float, info: ValidationInfo) -> float:
        low = info.data.get("latency_min_s")
        if low is not None and value < low:
            raise ValueError(f"latency_max_s must be >= latency_min_s = {low!r}")
        return value


class WorldConfig(_Spec):
    dt_s: Annotated[float, _r(0.001, 0.05, "s")] = Field(
        0.01, description="control step, within [0.001, 0.05] s")
    platoon_size: Annotated[int, _r(2, MAX_PLATOON)] = Field(
        2, description=f"vehicles in the string, leader included, within [2, {MAX_PLATOON}]")
    ego_index: Annotated[int, _r(1, MAX_PLATOON - 1)] | None = Field(
        None, description="index of the ego (0 is the leader), below platoon_size; default 1")
    strategy_drives: Literal["ego", "all"] = Field(
        "ego", description="the followers the strategy drives: 'ego' (the others run naive "
        "CACC) or 'all' (every follower, each on its own sensors and messages)")
    vehicle: VehicleConfig = VehicleConfig()
    sensors: SensorConfig = SensorConfig()
    v2v: V2VConfig = V2VConfig()

    @field_validator("ego_index")
    @classmethod
    def _check_ego(cls, value: int | None, info: ValidationInfo) -> int | None:
        size = info.data.get("platoon_size")
        if value is not None and size is not None and value >= size:
            raise ValueError(f"must be below platoon_size = {size} (the ego is one of "
                             f"vehicles 1..{size - 1}; 0 is the leader)")
        return value

    @model_serializer(mode="wrap")
    def _dump(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
        # a world saved in a bundle or a data set drives the ego alone: written without
        # ``strategy_drives``, so that a reader that predates it still loads the file
        out: dict[str, Any] = handler(self)
        if out.get("strategy_drives") == "ego":
            del out["strategy_drives"]
        return out

    @property
    def ego(self) -> int:
        """Index of the ego in the string (0 is the leader); default the first follower."""
        return self.ego_index if self.ego_index is not None else 1

    @property
    def rows_per_scenario(self) -> int:
        """The strategy's observation rows per scenario: 1 (the ego) or every follower."""
        return self.platoon_size - 1 if self.strategy_drives == "all" else 1

    @property
    def ego_row(self) -> int:
        """The ego's row among a scenario's rows."""
        return self.ego - 1 if self.strategy_drives == "all" else 0

    def drives(self, j: int) -> bool:
        """Does the strategy drive vehicle ``j`` of the string?"""
        return j == self.ego or (self.strategy_drives == "all" and j >= 1)

    def with_lag(self, lag_s: float) -> WorldConfig:
        return self.model_copy(update={"vehicle": VehicleConfig(
            **{**self.vehicle.model_dump(), "lag_s": lag_s})})


#: the sensor noises a variant's ``noise_factor`` multiplies
NOISE_FIELDS = ("gap_noise_m", "speed_noise_mps", "ego_speed_noise_mps",
                "ego_accel_noise_mps2", "reported_accel_noise_mps2")


class WorldVariant(_Spec):
    """A named change of the world a campaign's runs also drive in (the generalization
    suite): field overrides of ``vehicle``, ``sensors`` and ``v2v``, and ``noise_factor``,
    which multiplies every sensor noise (radar range and range rate, own speed and
    acceleration, the reported acceleration) after the overrides. Applied to the world the
    command runs in (``--lag-s`` and the rest), and validated like it: an override out of
    range is refused with the field and the value."""

    error_header = "invalid world variant"

    name: str = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9._+-]+$",
                      description="the variant's name (letters, digits, . _ + -); "
                      "'nominal' only for no change")
    noise_factor: Annotated[float, _r(0, 100)] = Field(
        1.0, description="factor on every sensor noise, within [0, 100]")
    vehicle: dict[str, float | None] = Field(default_factory=dict)
    sensors: dict[str, float | str] = Field(default_factory=dict)
    v2v: dict[str, float] = Field(default_factory=dict)

    @field_validator("vehicle", "sensors", "v2v")
    @classmethod
    def _known(cls, value: dict[str, object], info: ValidationInfo) -> dict[str, object]:
        models: dict[str, type[_Spec]] = {"vehicle": VehicleConfig, "sensors": SensorConfig,
                                          "v2v": V2VConfig}
        known = sorted(models[str(info.field_name)].model_fields)
        unknown = sorted(set(value) - set(known))
        if unknown:
            raise ValueError(f"unknown field(s) {unknown}; known: {known}")
        return value

    def apply(self, base: WorldConfig) -> WorldConfig:
        """``base`` with this variant's changes (raises the world's own named errors)."""
        sensors = {**base.sensors.model_dump(), **self.sensors}
        for f in NOISE_FIELDS:
            if not isinstance(sensors[f], (int, float)):
                raise ValueError(f"sensors.{f}: got {sensors[f]!r}; expected a number")
            sensors[f] = float(sensors[f]) * self.noise_factor
        return WorldConfig(**{**base.model_dump(),
                              "vehicle": {**base.vehicle.model_dump(), **self.vehicle},
                              "sensors": sensors,
                              "v2v": {**base.v2v.model_dump(), **self.v2v}})

    @model_validator(mode="after")
    def _applies(self) -> WorldVariant:
        if self.name == "nominal" and (self.vehicle or self.sensors or self.v2v
                                       or self.noise_factor != 1.0):
            raise ValueError("the name 'nominal' is reserved for the unchanged world")
        try:  # checked against the default world now, against the real base when applied
            self.apply(WorldConfig())
        except ValueError as err:
            detail = "; ".join(x.strip() for x in str(err).splitlines()[1:]) or str(err)
            raise ValueError(f"does not apply: {detail}") from None
        return self
