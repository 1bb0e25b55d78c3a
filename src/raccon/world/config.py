"""World parameters: vehicle (ACM), sensors, V2V channel and platoon, as frozen specs.

Defaults and where they come from:

* Vehicle: a 1500 kg mid-size passenger car, C_d A = 0.66 m^2, rolling resistance 0.01, 100 kW
  (Rajamani, *Vehicle Dynamics and Control*, 2nd ed., ch. 4-5; Gillespie, *Fundamentals of
  Vehicle Dynamics*). The powertrain and brake respond as first-order lags. Identified time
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
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from raccon.world.control import K_G_PER_S2, K_V_PER_S, T_GAP_CACC_S

#: CACC loses stability as the actuator lag approaches this value (s)
LAG_STABILITY_LIMIT_S = (K_V_PER_S + T_GAP_CACC_S * K_G_PER_S2) / K_G_PER_S2
MAX_LAG_S = 0.75


class _Spec(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class VehicleConfig(_Spec):
    mass_kg: float = Field(1500.0, gt=0)
    cda_m2: float = Field(0.66, gt=0)
    rolling_resistance: float = Field(0.01, ge=0, lt=0.1)
    power_w: float = Field(100_000.0, gt=0)
    max_drive_accel_mps2: float = Field(3.5, gt=0)
    length_m: float = Field(4.5, gt=0)
    lag_s: float = Field(0.3, gt=0)
    brake_lag_s: float | None = Field(None, gt=0)

    @model_validator(mode="after")
    def _check_lag(self) -> VehicleConfig:
        for name, value in (("lag_s", self.lag_s), ("brake_lag_s", self.brake_lag_s)):
            if value is not None and value > MAX_LAG_S:
                raise ValueError(
                    f"{name}={value} s is too large: the CACC loop loses stability as the lag "
                    f"approaches (K_v + T_gap^C K_g)/K_g = {LAG_STABILITY_LIMIT_S:.2f} s; "
                    f"use at most {MAX_LAG_S} s"
                )
        return self


class SensorConfig(_Spec):
    gap_noise_m: float = Field(0.05, ge=0)
    speed_noise_mps: float = Field(0.05, ge=0)
    noise: Literal["white", "ar1"] = "ar1"
    ar1_rho: float = Field(0.9, ge=0, lt=1)
    gap_offset_m: float = 0.0
    speed_offset_mps: float = 0.0
    radar_hz: float = Field(25.0, gt=0, le=100)
    radar_max_hz: float = Field(100.0, gt=0, le=100)
    ego_speed_noise_mps: float = Field(0.02, ge=0)
    ego_accel_noise_mps2: float = Field(0.05, ge=0)
    reported_accel_offset_mps2: float = 0.0
    reported_accel_noise_mps2: float = Field(0.02, ge=0)


class V2VConfig(_Spec):
    rate_hz: float = Field(10.0, gt=0, le=100)
    latency_min_s: float = Field(0.01, ge=0)
    latency_max_s: float = Field(0.03, ge=0)
    loss_prob: float = Field(0.02, ge=0, lt=1)
    staleness_s: float = Field(0.5, gt=0)
    capacity_hz: float = Field(1000.0, gt=0)

    @model_validator(mode="after")
    def _check_latency(self) -> V2VConfig:
        if self.latency_max_s < self.latency_min_s:
            raise ValueError("latency_max_s must be >= latency_min_s")
        return self


class WorldConfig(_Spec):
    dt_s: float = Field(0.01, gt=0, le=0.05)
    platoon_size: int = Field(2, ge=2, le=16)
    ego_index: int | None = Field(None, ge=1)
    vehicle: VehicleConfig = VehicleConfig()
    sensors: SensorConfig = SensorConfig()
    v2v: V2VConfig = V2VConfig()

    @model_validator(mode="after")
    def _check_ego(self) -> WorldConfig:
        if self.ego_index is not None and self.ego_index >= self.platoon_size:
            raise ValueError(
                f"ego_index={self.ego_index} must be below platoon_size={self.platoon_size}"
            )
        return self

    @property
    def ego(self) -> int:
        """Index of the ego in the string (0 is the leader); default the first follower."""
        return self.ego_index if self.ego_index is not None else 1

    def with_lag(self, lag_s: float) -> WorldConfig:
        return self.model_copy(update={"vehicle": VehicleConfig(
            **{**self.vehicle.model_dump(), "lag_s": lag_s})})
