"""Training the Predictors off board and writing a model bundle (paper section IV-B).

Pipeline of :func:`train_bundle`:

1. :func:`dataset_features` replays every environment's benign drives (one per world of
   the data set) through the on-board feature kernel
   (:func:`raccon.onboard.features.replay_features`, the radar Kalman filter and histories
   the vehicle runs), all of them as one batch, so the networks see exactly the inputs the
   vehicle will compute. The first :data:`WARMUP_S` seconds of each drive (filter warm-up)
   are dropped.
2. :class:`MlpRegressor` trains one single-hidden-layer network per feature set (``paper``,
   ``trusted``; the trusted one by default on P's radar track alone, see ``trusted_inputs``
   in :func:`train_bundle`) on the ``train`` rows of all environments to predict (by
   default) the COMP
   output ``comp_accel_mps2``, keeping the epoch with the best ``val`` MAE, and exports it to the
   numpy :class:`raccon.onboard.mlp.MLP` the vehicle runs. The Response Estimator uses the
   trusted inputs and the same target, so the bundle stores the trusted network under
   ``response_estimator`` too (``"same_as": "trusted"``).
3. Test-split MAE per environment, Comparator thresholds per environment calibrated on the
   ``train`` and ``val`` rows (:data:`raccon.training.thresholds.CALIBRATION_SPLITS`, which
   says why not ``val`` alone; the trusted Predictor's widen beyond the
   noise and P's jerk the training drives had, as the radar measures them, see
   :mod:`raccon.onboard.comparator`), and :func:`raccon.onboard.bundle.save_bundle`.

Target. By default (``target="comp_accel"``, the paper's design) the networks predict the COMP
output directly. With ``target="v2v_accel"`` they predict the preceding vehicle's acceleration
as its V2V messages report it (``v2v_accel_mps2``), and the predicted COMP output is that value
put through COMP with the current radar, own speed and the road's ``D_max``, as
:class:`raccon.onboard.runtime.OnboardRuntime` does for such bundles: COMP's collision-avoidance
switching and the raw radar noise then appear in both sides of the residual and cancel, which
the comp_accel networks cannot learn from their inputs. Metrics and thresholds are always on the
predicted COMP output (m/s^2), the quantity the Comparator compares.

``model_version`` is ``"1-"`` followed by the first 12 hex digits of a SHA-256 over the
exported weights and the threshold table: the same data, seed and settings give the same
version (training is bit-reproducible), and any change to what a vehicle would run changes it.
``created_utc`` records when it was made.
"""

from __future__ import annotations

import contextlib
import copy
import hashlib
import json
import platform
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq

import raccon
from raccon.data.dataset import load_manifest
from raccon.onboard.bundle import (
    AdaptiveSpec,
    BundleError,
    BundleMeta,
    DataSpec,
    KalmanSpec,
    ModelSpec,
    ThresholdSpec,
    TrainingSpec,
    save_bundle,
)
from raccon.onboard.comparator import JERK_REFERENCE_PCT, Adaptive, Comparator
from raccon.onboard.features import (
    PAPER_FEATURES,
    TRACK_FEATURES,
    TRUSTED_FEATURES,
    replay_features,
)
from raccon.onboard.filters import filter_gains
from raccon.onboard.mlp import MLP
from raccon.training import thresholds as thr_mod
from raccon.world.config import WorldConfig
from raccon.world.control import get_controller
from raccon.world.environments import get_environment, radar_noise_table
from raccon.world.executor import Shards, shards

#: white-jerk power spectral density of the radar Kalman filter (m^2/s^5), recorded in bundles
JERK_PSD = 0.5
#: seconds dropped at the start of each drive while the filter converges
WARMUP_S = 1.0
#: version of the bundle's model-version scheme (the part before the hash)
MODEL_VERSION_SCHEME = "1"
PREDICTORS: dict[str, tuple[str, ...]] = {"paper": PAPER_FEATURES, "trusted": TRUSTED_FEATURES}
#: what the trusted Predictor reads (``train_bundle(trusted_inputs=...)``, ``raccon train
#: --trusted-inputs``): P's radar track alone (the default), or every trusted feature
TRUSTED_INPUTS: dict[str, tuple[str, ...]] = {"track": TRACK_FEATURES, "all": TRUSTED_FEATURES}
#: no environment's threshold below this fraction of the median over environments
THRESHOLD_FLOOR_FRACTION = 0.75
#: the trusted Predictor's thresholds adapt beyond the training worlds (see
#: :mod:`raccon.onboard.comparator`): the noise scale up to this factor, and the manoeuvre
#: allowance with this filter lag (s): the steady-state radar filter's lag behind a constant
#: jerk is 0.18 s at the nominal radar noise and 0.25 s at twice it, the noisiest world the
#: training mix draws. The paper's Predictor keeps fixed thresholds
NOISE_MAX_SCALE = 2.0
JERK_LAG_S = 0.25
#: the largest manoeuvre allowance (m/s^2 of COMP output: 1.5 m/s^2 of P's acceleration)
ALLOWANCE_MAX_MPS2 = 1.0
ADAPTIVE_PREDICTORS = ("trusted",)

#: bundle target name -> the data set column the networks learn
TARGETS = {"comp_accel": "comp_accel_mps2", "v2v_accel": "v2v_accel_mps2"}
TARGET = TARGETS["comp_accel"]
_INPUT_COLUMNS = ("gap_m", "speed_p_mps", "speed_e_mps", "accel_e_mps2", "v2v_accel_mps2")

Progress = Callable[[float], None]


@dataclass(frozen=True)
class EnvFeatures:
    """One environment's drive after the feature pipeline (warm-up dropped), in time order."""

    paper_X: np.ndarray  # (n, len(PAPER_FEATURES))
    trusted_X: np.ndarray  # (n, len(TRUSTED_FEATURES))
    y: np.ndarray  # (n,) COMP output a_E^C (m/s^2), the target
    split: np.ndarray  # (n,) "train", "val", "test" or "guard"
    v2v_seq: np.ndarray  # (n,) sequence number of the held V2V message (0: none)
    time_s: np.ndarray  # (n,)
    # the COMP inputs of the same step (for the v2v_accel target) and the road's D_max
    v2v_accel_mps2: np.ndarray  # (n,) held V2V acceleration
    gap_m: np.ndarray  # (n,) radar gap
    speed_p_mps: np.ndarray  # (n,) radar preceding speed
    speed_e_mps: np.ndarray  # (n,) own speed
    d_max_mps2: float
    #: (n,) the running mean of the normalised radar innovations after each step (the noise
    #: ratio is its root; the Comparator's noise scale), and whether the filter had settled
    noise_nis: np.ndarray
    settled: np.ndarray

    def X(self, predictor: str) -> np.ndarray:
        return self.paper_X if predictor == "paper" else self.trusted_X

    @property
    def accel_change(self) -> np.ndarray:
        """(n,) the filter's ``a_P`` now less HISTORY_JERK_STEPS ago, 0 where it had not
        settled (the manoeuvre allowance's input, as on board)."""
        return np.where(self.settled, self.trusted_X[:, 2] - self.trusted_X[:, 3], 0.0)

    def target(self, target: str) -> np.ndarray:
        """What a network with bundle target ``target`` learns (m/s^2)."""
        return self.y if target == "comp_accel" else self.v2v_accel_mps2

    def comp(self, output: np.ndarray, target: str) -> np.ndarray:
        """The predicted COMP output a_E^pred for a network's ``output`` (m/s^2)."""
        if target == "comp_accel":
            return output
        return get_controller("cacc")(output, self.speed_p_mps, self.speed_e_mps, self.gap_m,
                                      self.d_max_mps2, self.d_max_mps2)


def _read_env(path: Path) -> dict[str, np.ndarray]:
    cols = (*_INPUT_COLUMNS, "radar_new", "time_s", TARGET, "split", "v2v_seq")
    t = pq.read_table(path, columns=list(cols))
    out = {c: t[c].to_numpy(zero_copy_only=False) for c in cols}
    order = np.argsort(out["time_s"], kind="stable")
    return {c: np.asarray(v)[order] for c, v in out.items()}


def dataset_features(data_dir: Path, progress: Progress | None = None) -> dict[str, EnvFeatures]:
    """Feature arrays of every environment of a data set (keyed by environment name)."""
    data_dir = Path(data_dir)
    manifest = load_manifest(data_dir)
    world = WorldConfig.model_validate(manifest["world"])
    names = [Path(rel).stem for rel in manifest["files"]]
    if not names:
        raise ValueError(f"data set {data_dir} has no environment files")
    raw = [_read_env(data_dir / rel) for rel in manifest["files"]]
    # a data set of several worlds holds one drive per world and environment, end to end: each
    # is replayed as the drive it was (the filter starting afresh, its warm-up dropped), not as
    # one drive whose radar jumps at every change of world (the filter, taking the jump for an
    # outlier, then tracked a gap up to 5.4 m off for about 9 s, rows the network and the
    # thresholds learnt from)
    starts = [float(w["start_s"]) for w in manifest.get("worlds") or []][1:]
    drives: list[dict[str, np.ndarray]] = []
    owner: list[int] = []
    for i, r in enumerate(raw):
        edges = np.searchsorted(r["time_s"], np.array(starts) - 1e-9)
        for lo, hi in zip([0, *edges], [*edges, len(r["time_s"])], strict=True):
            if hi > lo or (lo == 0 and hi == len(r["time_s"])):  # an empty file stays one
                drives.append({c: v[lo:hi] for c, v in r.items()})
                owner.append(i)
    parts = drive_features(drives, [names[i] for i in owner], world, progress)
    return {name: _joined([f for f, o in zip(parts, owner, strict=True) if o == i])
            for i, name in enumerate(names)}


def _columns(features: Sequence[str], read: Sequence[str]) -> tuple[int, ...]:
    """The columns of ``features`` named in ``read``, in column order."""
    return tuple(sorted(features.index(f) for f in read))


def trusted_inputs_of(mlp: MLP) -> str:
    """Which of :data:`TRUSTED_INPUTS` a trusted network reads (``"all"`` where it reads
    another set of columns)."""
    return next((name for name, read in TRUSTED_INPUTS.items()
                 if mlp.inputs_read == _columns(TRUSTED_FEATURES, read)), "all")


def _joined(parts: Sequence[EnvFeatures]) -> EnvFeatures:
    """One environment's drives, in time order, as one :class:`EnvFeatures`."""
    if len(parts) == 1:
        return parts[0]
    fields = {k: np.concatenate([getattr(p, k) for p in parts])
              for k, v in vars(parts[0]).items() if isinstance(v, np.ndarray)}
    return EnvFeatures(**fields, d_max_mps2=parts[0].d_max_mps2)


def drive_features(raw: Sequence[dict[str, np.ndarray]], envs: Sequence[str],
                   world: WorldConfig, progress: Progress | None = None,
                   noise_factor: Mapping[str, float] | None = None) -> list[EnvFeatures]:
    """Replay drives (columns of :data:`_INPUT_COLUMNS` plus ``radar_new``, ``time_s``, the
    target, ``split`` and ``v2v_seq``, in time order) through the on-board feature pipeline.

    All drives run as one batch through :func:`replay_features`; a shorter drive is
    padded with its last row (rows are independent in the filter) and the padding dropped.
    ``envs[i]`` is drive i's environment (its radar noise and ``D_max``); ``noise_factor``
    the radar noise factors per environment the vehicle's filter assumed (a bundle's
    ``radar_noise_factor``; by default the environment table's, which training writes into
    the bundle it makes).
    """
    dt = world.dt_s
    if not raw:
        return []
    lengths = np.array([len(r["time_s"]) for r in raw])
    n_steps, batch = int(lengths.max()), len(raw)

    def stacked(col: str) -> np.ndarray:
        out = np.empty((n_steps, batch))
        for b, r in enumerate(raw):
            v = np.asarray(r[col], float)
            out[:len(v), b] = v
            out[len(v):, b] = v[-1] if len(v) else 0.0
        return out

    inputs = {c: stacked(c) for c in _INPUT_COLUMNS}
    radar_new = stacked("radar_new") > 0.5
    # a vehicle's log says when it was in mitigation: the radar filter then ran with its F_max
    # gain from the next step on (benign data sets never mitigate)
    mode = stacked("mode") if all("mode" in r for r in raw) else np.zeros((n_steps, batch))
    fast = np.zeros((n_steps, batch))
    fast[1:] = mode[:-1]
    table = noise_factor if noise_factor is not None else radar_noise_table()
    factor = np.array([table[n] for n in envs])
    gains = filter_gains(dt, world.sensors.radar_hz, world.sensors.radar_max_hz,
                         world.sensors.gap_noise_m * factor,
                         world.sensors.speed_noise_mps * factor, JERK_PSD)
    if progress is not None:
        progress(0.0)
    rep = replay_features(gains, dt, inputs["gap_m"], inputs["speed_p_mps"],
                          inputs["speed_e_mps"], inputs["accel_e_mps2"],
                          inputs["v2v_accel_mps2"], radar_new, fast)
    paper, trusted = rep.paper, rep.trusted
    out: list[EnvFeatures] = []
    for b, (name, r) in enumerate(zip(envs, raw, strict=True)):
        n = int(lengths[b])
        time_s = np.asarray(r["time_s"], float)
        keep = time_s >= time_s[0] + WARMUP_S - 0.5 * dt if n else np.zeros(0, bool)
        out.append(EnvFeatures(
            paper_X=paper[:n, b][keep], trusted_X=trusted[:n, b][keep],
            y=np.asarray(r[TARGET], float)[keep],
            split=np.asarray(r["split"]).astype(str)[keep],
            v2v_seq=np.asarray(r["v2v_seq"], np.int64)[keep], time_s=time_s[keep],
            **{c: np.asarray(r[c], float)[keep]
               for c in ("v2v_accel_mps2", "gap_m", "speed_p_mps", "speed_e_mps")},
            d_max_mps2=get_environment(name).d_max_mps2,
            noise_nis=rep.noise_nis[:n, b][keep], settled=rep.settled[:n, b][keep]))
    if progress is not None:
        progress(1.0)
    return out


def _std(x: np.ndarray) -> np.ndarray:
    s = x.std(axis=0)
    return np.where(s > 1e-9, s, 1.0)


class MlpRegressor:
    """A single-hidden-layer tanh network trained with PyTorch (Adam, MSE), exported to numpy.

    scikit-learn style: ``__init__`` stores hyperparameters, :meth:`fit` returns ``self``;
    learned state ends in ``_``: ``mlp_`` (the exported :class:`MLP`), ``best_epoch_``
    (1-based), ``val_mae_`` (MAE per epoch on the validation rows, m/s^2).

    Training is bit-reproducible for a given ``seed``: torch's generator is seeded inside
    ``torch.random.fork_rng`` (the caller's global state is left alone), batches are shuffled
    by a seeded ``numpy.random.Generator``, and deterministic algorithms and one thread are
    used while fitting (the previous settings are restored).

    ``inputs`` (column indices; all by default): the columns the network reads. It is fitted
    on those alone and exported over every column, with zero weights on the others, so that
    it runs where the full feature vector is computed (on board) and ignores any finite
    value they hold.
    """

    def __init__(self, hidden: int = 32, epochs: int = 30, batch_size: int = 512,
                 lr: float = 3e-3, seed: int = 0,
                 inputs: Sequence[int] | None = None) -> None:
        self.hidden = hidden
        self.epochs = epochs
        self.batch_size = batch_size
        self.lr = lr
        self.seed = seed
        self.inputs = inputs

    def fit(self, X: np.ndarray, y: np.ndarray, X_val: np.ndarray, y_val: np.ndarray,
            progress: Progress | None = None) -> MlpRegressor:
        import torch

        if self.hidden < 1 or self.epochs < 1 or self.batch_size < 1 or self.lr <= 0:
            raise ValueError("hidden, epochs and batch_size must be >= 1 and lr > 0")
        X, y = np.asarray(X, float), np.asarray(y, float)
        X_val, y_val = np.asarray(X_val, float), np.asarray(y_val, float)
        if len(X) == 0 or len(X_val) == 0:
            raise ValueError("training needs rows in both the train and the val split")
        n_in = X.shape[1]
        given = list(range(n_in)) if self.inputs is None else self.inputs
        whole = isinstance(given, Sequence | np.ndarray) and all(
            isinstance(i, int | np.integer) and not isinstance(i, bool) for i in given)
        cols = np.asarray(given if whole else [], int)
        if cols.size == 0 or len(set(cols.tolist())) != cols.size or not (
                (cols >= 0) & (cols < n_in)).all():
            raise ValueError(f"inputs: got {self.inputs!r}; expected distinct column indices "
                             f"within 0-{n_in - 1}")
        X_val_all = X_val
        X, X_val = X[:, cols], X_val[:, cols]
        x_mean, x_std = X.mean(axis=0), _std(X)
        y_mean, y_std = float(y.mean()), float(_std(y[:, None])[0])
        prev_det = torch.are_deterministic_algorithms_enabled()
        torch.use_deterministic_algorithms(True)
        try:
            with one_torch_thread(), torch.random.fork_rng(devices=[]):
                torch.manual_seed(self.seed)
                net, self.best_epoch_, self.val_mae_ = self._train(
                    torch, (X - x_mean) / x_std, (y - y_mean) / y_std,
                    (X_val - x_mean) / x_std, y_val, y_mean, y_std, progress)
        finally:
            torch.use_deterministic_algorithms(prev_det)
        lin1, lin2 = net[0], net[2]
        # over every column: the unread ones with zero weights (and a neutral normalisation)
        w1 = np.zeros((n_in, self.hidden))
        w1[cols] = lin1.weight.detach().numpy().T.astype(float)
        mean_all, std_all = np.zeros(n_in), np.ones(n_in)
        mean_all[cols], std_all[cols] = x_mean, x_std
        self.mlp_ = MLP(
            weights=(w1, lin2.weight.detach().numpy().T.astype(float)),
            biases=(lin1.bias.detach().numpy().astype(float),
                    lin2.bias.detach().numpy().astype(float)),
            x_mean=mean_all, x_std=std_all, y_mean=y_mean, y_std=y_std, activation="tanh")
        # the export must reproduce torch's predictions (same weights, evaluated in float64)
        check = X_val[: min(len(X_val), 4096)]
        net64 = copy.deepcopy(net).double()
        with torch.no_grad():
            ref = net64(torch.from_numpy((check - x_mean) / x_std)).numpy()[:, 0]
        ref = ref * y_std + y_mean
        diff = float(np.max(np.abs(self.mlp_.predict(X_val_all[: len(check)]) - ref)))
        assert diff <= 1e-5, f"numpy MLP differs from torch by {diff:.3g} m/s^2"
        return self

    def _train(self, torch: Any, Xn: np.ndarray, yn: np.ndarray, Xn_val: np.ndarray,
               y_val: np.ndarray, y_mean: float, y_std: float,
               progress: Progress | None) -> tuple[Any, int, list[float]]:
        nn = torch.nn
        net = nn.Sequential(nn.Linear(Xn.shape[1], self.hidden), nn.Tanh(),
                            nn.Linear(self.hidden, 1))
        opt = torch.optim.Adam(net.parameters(), lr=self.lr)
        Xt = torch.from_numpy(Xn.astype(np.float32))
        yt = torch.from_numpy(yn.astype(np.float32))[:, None]
        Xv = torch.from_numpy(Xn_val.astype(np.float32))
        rng = np.random.default_rng(self.seed)
        n = len(Xt)
        best_mae, best_epoch, best_state = np.inf, 0, copy.deepcopy(net.state_dict())
        history: list[float] = []
        for epoch in range(1, self.epochs + 1):
            net.train()
            order = torch.from_numpy(rng.permutation(n))
            for start in range(0, n, self.batch_size):
                idx = order[start:start + self.batch_size]
                opt.zero_grad(set_to_none=True)
                loss = torch.mean((net(Xt[idx]) - yt[idx]) ** 2)
                loss.backward()
                opt.step()
            net.eval()
            with torch.no_grad():
                pred = net(Xv).numpy()[:, 0].astype(float) * y_std + y_mean
            mae = float(np.mean(np.abs(pred - y_val)))
            history.append(mae)
            if mae < best_mae:
                best_mae, best_epoch, best_state = mae, epoch, copy.deepcopy(net.state_dict())
            if progress is not None:
                progress(epoch / self.epochs)
        net.load_state_dict(best_state)
        net.eval()
        return net, best_epoch, history

    def predict(self, X: np.ndarray) -> np.ndarray:
        if not hasattr(self, "mlp_"):
            raise RuntimeError("MlpRegressor is not fitted; call fit first")
        return self.mlp_.predict(np.asarray(X, float))


@contextlib.contextmanager
def one_torch_thread() -> Iterator[None]:
    """torch on one thread inside (the setting before restored after): a fit or a prediction
    that is the same, bit for bit, in any process."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _fit(task: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
         settings: MlpRegressor, progress: Progress | None) -> tuple[MLP, int]:
    """One network fitted on ``task`` (train rows and targets, val rows and targets) with
    the hyperparameters of ``settings`` (an unfitted regressor): its export and best epoch
    (what a worker sends back)."""
    X, y, X_val, y_val = task
    reg = copy.copy(settings).fit(X, y, X_val, y_val, progress=progress)
    return reg.mlp_, reg.best_epoch_


def _rows(feats: dict[str, EnvFeatures], predictor: str, split: str,
          target: str = "comp_accel",
          extra: Sequence[EnvFeatures] = ()) -> tuple[np.ndarray, np.ndarray]:
    parts = [*feats.values(), *extra]
    X = np.concatenate([f.X(predictor)[f.split == split] for f in parts])
    y = np.concatenate([f.target(target)[f.split == split] for f in parts])
    return X, y


def predicted_comp(mlp: MLP, f: EnvFeatures, predictor: str,
                   target: str = "comp_accel") -> np.ndarray:
    """a_E^pred over an environment's rows for a network of ``predictor`` and ``target``."""
    return f.comp(mlp.predict(f.X(predictor)), target)


def _model_version(models: dict[str, MLP], per_env: dict[str, dict[str, float]],
                   adaptive: Mapping[str, AdaptiveSpec] | None = None) -> str:
    h = hashlib.sha256()
    for name in sorted(models):
        for key, arr in sorted(models[name].to_arrays(name).items()):
            h.update(key.encode())
            h.update(np.ascontiguousarray(arr, dtype="<f8").tobytes())
    h.update(json.dumps(per_env, sort_keys=True).encode())
    if adaptive:  # how the thresholds adapt is part of what the vehicle runs
        h.update(json.dumps({k: v.model_dump(mode="json") for k, v in adaptive.items()},
                            sort_keys=True).encode())
    return f"{MODEL_VERSION_SCHEME}-{h.hexdigest()[:12]}"


def _versions() -> dict[str, str]:
    import torch

    return {"raccon": raccon.__version__, "numpy": np.__version__, "torch": torch.__version__,
            "python": platform.python_version()}


def train_bundle(data_dir: Path, out_dir: Path, *, epochs: int = 30, hidden: int = 32,
                 seed: int = 0, batch_size: int = 512, lr: float = 3e-3,
                 target_fp_pct: float = 0.5, persistence_steps: int = 5,
                 target: str = "default", progress: Progress | None = None,
                 extra_train: Sequence[EnvFeatures] = (),
                 provenance: dict[str, Any] | None = None,
                 feats: dict[str, EnvFeatures] | None = None,
                 adapt: bool = True, jerk_lag_s: float = JERK_LAG_S,
                 jerk_reference_pct: float = JERK_REFERENCE_PCT,
                 noise_max_scale: float = NOISE_MAX_SCALE,
                 allowance_max_mps2: float = ALLOWANCE_MAX_MPS2,
                 trusted_inputs: str | None = None,
                 workers: int | Shards = 1) -> Path:
    """Train the ``paper`` and ``trusted`` Predictors on a data set and write a bundle.

    Thresholds per environment come from the ``train`` and ``val`` rows
    (:data:`~raccon.training.thresholds.CALIBRATION_SPLITS`) with
    :func:`raccon.training.thresholds.calibrate_threshold` (benign message-level FP rate
    ``<= target_fp_pct`` %, ``persistence_steps`` consecutive exceedances, 1.1 margin); the
    bundle records the method as ``"raccon-trainval-message-fp"`` (``thresholds.split``
    unset, so that vehicles on older software still load it) and the FP on those rows,
    in-sample (``val_message_fp_pct``, so named since the calibration used ``val`` alone).
    ``target`` is ``"comp_accel"`` (predict a_E^C) or ``"v2v_accel"`` (see the module docstring) for
    both predictors, or ``"default"``: the paper-faithful Predictor predicts a_E^C as in the
    paper, the trusted one (and the Response Estimator) ``v2v_accel``, which cancels COMP's
    collision-avoidance switching at standstill on both sides of the residual. MAE (m/s^2)
    is on the predicted COMP output per environment and split. ``extra_train`` adds drives whose
    ``"train"`` rows join the training set (the fleet's logs, see :mod:`raccon.fleet.retrain`);
    validation, thresholds and metrics stay on the data set alone. ``provenance`` is recorded
    under ``data.fleet``. ``feats`` is :func:`dataset_features` of ``data_dir`` when the caller
    has it already (it is not computed again). ``adapt`` lets the trusted Predictor's
    thresholds adapt beyond the training worlds (off: fixed, as before v2's adaptation), with
    the manoeuvre allowance's filter lag ``jerk_lag_s`` beyond the ``jerk_reference_pct``
    percentile of P's jerk in the training drives, the noise scale up to ``noise_max_scale``
    and the allowance up to ``allowance_max_mps2``. ``trusted_inputs``: ``"track"`` has the
    trusted Predictor (and the Response Estimator, the same network) read only P's radar
    track (:data:`~raccon.onboard.features.TRACK_FEATURES`), none of the inputs that follow
    how the ego drives; ``"all"`` reads every trusted feature, as bundles did before (see
    :data:`TRUSTED_INPUTS`). By default ``"track"`` where the trusted network predicts P's
    reported acceleration (the default target) and ``"all"`` where it predicts COMP's output,
    which depends on the gap and the own speed. ``workers`` > 1 (or a pool) fits the two
    networks at once, the paper one in a worker process and the trusted one here; each fit
    is the same, bit for bit, wherever it runs (one thread, seeded), so the bundle is too.
    Returns the bundle directory.
    """
    data_dir, out_dir = Path(data_dir), Path(out_dir)
    if (out_dir / "bundle.json").exists():
        raise BundleError(f"{out_dir} already holds a bundle; bundles are never edited in place")
    if not 0.0 <= target_fp_pct < 100.0 or persistence_steps < 1:
        raise ValueError("target_fp_pct must be in [0, 100) and persistence_steps >= 1")
    if target != "default" and target not in TARGETS:
        raise ValueError(f"unknown target {target!r}; expected default or one of "
                         f"{', '.join(TARGETS)}")
    tmap = ({"paper": "comp_accel", "trusted": "v2v_accel"} if target == "default"
            else {"paper": target, "trusted": target})
    if trusted_inputs is None:
        trusted_inputs = "track" if tmap["trusted"] == "v2v_accel" else "all"
    if trusted_inputs not in TRUSTED_INPUTS:
        raise ValueError(f"trusted_inputs: got {trusted_inputs!r}; expected one of "
                         f"{', '.join(map(repr, TRUSTED_INPUTS))}")

    def stage(lo: float, hi: float) -> Progress | None:
        if progress is None:
            return None
        cb = progress
        return lambda frac: cb(lo + (hi - lo) * frac)

    manifest = load_manifest(data_dir)
    if feats is None:
        feats = dataset_features(data_dir, progress=stage(0.0, 0.2))
    reads = {"paper": PAPER_FEATURES, "trusted": TRUSTED_INPUTS[trusted_inputs]}
    settings = {name: MlpRegressor(hidden=hidden, epochs=epochs, batch_size=batch_size, lr=lr,
                                   seed=seed, inputs=list(_columns(feats_of, reads[name])))
                for name, feats_of in PREDICTORS.items()}
    tasks = [(*_rows(feats, name, "train", tmap[name], extra_train),
              *_rows(feats, name, "val", tmap[name])) for name in PREDICTORS]
    with shards(workers) as pool:
        if pool.in_process:  # one after the other, each epoch on the progress bar
            spans = [(0.2, 0.6), (0.6, 0.98)]
            fitted = [_fit(task, settings[name], stage(*span))
                      for name, task, span in zip(PREDICTORS, tasks, spans, strict=True)]
        else:  # the paper network in a worker, the trusted one here, its epochs on the bar
            # (each on one thread, seeded: the same wherever it runs)
            paper = pool.background(_fit, tasks[0], settings["paper"], None)
            trusted = _fit(tasks[1], settings["trusted"], stage(0.2, 0.98))
            fitted = [paper(), trusted]
    models: dict[str, MLP] = {}
    best_epoch: dict[str, int] = {}
    for name, (mlp, epoch) in zip(PREDICTORS, fitted, strict=True):
        models[name] = mlp
        best_epoch[name] = epoch
    models["response_estimator"] = models["trusted"]

    mae: dict[str, dict[str, dict[str, float | None]]] = {
        split: {name: {} for name in models} for split in ("test", "val")}
    per_env: dict[str, dict[str, float]] = {name: {} for name in PREDICTORS}
    val_fp: dict[str, dict[str, float]] = {name: {} for name in PREDICTORS}
    residuals: dict[tuple[str, str], np.ndarray] = {}
    signed_residuals: dict[tuple[str, str], np.ndarray] = {}
    adaptive_specs: dict[str, AdaptiveSpec] = {}
    dt_s = WorldConfig.model_validate(manifest["world"]).dt_s
    calib = {env: np.isin(f.split, thr_mod.CALIBRATION_SPLITS) for env, f in feats.items()}
    for name in PREDICTORS:
        for env, f in feats.items():
            signed = f.y - predicted_comp(models[name], f, name, tmap[name])
            residual = np.abs(signed)
            for split in ("test", "val"):
                rows = f.split == split
                mae[split][name][env] = float(residual[rows].mean()) if rows.any() else None
            residuals[(name, env)] = residual
            signed_residuals[(name, env)] = signed
        # the Comparator's own calibration (train and val rows), with its floor at a fraction
        # of the median: an environment's drive can miss its rare manoeuvres
        adaptive = (Adaptive(max_scale=noise_max_scale, jerk_lag_s=jerk_lag_s,
                             allowance_max_mps2=allowance_max_mps2)
                    if name in ADAPTIVE_PREDICTORS and adapt else None)
        comparator = Comparator(persistence_steps=persistence_steps,
                                target_fp_pct=target_fp_pct,
                                floor_fraction=THRESHOLD_FLOOR_FRACTION).fit(
            {env: residuals[(name, env)] for env in feats},
            {env: f.v2v_seq for env, f in feats.items()},
            {env: calib[env] for env in feats},
            adaptive=adaptive,
            noise_nis={env: f.noise_nis for env, f in feats.items()},
            accel_change={env: f.accel_change for env, f in feats.items()},
            jerk_reference_pct=jerk_reference_pct)
        per_env[name] = dict(comparator.thresholds_)
        a = comparator.adaptive_
        if a is not None:
            adaptive_specs[name] = AdaptiveSpec.of(a)
        for env, f in feats.items():  # on the residual as the thresholds see it on board
            val_fp[name][env] = thr_mod.message_fp_pct(
                comparator.compared_residual(env, signed_residuals[(name, env)], f.noise_nis,
                                             f.accel_change, dt_s),
                f.v2v_seq, per_env[name][env], persistence_steps, mask=calib[env])
    for split in mae:
        mae[split]["response_estimator"] = dict(mae[split]["trusted"])
    meta = BundleMeta(
        model_version=_model_version(models, per_env, adaptive_specs),
        created_utc=datetime.now(UTC).replace(microsecond=0),
        default_predictor="trusted",
        models={
            "paper": ModelSpec.for_network(
                "paper", models["paper"], target=tmap["paper"],
                target_column=TARGETS[tmap["paper"]], best_epoch=best_epoch["paper"]),
            "trusted": ModelSpec.for_network(
                "trusted", models["trusted"], target=tmap["trusted"],
                target_column=TARGETS[tmap["trusted"]], best_epoch=best_epoch["trusted"]),
            "response_estimator": ModelSpec.for_network(
                "response_estimator", models["response_estimator"], target=tmap["trusted"],
                target_column=TARGETS[tmap["trusted"]], same_as="trusted"),
        },
        thresholds=ThresholdSpec(
            method=thr_mod.METHOD,
            # the method names the rows (train and val); "split" stays unset, since a vehicle
            # on the software before this method knows only one split there and would
            # refuse the bundle
            split=None,
            target_fp_pct=target_fp_pct,
            persistence_steps=persistence_steps,
            safety_margin=thr_mod.SAFETY_MARGIN,
            floor_fraction_of_median=THRESHOLD_FLOOR_FRACTION,
            per_env=per_env,
            val_message_fp_pct=val_fp,  # NaN (no message held) is recorded as null
            adaptive=adaptive_specs or None,
        ),
        metrics={"mae_test": mae["test"], "mae_val": mae["val"]},
        data=DataSpec(
            manifest_sha256=manifest["content_sha256"],
            seed=manifest.get("seed"),
            minutes=manifest.get("minutes"),
            path=str(data_dir.resolve()),
            environments=list(feats),
            warmup_s=WARMUP_S,
            fleet=provenance,
        ),
        # the nominal world: what the on-board runtime assumes about its vehicle and sensors
        world=WorldConfig.model_validate(manifest["world"]),
        kalman=KalmanSpec(jerk_psd=JERK_PSD, radar_noise="sensors noise x radar_noise_factor",
                          radar_noise_factor=radar_noise_table()),
        versions=_versions(),
        training=TrainingSpec(epochs=epochs, hidden=hidden, seed=seed, lr=lr,
                              batch_size=batch_size, best_epoch=best_epoch, loss="mse",
                              optimizer="adam", selection="best val MAE"),
    )
    path = save_bundle(out_dir, meta, models)
    if progress is not None:
        progress(1.0)
    return path
