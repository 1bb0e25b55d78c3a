"""RACCON on board (Algorithm 1), composed from its components.

:class:`OnboardRuntime` takes a Predictor, a Comparator, a Response Estimator, a
Plausibility Checker and a Mitigator (and optionally a Data Collector) by injection, so an
experiment swaps one by passing another; :meth:`OnboardRuntime.from_bundle` builds the
standard composition from a model bundle. It knows only what a vehicle knows: its sensors and
messages (the observation rows of :mod:`raccon.world.layout`), the environment class it
drives in, and its bundle, which also gives the nominal vehicle and sensor model (actuator
lag, radar rates and noise) the filter and the stopping guard are set up for; never the
simulator's true parameters.

:meth:`reset` allocates the batch state (batch size 1 on a vehicle, thousands in a
campaign); :meth:`step` runs the compiled step (:mod:`raccon.onboard.kernel`) and returns the
acceleration command. It never imports torch.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from raccon.onboard import kernel as K
from raccon.onboard.bundle import ModelBundle
from raccon.onboard.collector import DataCollector
from raccon.onboard.comparator import Comparator, noise_scale_of
from raccon.onboard.features import HISTORY_STEPS, N_PAPER, N_TRUSTED
from raccon.onboard.filters import filter_gains
from raccon.onboard.lag_id import LagIdentifier, lag_alphas
from raccon.onboard.message_checks import MessageChecker
from raccon.onboard.mitigator import CHOICES, Mitigator
from raccon.onboard.mlp import hidden_width
from raccon.onboard.plausibility import PlausibilityChecker
from raccon.onboard.predictor import (
    NotFittedError,
    Predictor,
    PredictorLike,
    ResponseEstimator,
    compiled_params,
)
from raccon.world import layout as lay
from raccon.world.kernel_constants import AIR_DENSITY, GRAVITY

STRATEGY_RACCON = "raccon"
STRATEGY_DEGRADE = "degrade_acc"
#: the paper's design: its Predictor (the previous step's COMP inputs), the Comparator and
#: the Mitigator with the Plausibility Checker's candidates, and none of v2's additions (no
#: Message Checker, no stopping guard, the bundle's nominal lag). It keeps the deviations the
#: paper's text needs to run at all, listed in :mod:`raccon.onboard.mitigator` (a Kalman
#: filter for ``a_P``, a smooth ACC fallback, the bound on a message's braking) and the
#: sensor checks (a non-finite or absurd reading is refused, a long outage brakes)
STRATEGY_PAPER = "raccon_paper"
MODES = (STRATEGY_RACCON, STRATEGY_DEGRADE, STRATEGY_PAPER)


def warm_kernels() -> None:
    """Compile the on-board step in this process (or load it from numba's on-disk cache),
    with the array types :meth:`OnboardRuntime.reset` gives it. A worker pool runs this in
    a process of its own while the parent warms the world's engine
    (:func:`raccon.world.executor.register_warm_up`), so that the workers load the step
    rather than each compiling it (23 s here on a cold cache); a test holds that a runtime's
    steps then compile nothing more. Only the fused step: the split one
    (:func:`~raccon.onboard.kernel.features_kernel`, for an experiment's own Predictor)
    would double the compilation for what few runs use."""
    from raccon.onboard.filters import N_GAINS
    from raccon.onboard.mlp import MLP

    B = 1
    net = MLP((np.zeros((N_TRUSTED, 1)), np.zeros((1, 1))), (np.zeros(1), np.zeros(1)),
              np.zeros(N_TRUSTED), np.ones(N_TRUSTED), 0.0, 1.0).pack()
    obs = np.zeros((B, lay.N_O))
    S, C, OUT = np.zeros(B, K.STATE_DTYPE), np.zeros(1, K.CONFIG_DTYPE), np.zeros(B, K.OUT_DTYPE)
    C["dt_s"] = 0.01
    G, H = np.zeros((B, N_GAINS)), np.zeros((HISTORY_STEPS, B))
    XT, XP, HB = np.zeros((B, N_TRUSTED)), np.zeros((B, N_PAPER)), np.zeros(hidden_width(net))
    K.onboard_step(obs, S, C, G, H, net, net, OUT, XT, XP, HB)


@dataclass(frozen=True)
class SensorModel:
    """The nominal vehicle and sensor model the runtime is set up for (from the bundle)."""

    dt_s: float  # control period
    lag_s: float  # nominal actuator lag (the stopping guard's model builds on it)
    radar_hz: float
    radar_max_hz: float
    gap_noise_m: float  # radar gap noise before the environment's factor
    speed_noise_mps: float
    jerk_psd: float  # the Kalman filter's white-jerk density
    #: per environment, the factor on the radar noise (the radar's datasheet degradation)
    radar_noise_factor: Mapping[str, float]
    #: the vehicle's nominal drive limits (the lag identification's linear range)
    drive_accel_mps2: float = 3.5
    power_per_kg: float = 100_000.0 / 1500.0
    ego_speed_noise_mps: float = 0.02  # the own speed sensor's noise
    drag_per_kg: float = 0.5 * 1.225 * 0.66 / 1500.0  # 0.5 rho C_d A / m (1/m)
    rolling_mps2: float = 0.01 * 9.81  # rolling resistance x g

    @classmethod
    def from_bundle(cls, bundle: ModelBundle) -> SensorModel:
        w = bundle.world
        return cls(dt_s=w.dt_s, lag_s=w.vehicle.lag_s, radar_hz=w.sensors.radar_hz,
                   radar_max_hz=w.sensors.radar_max_hz, gap_noise_m=w.sensors.gap_noise_m,
                   speed_noise_mps=w.sensors.speed_noise_mps, jerk_psd=bundle.kalman_jerk_psd,
                   radar_noise_factor=bundle.radar_noise_factor,
                   drive_accel_mps2=w.vehicle.max_drive_accel_mps2,
                   power_per_kg=w.vehicle.power_w / w.vehicle.controller_mass,
                   ego_speed_noise_mps=w.sensors.ego_speed_noise_mps,
                   drag_per_kg=(0.5 * AIR_DENSITY * w.vehicle.controller_cda
                                / w.vehicle.controller_mass),
                   rolling_mps2=w.vehicle.rolling_resistance * GRAVITY)

    def noise_factors(self, envs: Sequence[str]) -> np.ndarray:
        """The radar noise factors of the rows of a batch, by environment name."""
        missing = sorted({e for e in envs if e not in self.radar_noise_factor})
        if missing:
            raise ValueError(f"the sensor model has no radar noise factor for environment(s) "
                             f"{missing}; known: {sorted(self.radar_noise_factor)}")
        return np.array([self.radar_noise_factor[e] for e in envs], float)


class OnboardRuntime:
    """RACCON (or, with ``Mitigator(degrade=True)``, degrade-to-ACC) for a batch of egos."""

    def __init__(self, predictor: PredictorLike, comparator: Comparator,
                 estimator: PredictorLike, checker: PlausibilityChecker,
                 mitigator: Mitigator, sensors: SensorModel,
                 collector: DataCollector | None = None,
                 messages: MessageChecker | None = None,
                 lag_id: LagIdentifier | None = None) -> None:
        self.predictor = predictor
        self.comparator = comparator
        self.estimator = estimator
        self.checker = checker
        self.mitigator = mitigator
        self.sensors = sensors
        self.collector = collector
        self.messages = messages if messages is not None else MessageChecker()
        self.lag_id = lag_id if lag_id is not None else LagIdentifier()

    @classmethod
    def from_bundle(cls, bundle: ModelBundle, predictor: str | None = None,
                    mode: str = STRATEGY_RACCON, mitigator: Mitigator | None = None,
                    checker: PlausibilityChecker | None = None,
                    collector: DataCollector | None = None,
                    messages: MessageChecker | None = None,
                    lag_id: LagIdentifier | None = None) -> OnboardRuntime:
        """The standard composition: the bundle's Predictor (``paper`` or ``trusted``; by
        default the bundle's), its Comparator thresholds and Response Estimator."""
        if mode not in MODES:
            raise ValueError(f"unknown runtime mode {mode!r}; expected one of "
                             f"{', '.join(map(repr, MODES))}")
        if mode == STRATEGY_PAPER:
            predictor = predictor or "paper"
            messages = messages or MessageChecker(enabled=False)
            lag_id = lag_id or LagIdentifier(enabled=False)
            checker = checker or PlausibilityChecker(guard_enabled=False)
            on = [name for name, part in (("MessageChecker", messages.enabled),
                                          ("LagIdentifier", lag_id.enabled),
                                          ("PlausibilityChecker.guard_enabled",
                                           checker.guard_enabled)) if part]
            if on:
                raise ValueError(f"mode {STRATEGY_PAPER!r} is the paper's design, without "
                                 f"v2's additions; got {', '.join(on)} enabled (use mode "
                                 f"{STRATEGY_RACCON!r} for them)")
        name = predictor or bundle.default_predictor
        if name not in ("paper", "trusted"):
            raise ValueError(f"unknown predictor {name!r}; expected 'paper' or 'trusted'")
        pred = Predictor.from_network(bundle.models[name], name,  # type: ignore[arg-type]
                                      bundle.target(name))  # type: ignore[arg-type]
        est = ResponseEstimator.from_network(bundle.models["response_estimator"], "trusted",
                                             bundle.target("response_estimator"))  # type: ignore[arg-type]
        comp = bundle.comparator(name)
        mit = mitigator or Mitigator()
        if mode == STRATEGY_DEGRADE and not mit.degrade:
            mit = Mitigator(**{**mit.get_params(), "degrade": True})
        return cls(pred, comp, est, checker or PlausibilityChecker(), mit,
                   SensorModel.from_bundle(bundle), collector, messages, lag_id)

    # ------------------------------------------------------------------ batch state
    def reset(self, envs: Sequence[str]) -> OnboardRuntime:
        """Allocate the state of a batch whose rows drive in the environments ``envs``."""
        B = len(envs)
        sen = self.sensors
        coll = self.collector
        if coll is not None and (len(coll.vehicle_ids) != B or list(coll.envs) != list(envs)):
            raise ValueError(f"the Data Collector records {len(coll.vehicle_ids)} vehicles in "
                             f"{list(coll.envs)}; this batch has {B} rows in {list(envs)}")
        factors = sen.noise_factors(envs)
        self.state_ = np.zeros(B, K.STATE_DTYPE)
        self.state_["threshold"] = self.comparator.threshold_for(envs)
        self.state_["lag_gain"] = 1.0  # the brakes deliver what is asked, until identified
        self.state_["lag_share"] = 1.0
        self.state_["noise_ref"], self.state_["jerk_ref"] = self.comparator.reference_for(envs)
        k = self.checker.noise_sigmas
        self.state_["allow_vp_mps"] = k * sen.speed_noise_mps * factors
        self.gains_ = filter_gains(sen.dt_s, sen.radar_hz, sen.radar_max_hz,
                                   sen.gap_noise_m * factors, sen.speed_noise_mps * factors,
                                   sen.jerk_psd)
        self.hist_ = np.zeros((HISTORY_STEPS, B))
        self.out_ = np.zeros(B, K.OUT_DTYPE)
        self.config_ = self._config()
        self.choice_steps_ = np.zeros((B, len(CHOICES)), np.int64)
        self.pm_ = compiled_params(self.predictor)
        self.em_ = compiled_params(self.estimator)
        self.fused_ = self.pm_ is not None and self.em_ is not None
        self.xt_ = np.zeros((B, N_TRUSTED))
        self.xp_ = np.zeros((B, N_PAPER))
        self.hidden_ = np.zeros(hidden_width(self.pm_, self.em_))
        self.envs_ = list(envs)
        return self

    def _config(self) -> np.ndarray:
        m, chk, sen = self.mitigator, self.checker, self.sensors
        for name, target in (("predictor", self.predictor.target),
                             ("estimator", self.estimator.target)):
            if target not in ("comp_accel", "v2v_accel"):
                raise ValueError(f"{name} target: got {target!r}; expected 'comp_accel' or "
                                 "'v2v_accel'")
        if self.estimator.features != "trusted":
            raise ValueError("the Response Estimator must use the trusted features")
        c = np.zeros(1, K.CONFIG_DTYPE)
        c["dt_s"] = sen.dt_s
        c["persistence"] = self.comparator.persistence_steps
        adaptive = self.comparator.adaptive_  # fixed thresholds: a scale of 1, no allowance
        c["noise_max"] = 1.0 if adaptive is None else adaptive.max_scale
        c["jerk_gain"] = 0.0 if adaptive is None else adaptive.jerk_gain(sen.dt_s)
        c["allowance_max"] = 0.0 if adaptive is None else adaptive.allowance_max_mps2
        c["hold_s"] = m.hold_s
        c["clean_messages"] = m.clean_messages
        c["ramp_s"] = m.ramp_s
        c["max_jerk_mps3"] = m.max_jerk_mps3
        c["sensor_fault_s"] = m.sensor_fault_s
        c["sensor_fault_decel_mps2"] = m.sensor_fault_decel_mps2
        c["degrade"] = 1.0 if m.degrade else 0.0
        c["horizon_s"] = chk.horizon_s
        c["min_thw_s"] = chk.min_thw_s
        c["lag_s"] = sen.lag_s
        c["guard_hold_s"] = chk.guard_extra_s
        c["pred_trusted"] = 1.0 if self.predictor.features == "trusted" else 0.0
        c["pred_v2v"] = 1.0 if self.predictor.target == "v2v_accel" else 0.0
        c["est_v2v"] = 1.0 if self.estimator.target == "v2v_accel" else 0.0
        msg = self.messages
        period = f"more than the control period {sen.dt_s:g} s"
        _require("MessageChecker", (
            ("tau_s", msg.tau_s, msg.tau_s > sen.dt_s, period),
            ("consistency_mps", msg.consistency_mps, msg.consistency_mps > 0, "> 0"),
            ("accel_margin_mps2", msg.accel_margin_mps2, msg.accel_margin_mps2 >= 0, ">= 0")),
            infinite_ok=("consistency_mps",))
        c["msg_enabled"] = 1.0 if msg.enabled else 0.0
        c["msg_margin"] = msg.accel_margin_mps2
        c["msg_lam"] = 1.0 - sen.dt_s / msg.tau_s
        c["msg_limit"] = msg.consistency_mps
        lid = self.lag_id
        _require("LagIdentifier", (
            ("window_s", lid.window_s, lid.window_s > sen.dt_s, period),
            ("min_s", lid.min_s, lid.min_s >= 0, ">= 0"),
            ("margin_s", lid.margin_s, 0 <= lid.margin_s <= 1, "within [0, 1] s")))
        c["lag_enabled"] = 1.0 if lid.enabled else 0.0
        c["lag_alpha"] = lag_alphas(sen.dt_s)
        c["lag_lam"] = 1.0 - sen.dt_s / lid.window_s
        c["lag_min_s"] = lid.min_s
        c["lag_margin_s"] = lid.margin_s
        c["drive_accel_mps2"] = sen.drive_accel_mps2
        c["power_per_kg"] = sen.power_per_kg
        c["drag_per_kg"] = sen.drag_per_kg
        c["rolling_mps2"] = sen.rolling_mps2
        _require("PlausibilityChecker", (
            ("noise_sigmas", chk.noise_sigmas, 0 <= chk.noise_sigmas <= 10, "within [0, 10]"),
            ("guard_extra_s", chk.guard_extra_s, sen.dt_s <= chk.guard_extra_s <= 2.0,
             f"within [{sen.dt_s:g}, 2] s (at least the control period)")))
        c["allow_ve_mps"] = chk.noise_sigmas * sen.ego_speed_noise_mps
        c["guard_enabled"] = 1.0 if chk.guard_enabled else 0.0
        return c

    def _check_reset(self) -> None:
        if not hasattr(self, "state_"):
            raise NotFittedError("OnboardRuntime.reset(envs) must be called before step()")

    # ------------------------------------------------------------------ the step
    def step(self, obs: np.ndarray) -> np.ndarray:
        """One control step for every row of ``obs`` (B, N_O); returns the command (B,)."""
        self._check_reset()
        B = self.state_.shape[0]
        if np.shape(obs) != (B, lay.N_O):
            raise ValueError(f"obs: got shape {np.shape(obs)}; this runtime was reset for "
                             f"({B}, {lay.N_O})")
        obs = np.ascontiguousarray(obs, np.float64)
        out = self.out_
        if self.pm_ is not None and self.em_ is not None:
            K.onboard_step(obs, self.state_, self.config_, self.gains_, self.hist_,
                           self.pm_, self.em_, out, self.xt_, self.xp_, self.hidden_)
        else:
            K.features_kernel(obs, self.state_, self.config_, self.gains_, self.hist_,
                              self.xt_, self.xp_)
            x = self.xt_ if self.predictor.features == "trusted" else self.xp_
            pred = _column(self.predictor.predict(x), B, "predictor")
            if self.em_ is None:
                K.decide_kernel(obs, self.state_, self.config_, self.xt_, pred,
                                _column(self.estimator.predict(self.xt_), B, "estimator"),
                                K._EMPTY, True, out, self.hidden_)
            else:
                K.decide_kernel(obs, self.state_, self.config_, self.xt_, pred, K._EMPTY,
                                self.em_, False, out, self.hidden_)
        cmd = out["cmd_mps2"].copy()
        choice = out["choice"].astype(np.int64)
        self.choice_steps_[np.arange(cmd.shape[0]), choice] += 1
        if self.collector is not None:
            s = self.state_  # the inputs as the step used them (a refused reading replaced)
            self.collector.append(
                time_s=obs[:, lay.O_T], v2v_accel_mps2=s["in_v2v_mps2"],
                speed_p_mps=s["in_speed_p_mps"], speed_e_mps=s["in_speed_e_mps"],
                gap_m=s["in_gap_m"], accel_e_mps2=s["in_accel_e_mps2"],
                radar_new=s["in_radar_new"] > 0.5, v2v_seq=_seq(obs[:, lay.O_V2V_SEQ]),
                comp_accel_mps2=out["comp_mps2"], pred_accel_mps2=out["pred_mps2"],
                anomaly=out["flag"] > 0.5, no_comm=out["no_comm"] > 0.5, mode=out["mode"],
                choice=choice, sensor_fault=out["sensor_fault"] > 0.5,
                applied_accel_mps2=cmd, msg_check=out["msg_check"],
                guard_lag_s=s["lag_used_s"])
        return cmd

    # ------------------------------------------------------------------ what it decided
    @property
    def flag_(self) -> np.ndarray:
        """The Comparator's flag per row, this step."""
        return self.out_["flag"] > 0.5

    @property
    def no_comm_(self) -> np.ndarray:
        return self.out_["no_comm"] > 0.5

    @property
    def fast_(self) -> np.ndarray:
        """Rows that ask the radar for F_max (in mitigation)."""
        return self.state_["fast"]

    @property
    def residual_(self) -> np.ndarray:
        """The Comparator's residual |a_E^C - a_E^pred| per row, this step (m/s^2)."""
        return np.abs(self.out_["comp_mps2"] - self.out_["pred_mps2"])

    @property
    def threshold_(self) -> np.ndarray:
        """The Comparator's thresholds per row as calibrated (m/s^2; see
        :attr:`noise_scale_` for the factor on them now)."""
        return self.state_["threshold"]

    @property
    def noise_scale_(self) -> np.ndarray:
        """Per row, the factor on the threshold now (1 where thresholds are fixed)."""
        s = self.state_
        return np.array([noise_scale_of(n, r, float(self.config_["noise_max"][0]))
                         for n, r in zip(s["noise_nis"], s["noise_ref"], strict=True)])

    @property
    def lag_s_(self) -> np.ndarray:
        """Per row, the actuator lag the stopping guard uses now (identified, or nominal; 0
        where no guard runs: degrade-to-ACC, the paper's design)."""
        return self.state_["lag_used_s"].copy()

    @property
    def brake_share_(self) -> np.ndarray:
        """Per row, the share of a braking command the stopping guard counts on now: from
        the identified gain (:func:`raccon.onboard.lag_id.brake_share`, phased in between
        1 s and ``min_s`` of samples; 1 before, and where no identification runs)."""
        return self.state_["lag_share"].copy()

    @property
    def lag_estimate_s_(self) -> np.ndarray:
        """Per row, the identified actuator lag (0 before the first step)."""
        return self.state_["lag_est_s"].copy()

    def counters(self) -> dict[str, np.ndarray]:
        """Anomaly, mitigation and sensor-fault steps, mitigation entries, choices per row."""
        s = self.state_
        return {"anomaly_steps": s["anomaly_steps"].astype(np.int64),
                "mitigation_steps": s["mitigation_steps"].astype(np.int64),
                "sensor_fault_steps": s["sensor_fault_steps"].astype(np.int64),
                "entries": s["entries"].astype(np.int64),
                "choice_steps": self.choice_steps_}


def _require(owner: str, checks: Sequence[tuple[str, float, bool, str]],
             infinite_ok: Sequence[str] = ()) -> None:
    """Refuse a component's setting that is not a finite number meeting its condition, naming
    the setting and the value (``infinite_ok``: settings that may be +inf, meaning "never")."""
    for name, value, ok, want in checks:
        if not (np.isfinite(value) and ok) and not (name in infinite_ok and value == np.inf):
            raise ValueError(f"{owner}.{name}: got {value!r}; expected {want}")


def _column(values: np.ndarray, B: int, who: str) -> np.ndarray:
    out = np.ascontiguousarray(values, np.float64)
    if out.shape != (B,):
        raise ValueError(f"{who} returned shape {out.shape}, expected ({B},)")
    return out


_SEQ_MAX = float(2**62)


def _seq(seq: np.ndarray) -> np.ndarray:
    """Sequence numbers as int64 without overflow: non-finite or huge values saturate."""
    return np.nan_to_num(np.clip(seq, -1.0, _SEQ_MAX), nan=-1.0).astype(np.int64)
