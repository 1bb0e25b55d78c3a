"""RACCON and degrade-to-ACC as engine strategies, recording what the scorer needs."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from raccon.onboard.bundle import ModelBundle, load_bundle
from raccon.onboard.collector import DataCollector
from raccon.onboard.mitigator import MitigatorConfig
from raccon.onboard.runtime import OnboardRuntime
from raccon.world import layout as lay
from raccon.world.strategies import Strategy


class RacconStrategy(Strategy):
    """Drives the ego with :class:`OnboardRuntime`; records flags per control step."""

    detects = True

    def __init__(self, model: ModelBundle | Path | str, predictor: str | None = None,
                 mode: str = "raccon", cfg: MitigatorConfig | None = None,
                 record: bool = True, collect_as: list[str] | None = None,
                 collect_start_utc: Any = None) -> None:
        self.bundle = model if isinstance(model, ModelBundle) else load_bundle(model)
        self.predictor = predictor or str(self.bundle.meta["default_predictor"])
        self.mode = mode
        self.name = mode if predictor is None else f"{mode}[{self.predictor}]"
        self.cfg = cfg
        self.record = record
        # vehicle id of each row: when given, a Data Collector records every control step
        self.collect_as = collect_as
        self.collect_start_utc = collect_start_utc
        self.collector_: DataCollector | None = None

    def start(self, batch_size: int, context: dict[str, Any]) -> None:
        envs = [sc.env.name for sc in context["scenarios"]]
        if self.collect_as is not None:
            if len(self.collect_as) != batch_size:
                raise ValueError(f"collect_as names {len(self.collect_as)} vehicles for "
                                 f"{batch_size} scenarios")
            self.collector_ = DataCollector(batch_size, int(context["n_steps"]),
                                            list(self.collect_as), envs, self.bundle.version,
                                            start_utc=self.collect_start_utc)
        self.runtime = OnboardRuntime(self.bundle, envs, context["world"], self.predictor,
                                      self.mode, self.cfg, collector=self.collector_)
        n = int(context["n_steps"]) if self.record else 0
        self.flag_ = np.zeros((n, batch_size), bool)
        self.no_comm_ = np.zeros((n, batch_size), bool)
        self.held_seq_ = np.zeros((n, batch_size), np.int64)
        self.k_ = 0

    def act(self, obs: np.ndarray) -> np.ndarray:
        cmd = self.runtime.step(obs)
        k = self.k_
        if k < self.flag_.shape[0]:
            alive = obs[:, lay.O_ALIVE] > 0.5
            self.flag_[k] = self.runtime.flag_ & alive
            self.no_comm_[k] = self.runtime.no_comm_ & alive
            self.held_seq_[k] = np.where(alive, obs[:, lay.O_V2V_SEQ], -1).astype(np.int64)
        self.k_ = k + 1
        return cmd

    def radar_fast(self) -> np.ndarray:
        return self.runtime.fast_

    def finish(self) -> dict[str, Any]:
        rt = self.runtime
        steps = max(self.k_, 1)
        cnt = rt.counters()
        runs = []
        for b in range(rt.threshold_.shape[0]):
            runs.append({
                "predictor": self.predictor,
                "model_version": self.bundle.version,
                "anomaly_steps_pct": 100.0 * float(cnt["anomaly_steps"][b]) / steps,
                "mitigation_pct": 100.0 * float(cnt["mitigation_steps"][b]) / steps,
                "mitigation_entries": int(cnt["entries"][b]),
                "choice_pct": {name: 100.0 * float(cnt["choice_steps"][b, i]) / steps
                               for i, name in enumerate(("cacc", "corrected_cacc",
                                                         "response_estimator", "acc",
                                                         "emergency_brake"))},
            })
        n = self.k_
        return {"runs": runs, "steps": {"flag": self.flag_[:n], "no_comm": self.no_comm_[:n],
                                        "held_seq": self.held_seq_[:n]}}
