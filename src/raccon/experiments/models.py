"""Fidelity of the ML models (paper section VII): Table II and Table IV.

* :func:`run_architectures` (Table II): five regressors predict the ego's COMP output
  ``a_E^C`` (m/s^2) from the paper's Predictor inputs (:data:`PAPER_FEATURES`, the COMP inputs
  of the previous control step): a Random Forest, an RBF support-vector regression, the FNN of
  the Predictor (:class:`MlpRegressor`, 32 tanh units), a univariate TDNN and a multivariate
  LSTM. All train on the ``train`` rows of every environment of the data set and are scored
  (MAE) on the ``test`` rows of up to six environments that span the three terrains.
* :func:`run_global_vs_env` (Table IV): the FNN trained on all environments (global) against
  one FNN per environment trained on that environment only, scored in every environment.

The sequence models see windows of :data:`WINDOW_STEPS` consecutive control steps of one drive
(never across environments or time gaps); the window's last row is the row being predicted.
The univariate TDNN uses the held V2V acceleration: COMP's feed-forward term ``K_a a_P``
dominates its output in cruise, while the gap's history alone carries neither the own speed
(which sets the desired gap) nor the leader's acceleration. On a 24-environment x 3-minute data
set (5 epochs) its validation MAE was 0.67 m/s^2 on the V2V acceleration against 0.80 on the
gap, 0.80 on the preceding speed and 0.81 on the own speed.
"""

from __future__ import annotations

import contextlib
import copy
import json
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from raccon.experiments.base import ExperimentContext, ExperimentResult, ResultTable
from raccon.onboard.features import PAPER_FEATURES
from raccon.training.train import EnvFeatures, MlpRegressor, dataset_features, one_torch_thread
from raccon.world.environments import get_environment
from raccon.world.executor import shards

#: steps in a TDNN / LSTM input window (0.1 s at the default 100 Hz control rate)
WINDOW_STEPS = 10
#: index in PAPER_FEATURES of the univariate TDNN's series (the held V2V acceleration)
TDNN_FEATURE = PAPER_FEATURES.index("v2v_accel_prev_mps2")
TDNN_SLICE = slice(TDNN_FEATURE, TDNN_FEATURE + 1)  # the TDNN's one series of the windows
#: Table II's columns, in the paper's order
MODELS = ("RF", "FNN", "LSTM", "TDNN", "SVM")
#: Table II's six test environments (Env 1..6) when the data set has them: every terrain,
#: weather and time of day appears at least once
TABLE2_ENVS = ("highway-day-windy", "highway-night-rainy", "suburban-day-clear",
               "suburban-night-snowy", "city-day-rainy", "city-night-snowy")
FIGURE_ENVS = ("highway-day-windy", "city-night-snowy")
SVR_MAX_ROWS = 5000
FIGURE_SPAN_S = 60.0
_WEATHER_KEY = {"clear": "Clear", "windy": "Windy", "snowy": "Snow", "rainy": "Rain"}

_WHY_COMMON = (
    "our data come from raccon's leader generator and physical loop (100 Hz COMP, radar "
    "Kalman filter, V2V latency), not the paper's RDS1000 simulator, and the paper does not "
    "state its MAE units (ours are m/s^2); the largest errors come from COMP's "
    "collision-avoidance switch to -D_max at standstill (city stop-and-go: the gap sits at "
    "g_safe and radar noise flips the law), which the previous step's inputs cannot predict "
    "(training the trusted Predictor on a_P and mapping it through COMP removes them: MAE "
    "0.03-0.05 m/s^2)"
)


# ------------------------------------------------------------------------------ helpers
def _paper_tables(ctx: ExperimentContext) -> dict[str, Any]:
    path = ctx.paper_tables or Path(str(resources.files("raccon") / "reference"
                                        / "paper-tables.json"))
    tables = json.loads(Path(path).read_text(encoding="utf-8"))["tables"]
    assert isinstance(tables, dict)
    return tables


def _stride(ctx: ExperimentContext) -> int:
    """Row subsampling for training (consecutive 10 ms rows are nearly identical)."""
    return 5 if ctx.quick else 10


def _window_ends(f: EnvFeatures) -> np.ndarray:
    """True at rows whose previous WINDOW_STEPS - 1 rows are the contiguous past of the drive."""
    n = len(f.time_s)
    ok = np.zeros(n, bool)
    if n < WINDOW_STEPS:
        return ok
    dt = float(np.median(np.diff(f.time_s))) if n > 1 else 0.0
    span = f.time_s[WINDOW_STEPS - 1:] - f.time_s[:n - WINDOW_STEPS + 1]
    ok[WINDOW_STEPS - 1:] = np.abs(span - (WINDOW_STEPS - 1) * dt) < 0.5 * dt
    return ok


def _windows(X: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """(len(rows), WINDOW_STEPS, n_features) windows ending at ``rows`` (oldest first)."""
    offsets = np.arange(-WINDOW_STEPS + 1, 1)
    return X[rows[:, None] + offsets[None, :]]


def _select(f: EnvFeatures, split: str, stride: int = 1) -> np.ndarray:
    """Row indices of ``split`` where a full window exists, every ``stride``-th."""
    rows = np.flatnonzero((f.split == split) & _window_ends(f))
    return rows[::stride]


def _stack(feats: dict[str, EnvFeatures], split: str, stride: int
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Flat features, windows and targets of ``split`` over all environments."""
    flat, win, y = [], [], []
    for f in feats.values():
        rows = _select(f, split, stride)
        flat.append(f.paper_X[rows])
        win.append(_windows(f.paper_X, rows))
        y.append(f.y[rows])
    return np.concatenate(flat), np.concatenate(win), np.concatenate(y)


class _SeqRegressor:
    """A small torch regressor on input windows: ``kind`` ``"tdnn"`` (an MLP over the window of
    one series) or ``"lstm"`` (an LSTM over the window of all series, last hidden state ->
    linear). Adam on MSE of standardised targets, best epoch on the validation MAE (m/s^2);
    seeded and single-threaded like :class:`MlpRegressor`."""

    def __init__(self, kind: str, hidden: int, epochs: int, batch_size: int = 512,
                 lr: float = 3e-3, seed: int = 0) -> None:
        self.kind = kind
        self.hidden = hidden
        self.epochs = epochs
        self.batch_size = batch_size
        self.lr = lr
        self.seed = seed

    def _net(self, torch: Any, n_in: int) -> Any:
        nn = torch.nn
        if self.kind == "tdnn":
            return nn.Sequential(nn.Flatten(), nn.Linear(WINDOW_STEPS * n_in, self.hidden),
                                 nn.Tanh(), nn.Linear(self.hidden, 1))

        class _Lstm(nn.Module):  # type: ignore[name-defined]
            def __init__(self, n_in: int, hidden: int) -> None:
                super().__init__()
                self.lstm = nn.LSTM(n_in, hidden, batch_first=True)
                self.head = nn.Linear(hidden, 1)

            def forward(self, x: Any) -> Any:
                out, _ = self.lstm(x)
                return self.head(out[:, -1])

        return _Lstm(n_in, self.hidden)

    def fit(self, W: np.ndarray, y: np.ndarray, W_val: np.ndarray, y_val: np.ndarray
            ) -> _SeqRegressor:
        import torch

        flat = W.reshape(-1, W.shape[-1])
        self.x_mean_, self.x_std_ = flat.mean(axis=0), flat.std(axis=0)
        self.x_std_ = np.where(self.x_std_ > 1e-9, self.x_std_, 1.0)
        self.y_mean_ = float(y.mean())
        self.y_std_ = float(y.std()) if y.std() > 1e-9 else 1.0
        with one_torch_thread(), torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.seed)
            net = self._net(torch, W.shape[-1])
            opt = torch.optim.Adam(net.parameters(), lr=self.lr)
            Xt = torch.from_numpy(self._norm(W))
            yt = torch.from_numpy(((y - self.y_mean_) / self.y_std_).astype(np.float32))
            rng = np.random.default_rng(self.seed)
            best, best_state = np.inf, copy.deepcopy(net.state_dict())
            self.val_mae_: list[float] = []
            for _ in range(self.epochs):
                net.train()
                order = torch.from_numpy(rng.permutation(len(Xt)))
                for start in range(0, len(Xt), self.batch_size):
                    idx = order[start:start + self.batch_size]
                    opt.zero_grad(set_to_none=True)
                    loss = torch.mean((net(Xt[idx])[:, 0] - yt[idx]) ** 2)
                    loss.backward()
                    opt.step()
                self.net_ = net
                mae = float(np.mean(np.abs(self.predict(W_val) - y_val)))
                self.val_mae_.append(mae)
                if mae < best:
                    best, best_state = mae, copy.deepcopy(net.state_dict())
            net.load_state_dict(best_state)
            net.eval()
            self.net_ = net
        return self

    def _norm(self, W: np.ndarray) -> np.ndarray:
        return ((W - self.x_mean_) / self.x_std_).astype(np.float32)

    def predict(self, W: np.ndarray) -> np.ndarray:
        import torch

        if not hasattr(self, "net_"):
            raise RuntimeError("_SeqRegressor is not fitted; call fit first")
        self.net_.eval()
        with torch.no_grad():
            out = self.net_(torch.from_numpy(self._norm(W))).numpy()[:, 0]
        return np.asarray(out, float) * self.y_std_ + self.y_mean_


def _table2_envs(names: list[str]) -> list[str]:
    """Up to six environments of the data set: TABLE2_ENVS first, then others by terrain."""
    chosen = [e for e in TABLE2_ENVS if e in names]
    rest = [n for n in names if n not in chosen]
    by_terrain: dict[str, list[str]] = {}
    for n in rest:
        by_terrain.setdefault(get_environment(n).terrain, []).append(n)
    while len(chosen) < 6 and any(by_terrain.values()):
        for terrain in ("highway", "suburban", "city"):
            pool = by_terrain.get(terrain, [])
            if pool and len(chosen) < 6:
                chosen.append(pool.pop(0))
    order = {t: i for i, t in enumerate(("highway", "suburban", "city"))}
    return sorted(chosen, key=lambda n: (order[get_environment(n).terrain],
                                         get_environment(n).index))


# ---------------------------------------------------------------------- Table II
def _predictions(feats: dict[str, EnvFeatures], ctx: ExperimentContext,
                 envs: list[str]) -> dict[str, dict[str, np.ndarray]]:
    """Each model's predictions on the test rows (:func:`_select`) of ``envs``: the five
    fitted at once on ``ctx.workers`` (one task each; every fit seeded and on one thread, so
    the same wherever it runs)."""
    X, W, y = _stack(feats, "train", _stride(ctx))
    X_val, W_val, y_val = _stack(feats, "val", _stride(ctx))
    rng = np.random.default_rng(ctx.seed)
    sub = np.sort(rng.choice(len(X), size=min(SVR_MAX_ROWS, len(X)), replace=False))
    flat, windows = {}, {}
    for env in envs:
        f = feats[env]
        rows = _select(f, "test")
        flat[env], windows[env] = f.paper_X[rows], _windows(f.paper_X, rows)
    tdnn = {env: w[:, :, TDNN_SLICE] for env, w in windows.items()}
    # each model with its own training rows and the inputs it predicts from
    data = {"RF": (X, y, None, None, flat), "SVM": (X[sub], y[sub], None, None, flat),
            "FNN": (X, y, X_val, y_val, flat),
            "TDNN": (W[:, :, TDNN_SLICE], y, W_val[:, :, TDNN_SLICE], y_val, tdnn),
            "LSTM": (W, y, W_val, y_val, windows)}
    order = ("LSTM", "TDNN", "FNN", "RF", "SVM")  # the longest first: the pool's tail
    with shards(ctx.workers) as pool:
        preds = pool.each(_fit_predict, [(name, *data[name]) for name in order],
                          ctx.epochs, ctx.seed, progress=lambda f: ctx.report(0.1 + 0.75 * f))
    return dict(zip(order, preds, strict=True))


def _fit_predict(task: tuple[str, np.ndarray, np.ndarray, np.ndarray | None,
                             np.ndarray | None, dict[str, np.ndarray]],
                 epochs: int, seed: int) -> dict[str, np.ndarray]:
    """One model of Table II fitted (a worker's task), and its predictions on the test
    inputs of each environment (the last item of ``task``), on one thread as it was fitted
    (so the same wherever it runs)."""
    name, A, y, A_val, y_val, tests = task
    model: Any
    if name == "RF":
        from sklearn.ensemble import RandomForestRegressor

        model = RandomForestRegressor(n_estimators=30, max_depth=12, n_jobs=1,
                                      random_state=seed).fit(A, y)
    elif name == "SVM":
        from sklearn.pipeline import make_pipeline
        from sklearn.preprocessing import StandardScaler
        from sklearn.svm import SVR

        model = make_pipeline(StandardScaler(), SVR(kernel="rbf", C=1.0, epsilon=0.05)
                              ).fit(A, y)
    elif A_val is None or y_val is None:
        raise ValueError(f"{name}: the networks need the val rows")
    elif name == "FNN":
        model = MlpRegressor(hidden=32, epochs=epochs, seed=seed).fit(A, y, A_val, y_val)
    else:
        model = _SeqRegressor(name.lower(), hidden=32 if name == "TDNN" else 16,
                              epochs=epochs, seed=seed).fit(A, y, A_val, y_val)
    with one_torch_thread() if name in ("TDNN", "LSTM") else contextlib.nullcontext():
        return {env: np.asarray(model.predict(x), float) for env, x in tests.items()}


def _plot_predictions(series: dict[str, tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]],
                      path: Path) -> None:
    """Predicted vs actual a_E^C over a stretch of test rows, one subplot per environment."""
    fig = Figure(figsize=(10, 3.2 * len(series)), dpi=100)
    axes = fig.subplots(len(series), 1, squeeze=False)[:, 0]
    for ax, (env, (t, actual, preds)) in zip(axes, series.items(), strict=True):
        # break the lines where the test rows jump (block boundaries)
        gap = np.flatnonzero(np.diff(t) > 0.05) + 1
        tt = np.insert(t, gap, np.nan)
        ax.plot(tt, np.insert(actual, gap, np.nan), color="k", lw=1.8,
                label="actual $a_E^C$ (COMP)")
        for name in MODELS:
            ax.plot(tt, np.insert(preds[name], gap, np.nan), lw=0.9, alpha=0.85, label=name)
        ax.set_title(f"{env} (test split)", fontsize=10)
        ax.set_ylabel("ego COMP accel. (m/s²)")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=7, ncol=6)
    axes[-1].set_xlabel("drive time (s)")
    fig.suptitle("Predicted vs actual ego COMP output from the paper's Predictor inputs",
                 fontsize=11)
    fig.tight_layout()
    fig.savefig(path)


def run_architectures(ctx: ExperimentContext) -> ExperimentResult:
    """Table II: MAE of RF, FNN, LSTM, TDNN and SVM in six test environments, and a figure."""
    ctx.out_dir.mkdir(parents=True, exist_ok=True)
    feats = dataset_features(ctx.data_dir)
    ctx.report(0.1)
    envs = _table2_envs(list(feats))
    fig_envs = [e for e in FIGURE_ENVS if e in feats] or list(feats)[:2]
    if len(fig_envs) < 2:
        fig_envs += [e for e in feats if e not in fig_envs][:2 - len(fig_envs)]
    by_model = _predictions(feats, ctx, list(dict.fromkeys([*envs, *fig_envs])))
    paper = _paper_tables(ctx)["II"]["cells"]
    rows: list[dict[str, Any]] = []
    for i, env in enumerate(envs, start=1):
        f = feats[env]
        test = _select(f, "test")
        preds = {name: by_model[name][env] for name in MODELS}
        row: dict[str, Any] = {"test_environment": f"Env {i}", "env": env,
                               "test_rows": int(len(test))}
        for name in MODELS:
            row[name] = float(np.mean(np.abs(preds[name] - f.y[test])))
        for name in MODELS:
            row[f"paper_{name}"] = paper.get(f"Env {i}", {}).get(name)
        rows.append(row)
    ctx.report(0.9)

    series = {}
    for env in fig_envs:
        f = feats[env]
        test = _select(f, "test")
        dt = float(np.median(np.diff(f.time_s)))
        n = max(1, int(round(FIGURE_SPAN_S / dt)))  # the first of the test rows
        series[env] = (f.time_s[test[:n]], f.y[test[:n]],
                       {name: by_model[name][env][:n] for name in MODELS})
    fig_path = ctx.out_dir / "architectures-predictions.png"
    _plot_predictions(series, fig_path)
    ctx.report(1.0)

    best = {r["env"]: MODELS[int(np.argmin([r[m] for m in MODELS]))] for r in rows}
    mapping = ", ".join(f"Env {i} = {e}" for i, e in enumerate(envs, start=1))
    why = (f"The paper's Env 1-6 are unnamed, so Env i is mapped to our i-th chosen "
           f"environment ({mapping}). Ours differ because {_WHY_COMMON}; the SVM is an RBF SVR "
           f"on a random {SVR_MAX_ROWS}-row training subsample, the TDNN sees only the last "
           f"{WINDOW_STEPS} V2V accelerations (so it cannot see the feedback terms of COMP) "
           f"and the networks train for {ctx.epochs} epochs on every {_stride(ctx)}th row.")
    table = ResultTable(name="table-II",
                        title="MAE (m/s^2) of the predicted ego COMP output a_E^C per model",
                        rows=rows, why=why)
    summary = (f"Five regressors trained on the train rows of {len(feats)} environments "
               f"predict the ego's COMP output from the paper's Predictor inputs "
               f"(previous-step V2V acceleration, preceding speed, own speed, gap); test MAE "
               f"in {len(envs)} environments. Best model per environment: "
               + ", ".join(f"{e}: {m}" for e, m in best.items()) + ".")
    return ExperimentResult(name="architectures", title="Fidelity of ML model architectures "
                            "(Table II)", summary=summary, tables=[table], figures=[fig_path],
                            extra={"envs": envs, "figure_envs": fig_envs,
                                   "tdnn_feature": PAPER_FEATURES[TDNN_FEATURE],
                                   "svm": f"sklearn SVR(rbf) on <= {SVR_MAX_ROWS} rows"})


# ---------------------------------------------------------------------- Table IV
def _paper_table4(cells: dict[str, Any], env: str) -> tuple[float | None, float | None]:
    """(Global, Unique) of Table IV for one of our environment names."""
    e = get_environment(env)
    cell = (cells.get(e.terrain.capitalize(), {}).get(e.time_of_day.capitalize(), {})
            .get(_WEATHER_KEY[e.weather], {}))
    return cell.get("Global"), cell.get("Unique")


def _flat(f: EnvFeatures, split: str, stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    rows = np.flatnonzero(f.split == split)[::stride]
    return f.paper_X[rows], f.y[rows]


def _plot_global_vs_env(rows: list[dict[str, Any]], path: Path) -> None:
    fig = Figure(figsize=(max(6.0, 0.45 * len(rows) + 2.0), 4.5), dpi=100)
    ax = fig.subplots()
    x = np.arange(len(rows))
    ax.bar(x - 0.2, [r["global_mae"] for r in rows], 0.4, label="global FNN (all envs)")
    ax.bar(x + 0.2, [r["env_mae"] for r in rows], 0.4, label="environment-specific FNN")
    ax.set_xticks(x, [r["env"] for r in rows], rotation=60, ha="right", fontsize=7)
    ax.set_ylabel("test MAE of a_E^C (m/s²)")
    ax.set_title("Global vs environment-specific Predictor (paper inputs)", fontsize=10)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)


def run_global_vs_env(ctx: ExperimentContext) -> ExperimentResult:
    """Table IV: test MAE of one global FNN vs one FNN per environment, in every environment."""
    ctx.out_dir.mkdir(parents=True, exist_ok=True)
    feats = dataset_features(ctx.data_dir)
    ctx.report(0.1)
    stride = _stride(ctx)
    parts = [_flat(f, "train", stride) for f in feats.values()]
    vparts = [_flat(f, "val", stride) for f in feats.values()]
    glob = MlpRegressor(hidden=32, epochs=ctx.epochs, seed=ctx.seed).fit(
        np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts]),
        np.concatenate([p[0] for p in vparts]), np.concatenate([p[1] for p in vparts]))
    ctx.report(0.3)
    cells = _paper_tables(ctx)["IV"]["cells"]
    rows: list[dict[str, Any]] = []
    for k, (env, f) in enumerate(feats.items()):
        X, y = _flat(f, "train", stride)
        X_val, y_val = _flat(f, "val", stride)
        own = MlpRegressor(hidden=32, epochs=ctx.epochs, seed=ctx.seed).fit(X, y, X_val, y_val)
        X_te, y_te = _flat(f, "test")
        paper_global, paper_env = _paper_table4(cells, env)
        rows.append({"env": env,
                     "global_mae": float(np.mean(np.abs(glob.predict(X_te) - y_te))),
                     "env_mae": float(np.mean(np.abs(own.predict(X_te) - y_te))),
                     "paper_global_mae": paper_global, "paper_env_mae": paper_env})
        ctx.report(0.3 + 0.65 * (k + 1) / len(feats))
    fig_path = ctx.out_dir / "global-vs-env.png"
    _plot_global_vs_env(rows, fig_path)
    ctx.report(1.0)
    n_better = sum(r["global_mae"] <= r["env_mae"] for r in rows)
    why = (f"Paper cells are Table IV's Global and Unique MAE for the same terrain, time of day "
           f"and weather (our snowy/rainy = its Snow/Rain). Ours differ because {_WHY_COMMON}; "
           f"each environment-specific FNN sees only that environment's train rows (every "
           f"{stride}th, {ctx.epochs} epochs), so with short drives it has far less data than "
           f"the global one.")
    table = ResultTable(name="table-IV", title="Test MAE (m/s^2) of the global and the "
                        "environment-specific FNN Predictor", rows=rows, why=why)
    summary = (f"The global FNN (trained on all {len(feats)} environments) is at least as "
               f"accurate as the environment-specific one in {n_better} of {len(rows)} "
               f"environments (paper: in 15 of 24).")
    return ExperimentResult(name="global-vs-env", title="Global vs environment-specific "
                            "Predictors (Table IV)", summary=summary, tables=[table],
                            figures=[fig_path])
