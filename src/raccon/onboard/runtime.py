"""The on-board RACCON step (Algorithm 1): Predictor, Comparator, Mitigator, Data Collector.

A plain numpy step over a batch (batch size 1 on a vehicle, thousands in a campaign); it
never imports torch. :class:`OnboardRuntime` holds the state; :meth:`OnboardRuntime.step`
takes the observation rows of :mod:`raccon.world.layout` (``O_*``) and returns the
acceleration command.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from raccon.onboard import kernel as K
from raccon.onboard.bundle import ModelBundle
from raccon.onboard.collector import DataCollector
from raccon.onboard.features import FeatureState
from raccon.onboard.filters import make_filter
from raccon.onboard.mitigator import (
    CHOICE_ACC,
    CHOICE_CACC,
    CHOICE_CORRECTED,
    MODE_MITIGATION,
    MitigatorConfig,
    ModeTracker,
    acc_np,
    cacc_np,
    plausibility_check,
    smooth_acc_np,
    stopping_guard,
)
from raccon.world import layout as lay
from raccon.world.config import WorldConfig
from raccon.world.environments import get_environment

STRATEGY_RACCON = "raccon"
STRATEGY_DEGRADE = "degrade_acc"


@dataclass
class RuntimeCounters:
    """Totals a strategy reports after a run."""

    anomaly_steps: np.ndarray
    mitigation_steps: np.ndarray
    entries: np.ndarray
    choice_steps: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))


class OnboardRuntime:
    """RACCON (or the degrade-to-ACC baseline) for a batch of ego vehicles."""

    def __init__(self, bundle: ModelBundle, envs: Sequence[str], world: WorldConfig,
                 predictor: str | None = None, mode: str = STRATEGY_RACCON,
                 cfg: MitigatorConfig | None = None, collector: DataCollector | None = None,
                 compiled: bool = True) -> None:
        if mode not in (STRATEGY_RACCON, STRATEGY_DEGRADE):
            raise ValueError(f"unknown runtime mode {mode!r}")
        self.bundle = bundle
        self.predictor_name = predictor or str(bundle.meta["default_predictor"])
        if self.predictor_name not in ("paper", "trusted"):
            raise ValueError(f"unknown predictor {self.predictor_name!r}")
        self.predictor = bundle.models[self.predictor_name]
        self.estimator = bundle.models["response_estimator"]
        # a model either predicts the COMP output directly, or the preceding vehicle's
        # acceleration as its V2V messages would report it, mapped through COMP
        self.pred_target = bundle.target(self.predictor_name)
        self.est_target = bundle.target("response_estimator")
        self.mode = mode
        self.cfg = cfg or MitigatorConfig()
        self.collector = collector
        B = len(envs)
        table = bundle.thresholds(self.predictor_name)
        missing = sorted({e for e in envs if e not in table})
        if missing:
            raise ValueError(f"bundle {bundle.version} has no threshold for {missing}")
        self.threshold_ = np.array([table[e] for e in envs])
        factors = np.array([get_environment(e).radar_noise_factor for e in envs])
        sen = world.sensors
        dt = world.dt_s
        kf = make_filter(dt, max(1, round(1 / (sen.radar_hz * dt))),
                         max(1, round(1 / (sen.radar_max_hz * dt))),
                         sen.gap_noise_m * factors, sen.speed_noise_mps * factors,
                         float(bundle.meta.get("kalman", {}).get("jerk_psd", 0.5)))
        self.features = FeatureState(kf, B)
        self.dt_s = dt
        self.reaction_s = world.vehicle.lag_s + self.cfg.guard_extra_s
        self.persistence = bundle.persistence_steps
        self.run_ = np.zeros(B, np.int64)
        self.tracker = ModeTracker(B, dt, self.cfg)
        self.ramp_ = np.zeros(B)
        self.prev_cmd_ = np.zeros(B)
        self.fast_ = np.zeros(B)
        self.flag_ = np.zeros(B, bool)
        self.no_comm_ = np.zeros(B, bool)
        self.choice_ = np.zeros(B, np.int8)
        self.anomaly_steps_ = np.zeros(B, np.int64)
        self.mitigation_steps_ = np.zeros(B, np.int64)
        self.choice_steps_ = np.zeros((B, 5), np.int64)
        self.compiled = compiled and all(len(m.weights) == 2 for m in
                                         (self.predictor, self.estimator))
        if self.compiled:
            self._init_compiled(kf)

    # ------------------------------------------------------------------ compiled path
    def _init_compiled(self, kf: Any) -> None:
        B = self.threshold_.shape[0]
        self.S_ = np.zeros((B, K.N_S))
        self.S_[:, K.S_THR] = self.threshold_
        self.G_ = np.concatenate([kf.gain_normal.reshape(B, 6), kf.gain_fast.reshape(B, 6)],
                                 axis=1)
        self.H_ = np.zeros((K.HIST, B))
        self.pm_ = K.pack_mlp(self.predictor)
        self.em_ = K.pack_mlp(self.estimator)
        c = np.zeros(K.N_C)
        c[K.C_DT] = self.dt_s
        c[K.C_PERSIST] = self.persistence
        c[K.C_HOLD] = self.cfg.hold_s
        c[K.C_CLEAN] = self.cfg.clean_messages
        c[K.C_RAMP] = self.cfg.ramp_s
        c[K.C_JERK] = self.cfg.max_jerk_mps3
        c[K.C_HORIZON] = self.cfg.horizon_s
        c[K.C_PRED_TRUSTED] = 1.0 if self.predictor_name == "trusted" else 0.0
        c[K.C_PRED_V2V] = 1.0 if self.pred_target == "v2v_accel" else 0.0
        c[K.C_EST_V2V] = 1.0 if self.est_target == "v2v_accel" else 0.0
        c[K.C_DEGRADE] = 1.0 if self.mode == STRATEGY_DEGRADE else 0.0
        c[K.C_REACTION] = self.reaction_s
        self.C_ = c
        self.OUT_ = np.zeros((B, K.N_OUT))

    def _step_compiled(self, obs: np.ndarray) -> np.ndarray:
        K.onboard_step(obs, self.S_, self.G_, self.H_, self.pm_, self.em_, self.C_, self.OUT_)
        out = self.OUT_
        cmd = out[:, K.OUT_CMD]
        self.fast_ = self.S_[:, K.S_FAST]
        self.flag_ = out[:, K.OUT_FLAG] > 0.5
        self.no_comm_ = out[:, K.OUT_NO_COMM] > 0.5
        self.choice_ = out[:, K.OUT_CHOICE].astype(np.int8)
        if self.collector is not None:
            self.collector.append(
                time_s=obs[:, lay.O_T], v2v_accel_mps2=obs[:, lay.O_V2V_A],
                speed_p_mps=obs[:, lay.O_VP], speed_e_mps=obs[:, lay.O_VE],
                gap_m=obs[:, lay.O_GAP], accel_e_mps2=obs[:, lay.O_AE],
                radar_new=obs[:, lay.O_RADAR_NEW] > 0.5, v2v_seq=obs[:, lay.O_V2V_SEQ],
                comp_accel_mps2=out[:, K.OUT_AC],
                pred_accel_mps2=out[:, K.OUT_PRED], anomaly=self.flag_, no_comm=self.no_comm_,
                mode=out[:, K.OUT_MODE], choice=self.choice_, applied_accel_mps2=cmd)
        return cmd.copy()

    def counters(self) -> dict[str, np.ndarray]:
        """Anomaly steps, mitigation steps and mitigation entries per row."""
        if self.compiled:
            return {"anomaly_steps": self.S_[:, K.S_ANOM_STEPS].astype(np.int64),
                    "mitigation_steps": self.S_[:, K.S_MIT_STEPS].astype(np.int64),
                    "entries": self.S_[:, K.S_ENTRIES].astype(np.int64),
                    "choice_steps": self.choice_steps_}
        return {"anomaly_steps": self.anomaly_steps_, "mitigation_steps": self.mitigation_steps_,
                "entries": self.tracker.entries_, "choice_steps": self.choice_steps_}

    def step(self, obs: np.ndarray) -> np.ndarray:
        """One control step for every row of ``obs``; returns the acceleration command."""
        if self.compiled:
            cmd = self._step_compiled(obs)
            self.choice_steps_[np.arange(cmd.shape[0]), self.choice_] += 1
            return cmd
        return self.step_reference(obs)

    def step_reference(self, obs: np.ndarray) -> np.ndarray:
        """The numpy reference of the step (the compiled kernel must decide the same)."""
        gap = obs[:, lay.O_GAP]
        v_p = obs[:, lay.O_VP]
        v_e = obs[:, lay.O_VE]
        a_e = obs[:, lay.O_AE]
        d = obs[:, lay.O_D_MAX]
        v2v = obs[:, lay.O_V2V_A]
        bad_v2v = ~np.isfinite(v2v)
        if bad_v2v.any():  # never reaches COMP: the receiver rejects these, but be safe
            v2v = np.where(bad_v2v, 0.0, v2v)
        sane = np.isfinite(gap) & np.isfinite(v_p) & np.isfinite(v_e)
        if not sane.all():
            gap = np.where(sane, gap, 0.0)
            v_p = np.where(sane, v_p, 0.0)
            v_e = np.where(sane, v_e, 0.0)
            a_e = np.where(np.isfinite(a_e), a_e, 0.0)
        radar_new = obs[:, lay.O_RADAR_NEW] > 0.5
        no_comm = (obs[:, lay.O_NO_COMM] > 0.5) | bad_v2v
        paper_x, trusted_x = self.features.step(gap, v_p, v_e, a_e, v2v, radar_new & sane,
                                                self.fast_)
        # Predictor and Comparator (persistence: m consecutive steps above the threshold)
        a_c = cacc_np(v2v, v_p, v_e, gap, d)
        x = trusted_x if self.predictor_name == "trusted" else paper_x
        pred = self.predictor.predict(x)
        if self.pred_target == "v2v_accel":
            pred = cacc_np(pred, v_p, v_e, gap, d)
        resid = np.abs(a_c - pred)
        over = resid > self.threshold_
        self.run_ = np.where(over, self.run_ + 1, 0)
        flag = (self.run_ >= self.persistence) & ~no_comm
        alarm = flag | no_comm | ~sane
        mode = self.tracker.step(alarm, obs[:, lay.O_MSG_NEW] > 0.5)
        mit = mode == MODE_MITIGATION
        cmd = a_c.copy()
        choice: np.ndarray = np.full(cmd.shape, CHOICE_CACC, np.int8)
        if self.mode == STRATEGY_DEGRADE:
            if mit.any():
                cmd = np.where(mit, acc_np(v_p, v_e, gap, d), cmd)
                choice = np.where(mit, CHOICE_ACC, choice).astype(np.int8)
        else:
            self.ramp_ = np.clip(self.ramp_ + np.where(mit, 1.0, -1.0) * self.dt_s
                                 / self.cfg.ramp_s, 0.0, 1.0)
            if mit.any():
                r = np.flatnonzero(mit)
                kx = self.features.kf.x_
                a_p_est = kx[r, 2]
                fresh = ~no_comm[r]
                a_p_est = np.where(fresh, np.minimum(a_p_est, v2v[r]), a_p_est)
                g_kf, vp_kf = kx[r, 0], kx[r, 1]
                corrected = cacc_np(a_p_est, vp_kf, v_e[r], g_kf, d[r])
                est = self.estimator.predict(trusted_x[r])
                if self.est_target == "v2v_accel":
                    est = cacc_np(est, vp_kf, v_e[r], g_kf, d[r])
                estimated = np.clip(est, -d[r], 2.5)
                fallback = smooth_acc_np(vp_kf, v_e[r], g_kf, d[r], self.ramp_[r])
                cands = np.stack([corrected, estimated, fallback], axis=1)
                chosen, col = plausibility_check(cands, g_kf, v_e[r], vp_kf, d[r],
                                                 self.cfg.horizon_s)
                # bounded jerk when the command rises (braking is never delayed)
                rise = self.prev_cmd_[r] + self.cfg.max_jerk_mps3 * self.dt_s
                cmd[r] = np.minimum(chosen, rise)
                choice[r] = (col + CHOICE_CORRECTED).astype(np.int8)
        if self.mode != STRATEGY_DEGRADE:
            kx = self.features.kf.x_
            cmd = stopping_guard(cmd, np.minimum(gap, kx[:, 0]), v_e, np.minimum(v_p, kx[:, 1]),
                                 d, self.reaction_s)
        cmd = np.where(np.isfinite(cmd), cmd, -d)
        self.fast_ = mit.astype(float)
        self.prev_cmd_ = cmd
        self.flag_ = flag
        self.no_comm_ = no_comm
        self.choice_ = choice
        self.anomaly_steps_ += flag
        self.mitigation_steps_ += mit
        self.choice_steps_[np.arange(cmd.shape[0]), choice] += 1
        if self.collector is not None:
            self.collector.append(
                time_s=obs[:, lay.O_T], v2v_accel_mps2=v2v, speed_p_mps=v_p, speed_e_mps=v_e,
                gap_m=gap, accel_e_mps2=a_e, radar_new=radar_new, v2v_seq=obs[:, lay.O_V2V_SEQ],
                comp_accel_mps2=a_c, pred_accel_mps2=pred, anomaly=flag,
                no_comm=no_comm, mode=mode, choice=choice, applied_accel_mps2=cmd)
        return cmd
