"""RACCON, degrade-to-ACC and the paper's design as engine strategies, recording what the
scorer needs.

Importing this module registers the ``raccon``, ``degrade_acc`` and ``raccon_paper``
strategies with the world
(through the ``raccon.strategies`` entry point; the world never imports the on-board code).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from raccon.onboard.bundle import ModelBundle, load_bundle
from raccon.onboard.collector import DataCollector
from raccon.onboard.mitigator import CHOICES, Mitigator
from raccon.onboard.plausibility import PlausibilityChecker
from raccon.onboard.runtime import (
    STRATEGY_DEGRADE,
    STRATEGY_PAPER,
    STRATEGY_RACCON,
    OnboardRuntime,
    _seq,
)
from raccon.world import layout as lay
from raccon.world.executor import register_warm_up
from raccon.world.strategies import STRATEGIES, Strategy, StrategyContext, register_strategy


class RacconStrategy(Strategy):
    """Drives the ego with :class:`OnboardRuntime`; records flags per control step.

    ``make_runtime(bundle, collector)`` replaces the standard composition
    (:meth:`OnboardRuntime.from_bundle`), so an experiment can inject its own components.
    """

    detects = True

    def __init__(self, model: ModelBundle | Path | str, predictor: str | None = None,
                 mode: str = STRATEGY_RACCON, mitigator: Mitigator | None = None,
                 checker: PlausibilityChecker | None = None, record: bool = True,
                 collect_as: list[str] | None = None, collect_start_utc: Any = None,
                 make_runtime: Any = None) -> None:
        self.bundle = model if isinstance(model, ModelBundle) else load_bundle(model)
        self.predictor = predictor or ("paper" if mode == STRATEGY_PAPER
                                       else self.bundle.default_predictor)
        self.mode = mode
        self.name = mode if predictor is None else f"{mode}[{self.predictor}]"
        self.mitigator = mitigator
        self.checker = checker
        self.record = record
        # vehicle id of each row: when given, a Data Collector records every control step
        self.collect_as = collect_as
        self.collect_start_utc = collect_start_utc
        self.make_runtime = make_runtime
        self.collector_: DataCollector | None = None

    def start(self, context: StrategyContext) -> None:
        B = context.batch_size
        envs = list(context.envs)
        self.context_ = context
        if self.collect_as is not None and context.rows_per_scenario > 1:
            raise ValueError("the Data Collector records one vehicle per scenario; this "
                             f"world drives all {context.rows_per_scenario} followers of each "
                             "string (strategy_drives = 'all')")
        if self.collect_as is not None:
            if len(self.collect_as) != B:
                raise ValueError(f"collect_as names {len(self.collect_as)} vehicles for "
                                 f"{B} scenarios")
            self.collector_ = DataCollector(B, context.n_steps, list(self.collect_as), envs,
                                            self.bundle.version,
                                            start_utc=self.collect_start_utc)
        if self.make_runtime is not None:
            rt = self.make_runtime(self.bundle, self.collector_)
        else:
            rt = OnboardRuntime.from_bundle(self.bundle, self.predictor, self.mode,
                                            self.mitigator, self.checker, self.collector_)
        if abs(rt.sensors.dt_s - context.dt_s) > 1e-12:
            raise ValueError(f"bundle {self.bundle.version} runs at a control period of "
                             f"{rt.sensors.dt_s} s, this vehicle at {context.dt_s} s")
        self.runtime = rt.reset(envs)
        n = context.n_steps if self.record else 0
        # recorded for the scoring: the scenarios' egos only (one row each)
        self.ego_rows_ = context.ego_rows()
        E = self.ego_rows_.shape[0]
        self.flag_ = np.zeros((n, E), bool)
        self.no_comm_ = np.zeros((n, E), bool)
        self.held_seq_ = np.zeros((n, E), np.int64)
        self.k_ = 0
        # per row: the steps it drove alive, and its counters as they stood when it stopped
        # (a row that collided is still stepped on its last observation until the whole
        # batch stops: what it did must not depend on who shares its batch)
        self.live_steps_ = np.zeros(B, np.int64)
        self.stopped_ = np.zeros(B, bool)
        self.at_stop_ = self._tally()

    def _tally(self) -> dict[str, np.ndarray]:
        cnt = self.runtime.counters()
        return {**{k: v.copy() for k, v in cnt.items()}, "lag_s": self.runtime.lag_s_.copy()}

    def act(self, obs: np.ndarray) -> np.ndarray:
        alive_rows = obs[:, lay.O_ALIVE] > 0.5
        stopping = ~alive_rows & ~self.stopped_
        if stopping.any():
            now = self._tally()
            for key, v in now.items():
                self.at_stop_[key][stopping] = v[stopping]
            self.stopped_ |= stopping
        self.live_steps_ += alive_rows
        cmd = self.runtime.step(obs)
        k = self.k_
        if k < self.flag_.shape[0]:
            ego = self.ego_rows_
            alive = obs[ego, lay.O_ALIVE] > 0.5
            self.flag_[k] = self.runtime.flag_[ego] & alive
            self.no_comm_[k] = self.runtime.no_comm_[ego] & alive
            self.held_seq_[k] = np.where(alive, _seq(obs[ego, lay.O_V2V_SEQ]), -1)
        self.k_ = k + 1
        return cmd

    def radar_fast(self) -> np.ndarray:
        return self.runtime.fast_

    def finish(self) -> dict[str, Any]:
        rt = self.runtime
        now = self._tally()
        cnt = {k: np.where(self.stopped_.reshape((-1,) + (1,) * (v.ndim - 1)),
                           self.at_stop_[k], v) for k, v in now.items()}
        lag = cnt["lag_s"]
        rows = []
        for b in range(rt.threshold_.shape[0]):
            steps = max(int(self.live_steps_[b]), 1)
            rows.append({
                "predictor": self.predictor,
                "model_version": self.bundle.version,
                "anomaly_steps_pct": 100.0 * float(cnt["anomaly_steps"][b]) / steps,
                "mitigation_pct": 100.0 * float(cnt["mitigation_steps"][b]) / steps,
                "sensor_fault_pct": 100.0 * float(cnt["sensor_fault_steps"][b]) / steps,
                "mitigation_entries": int(cnt["entries"][b]),
                # the lag the stopping guard used at the end (identified on board)
                "guard_lag_s": float(lag[b]) if self.mode == STRATEGY_RACCON else None,
                "choice_pct": {name: 100.0 * float(cnt["choice_steps"][b, i]) / steps
                               for i, name in enumerate(CHOICES)},
            })
        n = self.k_
        runs = [rows[r] for r in self.ego_rows_]
        m = self.context_.rows_per_scenario
        if m > 1:  # every follower drove with RACCON: what each of them did, in string order
            for i, run in enumerate(runs):
                mine = rows[i * m:(i + 1) * m]
                run["followers"] = {key: [x[key] for x in mine] for key in (
                    "anomaly_steps_pct", "mitigation_pct", "mitigation_entries",
                    "guard_lag_s")}
        return {"runs": runs, "steps": {"flag": self.flag_[:n], "no_comm": self.no_comm_[:n],
                                        "held_seq": self.held_seq_[:n]}}


@dataclass(frozen=True, eq=False)
class RacconFactory:
    """A factory of :class:`RacconStrategy` over a loaded bundle that pickles (the bundle
    with it), so a worker process builds its own strategy: ``raccon evaluate --workers``."""

    bundle: ModelBundle
    mode: str = STRATEGY_RACCON
    predictor: str | None = None

    def __call__(self) -> RacconStrategy:
        return RacconStrategy(self.bundle, predictor=self.predictor, mode=self.mode)


def _factory(mode: str) -> Any:
    def factory(model: Any = None, predictor: str | None = None, **_: Any) -> Strategy:
        if model is None:
            raise ValueError(f"strategy {mode!r} needs a model bundle (--model DIR)")
        return RacconStrategy(model, predictor=predictor, mode=mode)

    return factory


for _mode in (STRATEGY_RACCON, STRATEGY_DEGRADE, STRATEGY_PAPER):
    if _mode not in STRATEGIES:
        register_strategy(_mode, _factory(_mode))
# a worker pool compiles (or loads) the on-board step once, beside the world's engine
register_warm_up("raccon.onboard.runtime:warm_kernels")
