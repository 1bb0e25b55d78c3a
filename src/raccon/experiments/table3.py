"""FNN against TDNN as RACCON's Predictor under four attacks (paper section VII-A, Table III).

:func:`run_fnn_vs_tdnn` trains, on the ``train`` rows of every environment of the data set,

* the FNN of the Predictor (:class:`MlpRegressor`, 32 tanh units) on the paper's inputs
  (:data:`PAPER_FEATURES`) and
* the univariate TDNN of :mod:`raccon.experiments.models` on the window of the last
  :data:`WINDOW_STEPS` V2V accelerations,

both predicting the ego's COMP output ``a_E^C``, and calibrates one Comparator threshold per
environment and model on the ``val`` rows (:func:`calibrate_threshold`: 0.5 % benign
message-level FP, 5 consecutive exceedances). Each then replaces the bundle's ``paper``
Predictor, injected into :class:`OnboardRuntime` with its own Comparator thresholds (the FNN
runs in the compiled step, the TDNN from Python between the step's two halves); the bundle's
Response Estimator and Mitigator are kept. The four attacks
of Table III (falsification, cluster ones 10 s every 30 s, all from 20 s) and a benign run are
driven in each environment with naive CACC, RACCON-FNN and RACCON-TDNN, and the time in the
three THW bands (below 0.55 s, 0.55-0.75 s, above 0.75 s) is averaged over environments.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from raccon.attacks.spec import AttackSpec, Campaign
from raccon.evaluation.campaign import build_scenarios, summarize_batch
from raccon.experiments.base import ExperimentContext, ExperimentResult, ResultTable
from raccon.experiments.models import (
    TDNN_FEATURE,
    WINDOW_STEPS,
    _paper_tables,
    _SeqRegressor,
    _stride,
    _window_ends,
    _windows,
)
from raccon.onboard.bundle import ModelBundle, load_bundle
from raccon.onboard.comparator import Comparator
from raccon.onboard.predictor import Predictor
from raccon.onboard.runtime import OnboardRuntime
from raccon.onboard.strategy import RacconStrategy
from raccon.training.thresholds import calibrate_threshold
from raccon.training.train import EnvFeatures, MlpRegressor, dataset_features
from raccon.world.config import WorldConfig
from raccon.world.executor import shards
from raccon.world.simulation import Scenario, simulate
from raccon.world.strategies import Strategy, make_strategy

TARGET_FP_PCT = 0.5
PERSISTENCE_STEPS = 5
ATTACK_START_S = 20.0
#: our strategy names -> the paper's column names
STRATEGIES = {"raccon_fnn": "FNN", "raccon_tdnn": "TDNN", "naive_cacc": "Naive CACC"}
#: our THW band keys (``run["thw"]``) -> the paper's row keys
BANDS = {"below_pct": "thw_below_0.55_pct", "band_pct": "thw_0.55_to_0.75_pct",
         "above_pct": "thw_above_0.75_pct"}
BAND_LABELS = {"below_pct": "THW < 0.55 s", "band_pct": "THW 0.55-0.75 s",
               "above_pct": "THW > 0.75 s"}
QUICK_ENVS = 3


def table3_attacks() -> list[AttackSpec]:
    """The four attacks of Table III, named by the paper-tables.json keys."""
    cluster = {"operation": "mutation", "frequency": "cluster", "period_s": 30.0,
               "duration_s": 10.0, "start_s": ATTACK_START_S, "mechanism": "falsification"}
    cont = {"operation": "mutation", "frequency": "continuous", "start_s": ATTACK_START_S,
            "mechanism": "falsification"}
    specs: list[dict[str, Any]] = [
        {"name": "cluster bias 1.5", **cluster, "impact": "collision",
         "bias": {"kind": "constant", "b": 1.5}},
        {"name": "cluster bias -0.8", **cluster, "impact": "efficiency",
         "bias": {"kind": "constant", "b": -0.8}},
        {"name": "continuous bias 0.1", **cont, "impact": "collision",
         "bias": {"kind": "constant", "b": 0.1}},
        {"name": "continuous bias sin(0.05t)", **cont, "impact": "instability",
         "bias": {"kind": "sinusoidal", "b": 1.0, "f": 0.05}},
    ]
    return [AttackSpec.model_validate(s) for s in specs]


# ------------------------------------------------------------------------ predictors
class TdnnPredictor:
    """The TDNN as an on-board Predictor: ``predict(x)`` is called once per control step with
    the paper features ``x`` (B, 4); it keeps, per row, the last :data:`WINDOW_STEPS` values of
    ``x[:, TDNN_FEATURE]`` (the previous step's V2V acceleration) and predicts a_E^C from them.
    Before the window is full it is padded with the oldest value seen (edge padding).
    Numpy forward pass of the trained torch net (Flatten -> Linear -> tanh -> Linear)."""

    features = "paper"
    target = "comp_accel"

    def __init__(self, model: _SeqRegressor) -> None:
        net = model.net_
        self.w1 = net[1].weight.detach().numpy().astype(float)  # (hidden, WINDOW_STEPS)
        self.b1 = net[1].bias.detach().numpy().astype(float)
        self.w2 = net[3].weight.detach().numpy().astype(float)[0]  # (hidden,)
        self.b2 = float(net[3].bias.detach().numpy()[0])
        self.x_mean = float(np.asarray(model.x_mean_).ravel()[0])
        self.x_std = float(np.asarray(model.x_std_).ravel()[0])
        self.y_mean, self.y_std = float(model.y_mean_), float(model.y_std_)
        self.hist_: np.ndarray | None = None

    def reset(self) -> None:
        self.hist_ = None

    def predict_windows(self, W: np.ndarray) -> np.ndarray:
        """a_E^C (m/s^2) for windows ``W`` (n, WINDOW_STEPS), oldest first."""
        z = (np.asarray(W, float) - self.x_mean) / self.x_std
        h = np.tanh(z @ self.w1.T + self.b1)
        return (h @ self.w2 + self.b2) * self.y_std + self.y_mean

    def predict(self, x: np.ndarray) -> np.ndarray:
        v = np.asarray(x, float)[:, TDNN_FEATURE]
        if self.hist_ is None or self.hist_.shape[0] != v.shape[0]:
            self.hist_ = np.repeat(v[:, None], WINDOW_STEPS, axis=1)
        else:
            self.hist_ = np.concatenate([self.hist_[:, 1:], v[:, None]], axis=1)
        return self.predict_windows(self.hist_)


class SwappedPredictorStrategy(RacconStrategy):
    """RACCON with its Predictor replaced by ``make_predictor()`` (a fresh object per run, on
    the paper's inputs, predicting a_E^C) and its Comparator by the given per-environment
    thresholds and persistence: both injected into :class:`OnboardRuntime`; the bundle's
    Response Estimator, Plausibility Checker and Mitigator are kept."""

    def __init__(self, bundle: ModelBundle, name: str, make_predictor: Any,
                 thresholds: dict[str, float], persistence: int = PERSISTENCE_STEPS) -> None:
        super().__init__(bundle, predictor="paper", record=False,
                         make_runtime=self._runtime)
        self.name = name
        self.make_predictor = make_predictor
        self.thresholds = thresholds
        self.persistence = persistence

    def _runtime(self, bundle: ModelBundle, collector: Any) -> OnboardRuntime:
        standard = OnboardRuntime.from_bundle(bundle, "paper", collector=collector)
        return OnboardRuntime(
            self.make_predictor(), Comparator.from_thresholds(self.thresholds, self.persistence),
            standard.estimator, standard.checker, standard.mitigator, standard.sensors,
            collector)


@dataclass(frozen=True)
class _Drive:
    """One strategy's drives, as a worker's task: ``predictor`` None is naive CACC, else
    RACCON with a fresh copy of it (per run) and ``thresholds`` in place of the bundle's."""

    name: str
    bundle: ModelBundle
    predictor: Any
    thresholds: dict[str, float]


def _drive(task: _Drive, scenarios: list[Scenario], world: WorldConfig, duration_s: float
           ) -> list[dict[str, Any]]:
    strategy: Strategy
    if task.predictor is None:
        strategy = make_strategy("naive_cacc")
    else:
        template = task.predictor
        strategy = SwappedPredictorStrategy(task.bundle, task.name,
                                            lambda: copy.deepcopy(template), task.thresholds)
    runs = summarize_batch(simulate(scenarios, strategy, world, duration_s))
    for r in runs:
        r["strategy"] = task.name
    return runs


# ------------------------------------------------------------------------ training
def _train_models(feats: dict[str, EnvFeatures], ctx: ExperimentContext
                  ) -> tuple[MlpRegressor, _SeqRegressor]:
    stride = _stride(ctx)
    X: list[np.ndarray] = []
    y: list[np.ndarray] = []
    Xv: list[np.ndarray] = []
    yv: list[np.ndarray] = []
    W: list[np.ndarray] = []
    yw: list[np.ndarray] = []
    Wv: list[np.ndarray] = []
    ywv: list[np.ndarray] = []
    col = slice(TDNN_FEATURE, TDNN_FEATURE + 1)
    for f in feats.values():
        for split, xs, ys, ws, yws in (("train", X, y, W, yw), ("val", Xv, yv, Wv, ywv)):
            flat = np.flatnonzero(f.split == split)[::stride]
            xs.append(f.paper_X[flat])
            ys.append(f.y[flat])
            win = np.flatnonzero((f.split == split) & _window_ends(f))[::stride]
            ws.append(_windows(f.paper_X[:, col], win))
            yws.append(f.y[win])
    tasks = [("fnn", np.concatenate(X), np.concatenate(y), np.concatenate(Xv),
              np.concatenate(yv)),
             ("tdnn", np.concatenate(W), np.concatenate(yw), np.concatenate(Wv),
              np.concatenate(ywv))]
    with shards(ctx.workers) as pool:  # the two at once on two workers, each seeded
        fnn, tdnn = pool.each(_fit_model, tasks, ctx.epochs, ctx.seed,
                              progress=lambda f: ctx.report(0.05 + 0.25 * f))
    return fnn, tdnn


def _fit_model(task: tuple[str, np.ndarray, np.ndarray, np.ndarray, np.ndarray],
               epochs: int, seed: int) -> Any:
    """The FNN or the TDNN fitted (a worker's task: one thread, seeded, so the same
    wherever it runs)."""
    kind, X, y, X_val, y_val = task
    if kind == "fnn":
        return MlpRegressor(hidden=32, epochs=epochs, seed=seed).fit(X, y, X_val, y_val)
    return _SeqRegressor("tdnn", hidden=32, epochs=epochs, seed=seed).fit(X, y, X_val, y_val)


def _calibrate(feats: dict[str, EnvFeatures], fnn: MlpRegressor, tdnn: TdnnPredictor
               ) -> tuple[dict[str, float], dict[str, float]]:
    """Per-environment thresholds (m/s^2) of the FNN and the TDNN on the val rows."""
    thr_fnn: dict[str, float] = {}
    thr_tdnn: dict[str, float] = {}
    col = slice(TDNN_FEATURE, TDNN_FEATURE + 1)
    for env, f in feats.items():
        val = f.split == "val"
        resid = np.abs(f.y - fnn.predict(f.paper_X))
        thr_fnn[env] = calibrate_threshold(resid, f.v2v_seq, TARGET_FP_PCT,
                                           persistence=PERSISTENCE_STEPS, mask=val)
        rows = np.flatnonzero(_window_ends(f))
        pred = tdnn.predict_windows(_windows(f.paper_X[:, col], rows)[:, :, 0])
        thr_tdnn[env] = calibrate_threshold(np.abs(f.y[rows] - pred), f.v2v_seq[rows],
                                            TARGET_FP_PCT, persistence=PERSISTENCE_STEPS,
                                            mask=val[rows])
    return thr_fnn, thr_tdnn


def _complete(thr: dict[str, float], envs: list[str]) -> dict[str, float]:
    """Environments outside the data set get the median threshold of those in it."""
    med = float(np.median(list(thr.values())))
    return {e: thr.get(e, med) for e in envs}


# ------------------------------------------------------------------------ table
def _mean_bands(runs: list[dict[str, Any]]) -> dict[str, float | None]:
    out: dict[str, float | None] = {}
    ok = [r for r in runs if all(r["thw"][k] is not None and np.isfinite(r["thw"][k])
                                 for k in BANDS)]
    for k in BANDS:
        out[k] = float(np.mean([r["thw"][k] for r in ok])) if ok else None
    return out


def _markdown(rows: list[dict[str, Any]], attacks: list[str]) -> str:
    def fmt(v: Any) -> str:
        return "-" if v is None else f"{v:.2f}"

    head = ["Time Headway"]
    for a in attacks:
        head += [f"{a}: {STRATEGIES[s]}" for s in STRATEGIES]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    idx = {(r["attack"], r["strategy"]): r for r in rows}
    for k in BANDS:
        cells = [BAND_LABELS[k]]
        for a in attacks:
            for s in STRATEGIES:
                r = idx[(a, s)]
                cells.append(f"{fmt(r[k])} ({fmt(r['paper_' + k])})")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n\nOurs (paper) in % of driving time, mean over environments."


def _plot(rows: list[dict[str, Any]], attacks: list[str], path: Path) -> None:
    fig = Figure(figsize=(11, 4.8), dpi=100)
    ax = fig.subplots()
    idx = {(r["attack"], r["strategy"]): r for r in rows}
    colors = {"below_pct": "#d62728", "band_pct": "#2ca02c", "above_pct": "#1f77b4"}
    width = 0.27
    strategies = list(STRATEGIES)
    ticks, labels = [], []
    for i, a in enumerate(attacks):
        for j, s in enumerate(strategies):
            x = i + (j - 1) * width
            bottom = 0.0
            for k in BANDS:
                v = idx[(a, s)][k] or 0.0
                ax.bar(x, v, width * 0.92, bottom=bottom, color=colors[k],
                       label=BAND_LABELS[k] if i == 0 and j == 0 else None)
                bottom += v
            ticks.append(x)
            labels.append(STRATEGIES[s])
    ax.set_xticks(ticks, labels, rotation=60, ha="right", fontsize=7)
    for i, a in enumerate(attacks):
        ax.text(i, 103, a, ha="center", fontsize=8)
    ax.set_ylim(0, 110)
    ax.set_ylabel("% of driving time")
    ax.set_title("THW bands per attack: RACCON with FNN / TDNN Predictor vs naive CACC",
                 fontsize=10)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    fig.tight_layout()
    fig.savefig(path)


# ------------------------------------------------------------------------ experiment
def run_fnn_vs_tdnn(ctx: ExperimentContext) -> ExperimentResult:
    """Table III: THW distributions under four attacks, RACCON-FNN vs RACCON-TDNN vs naive."""
    ctx.out_dir.mkdir(parents=True, exist_ok=True)
    feats = dataset_features(ctx.data_dir)
    ctx.report(0.05)
    fnn, tdnn_model = _train_models(feats, ctx)
    tdnn = TdnnPredictor(tdnn_model)
    thr_fnn, thr_tdnn = _calibrate(feats, fnn, tdnn)
    ctx.report(0.35)

    envs = list(ctx.envs[:QUICK_ENVS] if ctx.quick else ctx.envs)
    names = [e.name for e in envs]
    attacks = table3_attacks()
    scenarios = build_scenarios(Campaign(attacks=attacks), envs, [ctx.seed])
    duration = ctx.minutes * 60.0
    bundle = load_bundle(ctx.model_dir)
    # one task per strategy, each the whole batch (as in one process); the RACCON ones
    # rebuilt in the worker from the bundle, the Predictor and the thresholds
    drives: list[_Drive] = [
        _Drive("naive_cacc", bundle, None, {}),
        _Drive("raccon_fnn", bundle, Predictor.from_network(fnn.mlp_, "paper"),
               _complete(thr_fnn, names)),
        _Drive("raccon_tdnn", bundle, TdnnPredictor(tdnn_model),
               _complete(thr_tdnn, names)),
    ]
    with shards(ctx.workers) as pool:
        per_strategy = pool.each(_drive, drives, scenarios, ctx.world, duration,
                                 progress=lambda f: ctx.report(0.35 + 0.6 * f))
    runs = [r for batch in per_strategy for r in batch]

    paper = _paper_tables(ctx)["III"]["cells"]
    attack_names = [a.name for a in attacks]
    rows: list[dict[str, Any]] = []
    for a in [*attack_names, "benign"]:
        for s, col in STRATEGIES.items():
            mine = [r for r in runs if r["attack"] == a and r["strategy"] == s]
            bands = _mean_bands(mine)
            cell = paper.get(a, {}).get(col, {})
            total = (sum(v for v in bands.values() if v is not None)
                     if all(v is not None for v in bands.values()) else None)
            row: dict[str, Any] = {"attack": a, "strategy": s, "paper_column": col, **bands}
            for k, pk in BANDS.items():
                row[f"paper_{k}"] = cell.get(pk)
            row["sum_pct"] = total
            row["sum_ok"] = total is not None and abs(total - 100.0) <= 0.01
            row["envs"] = len(mine)
            row["collisions"] = sum(bool(r["collision"]) for r in mine)
            flagged = [r["anomaly_steps_pct"] for r in mine if "anomaly_steps_pct" in r]
            row["anomaly_steps_pct"] = float(np.mean(flagged)) if flagged else None
            mit = [r["mitigation_pct"] for r in mine if "mitigation_pct" in r]
            row["mitigation_pct"] = float(np.mean(mit)) if mit else None
            rows.append(row)
    bad = [(r["attack"], r["strategy"]) for r in rows if not r["sum_ok"]]
    if bad:
        raise AssertionError(f"THW bands do not sum to 100 % for {bad}")

    fig_path = ctx.out_dir / "fnn-vs-tdnn-thw.png"
    _plot(rows, attack_names, fig_path)
    ctx.report(1.0)

    why = ("Ours differ because the runs come from raccon's closed loop (100 Hz COMP, "
           "first-order actuator lag, radar Kalman filter, message-level V2V) behind its "
           "leader generator, not the paper's RDS1000 simulator and drives; both Predictors "
           "and their thresholds (0.5 % benign message FP, 5-step persistence, val split) are "
           f"trained once on our data set ({ctx.epochs} epochs) and nothing is tuned to match "
           "the paper; the TDNN sees only the last "
           f"{WINDOW_STEPS} V2V accelerations (the held, possibly falsified values), and "
           f"THW is averaged over {len(envs)} environment(s) of {ctx.minutes:g}-minute drives "
           f"(seed {ctx.seed}) with the attacks starting at {ATTACK_START_S:g} s.")
    table = ResultTable(name="table-III",
                        title="THW distribution (% of driving time) under four attacks: "
                              "RACCON with FNN / TDNN Predictor and naive CACC",
                        rows=rows, why=why, markdown=_markdown(rows, attack_names))
    idx = {(r["attack"], r["strategy"]): r for r in rows}
    parts = []
    for a in attack_names:
        parts.append(f"{a}: ideal band " + ", ".join(
            f"{STRATEGIES[s]} {idx[(a, s)]['band_pct'] or 0.0:.1f} %" for s in STRATEGIES))
    summary = (f"RACCON with the FNN (paper inputs) or the univariate TDNN (last "
               f"{WINDOW_STEPS} V2V accelerations) as Predictor, against naive CACC, in "
               f"{len(envs)} environment(s): " + "; ".join(parts) + ". Benign runs: "
               + ", ".join(f"{STRATEGIES[s]} flags {idx[('benign', s)]['anomaly_steps_pct']:.1f} %"
                           for s in ("raccon_fnn", "raccon_tdnn"))
               + " of the steps.")
    return ExperimentResult(
        name="fnn-vs-tdnn", title="FNN vs TDNN Predictor under attacks (Table III)",
        summary=summary, tables=[table], figures=[fig_path],
        extra={"thresholds_fnn": thr_fnn, "thresholds_tdnn": thr_tdnn,
               "fnn_val_mae": min(fnn.val_mae_), "tdnn_val_mae": min(tdnn_model.val_mae_),
               "envs": names, "attacks": attack_names})
