"""Model bundles: a versioned directory that a vehicle loads without torch.

Layout::

    MODEL_DIR/
      bundle.json   metadata: a :class:`BundleMeta`, schema ``raccon.bundle/2``
      weights.npz   numpy arrays of every network (framework-neutral)

``bundle.json`` (:class:`BundleMeta`, every section typed and checked) holds:

* ``schema_version`` (``raccon.bundle/2``), ``model_version``, ``created_utc``;
* ``models``: for ``paper``, ``trusted`` and ``response_estimator`` (:class:`ModelSpec`) the
  feature names, activation, hidden sizes and target (``comp_accel`` or ``v2v_accel``);
* ``default_predictor`` (``paper`` or ``trusted``);
* ``thresholds`` (:class:`ThresholdSpec`): ``method``, ``persistence_steps``,
  ``target_fp_pct`` and, per predictor, a table environment -> threshold in m/s^2
  (``per_env``; positive and finite), plus the calibration's details;
* ``world``: the :class:`~raccon.world.config.WorldConfig` the training data came from. It is
  the vehicle's *nominal* model of itself and its sensors (actuator lag, control step, radar
  rates and noise levels) that the on-board runtime uses, never the live simulation world;
* ``kalman`` (:class:`KalmanSpec`): the radar filter's settings (``jerk_psd``, and
  ``radar_noise_factor``: per environment, the factor on the radar noise the filter assumes;
  a bundle written before it existed gets the release's environment table at load);
* ``data`` (:class:`DataSpec`): the data set's manifest hash, seed, path and environments, and
  for a fleet retraining which logs went in (``data.fleet``, :class:`FleetProvenance`);
* ``training`` (:class:`TrainingSpec`): the hyperparameters;
* ``metrics`` (free-form: MAE per environment and split, per model) and ``versions`` (the
  libraries that made it).

Writing (:func:`save_bundle`) validates the metadata before anything is written; loading
(:func:`load_bundle`) validates it again, checks the feature schema against this runtime's,
the presence, shapes and finiteness of the weights, and refuses a bundle that does not match
with a :class:`BundleError` naming the file, each bad field and its value, and what to do.

Versions. A ``raccon.bundle/1`` bundle (the untyped format of earlier releases) is migrated
at load, in memory (:func:`migrate_v1`; its files are never rewritten): the defaults the v1
reader applied are made explicit (a model's ``target`` ``comp_accel`` and ``activation``
``tanh``, ``thresholds.persistence_steps`` 1, ``kalman.jerk_psd`` 0.5) and the result must
then be a valid ``raccon.bundle/2``. A v1 bundle that lacks what cannot be defaulted (the
thresholds, the world it was trained for, ...) is refused with the fields named and the advice
to retrain. Any other schema is refused.
"""

from __future__ import annotations

import copy
import difflib
import json
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import (
    AfterValidator,
    AwareDatetime,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    ValidationError,
    model_validator,
)
from pydantic_core import PydanticCustomError

from raccon.onboard.comparator import Adaptive, Comparator
from raccon.onboard.features import (
    HISTORY_JERK_STEPS,
    NOISE_NIS_CLIP,
    NOISE_SAMPLE_MAX_S,
    NOISE_SETTLE_S,
    NOISE_TAU_S,
    PAPER_FEATURES,
    TRUSTED_FEATURES,
)
from raccon.onboard.mlp import MLP
from raccon.validation_errors import (
    NOT_GIVEN,
    NamedErrorsModel,
    field_error,
    field_errors,
    format_validation_error,
)
from raccon.world.config import WorldConfig
from raccon.world.environments import ENVIRONMENTS, radar_noise_table

BUNDLE_SCHEMA = "raccon.bundle/2"
#: the previous schema, migrated at load (:func:`migrate_v1`)
BUNDLE_SCHEMA_V1 = "raccon.bundle/1"
#: what a refused bundle's error tells the user to do
RETRAIN_HINT = "retrain with `raccon train --data DATASET --out NEW_DIR`"
#: the Kalman jerk PSD (m^2/s^5) a raccon.bundle/1 bundle without ``kalman.jerk_psd`` ran with
V1_DEFAULT_JERK_PSD = 0.5

MODEL_FEATURES: dict[str, tuple[str, ...]] = {
    "paper": PAPER_FEATURES,
    "trusted": TRUSTED_FEATURES,
    "response_estimator": TRUSTED_FEATURES,
}

Predictor = Literal["paper", "trusted"]
ModelName = Literal["paper", "trusted", "response_estimator"]
Target = Literal["comp_accel", "v2v_accel"]
PREDICTORS: tuple[Predictor, ...] = ("paper", "trusted")


class BundleError(ValueError):
    """A model bundle is missing, corrupt or does not match this runtime."""


# ------------------------------------------------------------------ field types
def _not_bool(value: Any) -> Any:
    if isinstance(value, bool):
        raise PydanticCustomError("number_type", "expected a number, not a boolean")
    return value


def _nan_to_none(value: Any) -> Any:
    """A rate that could not be computed (no message held) is ``null``, not ``NaN``."""
    return None if isinstance(value, float) and value != value else value


def _known_env(name: str) -> str:
    if name not in ENVIRONMENTS:
        close = difflib.get_close_matches(name, list(ENVIRONMENTS), n=1, cutoff=0.8)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise PydanticCustomError(
            "unknown_environment", "unknown environment{hint}; expected a terrain-time-weather "
            "name such as 'highway-day-clear'", {"hint": hint})
    return name


EnvName = Annotated[str, AfterValidator(_known_env)]
# numbers are JSON numbers (a string such as "0.2" is refused, not converted); not booleans
PositiveFinite = Annotated[float, BeforeValidator(_not_bool), Field(gt=0, strict=True)]
NonNegativeFinite = Annotated[float, BeforeValidator(_not_bool), Field(ge=0, strict=True)]
Percent = Annotated[float, BeforeValidator(_not_bool), Field(ge=0, le=100, strict=True)]
StrictPositiveInt = Annotated[int, Field(ge=1, strict=True)]
NonNegativeInt = Annotated[int, Field(ge=0, strict=True)]
FpPct = Annotated[Percent | None, BeforeValidator(_nan_to_none)]
Text = Annotated[str, Field(min_length=1)]


class _Section(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


# ------------------------------------------------------------------ sections
class ModelSpec(_Section):
    """One network: what it reads, its shape and what it predicts."""

    features: list[str] = Field(description="input feature names, in order")
    activation: Literal["tanh", "relu"]
    hidden: list[StrictPositiveInt] = Field(description="hidden layer widths")
    target: Target = Field(description="comp_accel: a_E^C directly; v2v_accel: the preceding "
                                       "vehicle's reported acceleration, mapped through COMP")
    target_column: str | None = Field(None, description="the data set column it learned")
    best_epoch: StrictPositiveInt | None = None
    same_as: ModelName | None = Field(None, description="the model whose network this one is")

    @model_validator(mode="after")
    def _check_column(self) -> ModelSpec:
        if self.target_column is not None and self.target_column != f"{self.target}_mps2":
            raise field_error("target_column", self.target_column,
                              f"expected {self.target}_mps2 for target {self.target!r}")
        return self

    @classmethod
    def for_network(cls, name: str, mlp: MLP, **fields: Any) -> ModelSpec:
        """The spec of network ``mlp`` stored as ``name`` (features, activation, hidden sizes
        from the network; ``target`` etc. from ``fields``)."""
        return cls(features=list(MODEL_FEATURES[name]), activation=mlp.activation,
                   hidden=_hidden(mlp), **fields)


class PaperThreeStage(_Section):
    """How the paper's three-stage selection (``raccon reproduce``, thresholds experiment)
    replaced one predictor's thresholds of a source bundle."""

    predictor: Predictor
    source_bundle: Text
    source_method: str | None = None
    envs: list[EnvName]
    kept_from_source: list[EnvName]
    fp_cap_pct: Percent
    selection: dict[EnvName, dict[str, Any]]


class AdaptiveSpec(_Section):
    """How one predictor's thresholds adapt to what the trusted sensors see beyond the
    training worlds (see :mod:`raccon.onboard.comparator`): a threshold times the noise ratio
    over its environment's reference (within 1 and ``max_scale``), plus ``K_A x jerk_lag_s``
    times P's jerk beyond the jerk reference."""

    tau_s: PositiveFinite = Field(description="time constant of the noise ratio's running "
                                              "mean (s); the runtime's own (NOISE_TAU_S)")
    nis_clip: PositiveFinite = Field(description="the most one radar sample adds (NIS)")
    settle_s: PositiveFinite = Field(description="how long the filter tracks the radar before "
                                     "a sample counts (s); the runtime's (NOISE_SETTLE_S)")
    sample_max_s: PositiveFinite = Field(description="the most time one sample stands for "
                                         "(s); the runtime's (NOISE_SAMPLE_MAX_S)")
    jerk_steps: StrictPositiveInt = Field(description="the jerk window in control steps; the "
                                          "runtime's (HISTORY_JERK_STEPS)")
    max_scale: Annotated[float, Field(ge=1, le=100, strict=True)] = Field(
        description="the largest factor on a threshold, within [1, 100]")
    reference: dict[EnvName, PositiveFinite] = Field(
        min_length=1, description="per environment, the noise ratio the thresholds were "
        "calibrated at (the median over the training drives)")
    jerk_lag_s: Annotated[float, Field(ge=0, le=2, strict=True)] = Field(
        description="the radar filter's lag behind a change of P's acceleration (s), within "
                    "[0, 2]: the manoeuvre allowance per m/s^3 of P's jerk is K_A times it")
    jerk_reference: dict[EnvName, NonNegativeFinite] = Field(
        min_length=1, description="per environment, the change of P's filtered acceleration "
        "over the jerk window (m/s^2) the thresholds were calibrated over (a high "
        "percentile in the training drives, the 99th by default): the allowance counts only "
        "what exceeds it")
    jerk_reference_pct: Annotated[float, Field(ge=0, le=100, strict=True)] = Field(
        description="the percentile of P's jerk in the training drives the jerk reference "
                    "is, within [0, 100]")
    allowance_max_mps2: Annotated[float, Field(ge=0, le=5, strict=True)] = Field(
        description="the largest manoeuvre allowance (m/s^2), within [0, 5]")

    @classmethod
    def of(cls, a: Adaptive) -> AdaptiveSpec:
        """The spec of a fitted adaptation, with this runtime's constants."""
        return cls(tau_s=NOISE_TAU_S, nis_clip=NOISE_NIS_CLIP, settle_s=NOISE_SETTLE_S,
                   sample_max_s=NOISE_SAMPLE_MAX_S, jerk_steps=HISTORY_JERK_STEPS,
                   max_scale=a.max_scale, reference=dict(a.reference),
                   jerk_lag_s=a.jerk_lag_s, jerk_reference=dict(a.jerk_reference),
                   jerk_reference_pct=a.jerk_reference_pct,
                   allowance_max_mps2=a.allowance_max_mps2)

    @model_validator(mode="after")
    def _check_runtime(self) -> AdaptiveSpec:
        for name, value, ours in (("tau_s", self.tau_s, NOISE_TAU_S),
                                  ("nis_clip", self.nis_clip, NOISE_NIS_CLIP),
                                  ("settle_s", self.settle_s, NOISE_SETTLE_S),
                                  ("sample_max_s", self.sample_max_s, NOISE_SAMPLE_MAX_S),
                                  ("jerk_steps", self.jerk_steps, HISTORY_JERK_STEPS)):
            if value != ours:
                raise field_error(name, value, f"this runtime adapts thresholds with "
                                  f"{name} {ours:g}; the references were measured with "
                                  f"another ({RETRAIN_HINT})")
        return self


class ThresholdSpec(_Section):
    """The Comparator's thresholds and how they were calibrated."""

    method: Text
    persistence_steps: StrictPositiveInt = Field(
        description="consecutive exceedances before a flag, at least 1")
    per_env: dict[Predictor, dict[EnvName, PositiveFinite]] = Field(
        description="per predictor: environment -> threshold (m/s^2, positive and finite)")
    target_fp_pct: Annotated[float, BeforeValidator(_not_bool),
                             Field(ge=0, lt=100, strict=True)] | None = (
        Field(None, description="benign message-level FP target of the calibration (%)"))
    split: Literal["train", "val", "test", "train+val"] | None = Field(
        None, description="the data set's split the thresholds were calibrated on, where one "
        "split was (the method raccon-val-message-fp: val); unset where the method names "
        "the rows (raccon-trainval-message-fp: train and val)")
    safety_margin: Annotated[float, Field(ge=1, strict=True)] | None = None
    floor_fraction_of_median: Annotated[float, Field(ge=0, le=1, strict=True)] | None = None
    val_message_fp_pct: dict[Predictor, dict[EnvName, FpPct]] | None = Field(
        None, description="per predictor and environment, the benign message-level FP (%) "
        "on the calibration rows (``split``)")
    methods_per_predictor: dict[Predictor, str | None] | None = None
    paper_three_stage: PaperThreeStage | None = None
    adaptive: dict[Predictor, AdaptiveSpec] | None = Field(
        None, description="per predictor whose thresholds adapt to the noise and P's jerk "
        "the radar measures: how (absent: fixed thresholds)")


class KalmanSpec(_Section):
    """The radar Kalman filter's settings."""

    jerk_psd: PositiveFinite = Field(description="white-jerk power spectral density (m^2/s^5)")
    radar_noise: str | None = Field(None, description="how the measurement noise is set")
    radar_noise_factor: dict[EnvName, PositiveFinite] = Field(
        min_length=1, description="per environment, the factor on the sensors' radar "
        "noise that the filter assumes (the radar's degradation in that weather and light)")


class FleetProvenance(_Section):
    """What a fleet retraining took from the vehicles' logs (:mod:`raccon.fleet.retrain`)."""

    batches_used: list[str]
    rows: dict[str, NonNegativeInt]
    rows_per_vehicle: dict[str, NonNegativeInt]
    guard_s: NonNegativeFinite
    vehicle_cap: NonNegativeFinite
    screen: bool
    quarantine_pct: NonNegativeFinite
    sustained_thresholds: dict[EnvName, NonNegativeFinite]
    sustained_window_s: PositiveFinite
    residual: str


class DataSpec(_Section):
    """The data set the networks were trained, validated and calibrated on."""

    manifest_sha256: Annotated[str, Field(pattern=r"^[0-9a-f]{64}$")] = Field(
        description="content hash of the data set (its manifest's content_sha256)")
    seed: int | None = None
    minutes: PositiveFinite | None = None
    path: str | None = None
    environments: list[EnvName] = Field(default_factory=list)
    warmup_s: NonNegativeFinite | None = None
    fleet: FleetProvenance | None = Field(None, description="fleet logs added to the training "
                                                            "rows (fleet retraining only)")


class TrainingSpec(_Section):
    """Training hyperparameters."""

    epochs: StrictPositiveInt
    hidden: StrictPositiveInt
    seed: int
    lr: PositiveFinite
    batch_size: StrictPositiveInt
    best_epoch: dict[Predictor, StrictPositiveInt]
    loss: str
    optimizer: str
    selection: str


class BundleMeta(NamedErrorsModel):
    """The content of ``bundle.json`` (schema ``raccon.bundle/2``), validated.

    ``BundleMeta(...)`` raises :class:`~raccon.validation_errors.NamedValidationError` (one
    ``field: got VALUE; reason`` line per problem); :func:`load_bundle` and :func:`save_bundle`
    turn errors into a :class:`BundleError`.
    """

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)
    error_header = "invalid bundle metadata"

    schema_version: Literal["raccon.bundle/2"] = "raccon.bundle/2"
    model_version: Text
    created_utc: AwareDatetime
    default_predictor: Predictor
    models: dict[ModelName, ModelSpec]
    thresholds: ThresholdSpec
    world: WorldConfig = Field(description="the nominal world the training data came from; "
                                           "the on-board runtime's vehicle and sensor model")
    kalman: KalmanSpec
    data: DataSpec | None = None
    training: TrainingSpec | None = None
    metrics: dict[str, Any] = Field(default_factory=dict)
    versions: dict[str, str] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _check_models_and_tables(self) -> BundleMeta:
        problems: list[tuple[tuple[str, ...], Any, str]] = []
        for name in MODEL_FEATURES:
            if name not in self.models:
                problems.append((("models", name), NOT_GIVEN,
                                 "a required model (a bundle holds the paper and trusted "
                                 "Predictors and the response_estimator)"))
        for name, spec in self.models.items():
            expected = list(MODEL_FEATURES[name])
            if spec.features != expected:
                problems.append((("models", name, "features"), spec.features,
                                 f"the model was trained on features other than the ones this "
                                 f"runtime computes: expected {expected}"))
            if spec.same_as is not None and spec.same_as not in self.models:
                problems.append((("models", name, "same_as"), spec.same_as,
                                 "names a model the bundle does not hold"))
        for pred in PREDICTORS:
            if not self.thresholds.per_env.get(pred):
                got = self.thresholds.per_env.get(pred, NOT_GIVEN)
                problems.append((("thresholds", "per_env", pred), got,
                                 "every predictor needs a threshold table (environment -> "
                                 "m/s^2) with at least one environment"))
        for pred, adapt in (self.thresholds.adaptive or {}).items():
            table = self.thresholds.per_env.get(pred, {})
            for name, refs in (("reference", adapt.reference),
                               ("jerk_reference", adapt.jerk_reference)):
                missing = sorted(set(table) - set(refs))
                if missing:
                    problems.append((("thresholds", "adaptive", pred, name), sorted(refs),
                                     f"no value for environment(s) {missing}, which have "
                                     "thresholds"))
        if problems:
            raise field_errors(problems, "BundleMeta")
        return self

    def to_json(self) -> str:
        """The ``bundle.json`` text."""
        return json.dumps(self.model_dump(mode="json"), indent=1, sort_keys=True)


# ------------------------------------------------------------------ reading and migration
def migrate_v1(raw: Mapping[str, Any]) -> dict[str, Any]:
    """The content of a ``raccon.bundle/1`` ``bundle.json`` as ``raccon.bundle/2`` (a new dict;
    ``raw`` is left alone). Only the defaults the v1 reader applied are filled in; the result
    still has to validate as :class:`BundleMeta` (the caller does that)."""
    out = copy.deepcopy(dict(raw))
    out["schema_version"] = BUNDLE_SCHEMA
    models = out.get("models")
    if isinstance(models, dict):
        for spec in models.values():
            if isinstance(spec, dict):
                spec.setdefault("target", "comp_accel")
                spec.setdefault("activation", "tanh")
    thresholds = out.get("thresholds")
    if isinstance(thresholds, dict):
        thresholds.setdefault("persistence_steps", 1)
    kalman = out.setdefault("kalman", {})
    if isinstance(kalman, dict):
        kalman.setdefault("jerk_psd", V1_DEFAULT_JERK_PSD)
    return _fill_noise_factors(out)


def _fill_noise_factors(raw: dict[str, Any]) -> dict[str, Any]:
    """A bundle written before ``kalman.radar_noise_factor`` existed was trained with the
    factors of the environment table of its release (they have not changed since): they are
    made explicit here, once at load, so that the runtime reads them from the bundle alone."""
    kalman = raw.get("kalman")
    if isinstance(kalman, dict) and "radar_noise_factor" not in kalman:
        kalman["radar_noise_factor"] = radar_noise_table()
    return raw


def parse_bundle_meta(raw: Any, where: Path | str = "bundle.json"
                      ) -> tuple[BundleMeta, str | None]:
    """Validate a ``bundle.json``'s content: ``(meta, the schema it was migrated from or
    None)``. Raises :class:`BundleError` (mentioning ``where``) naming each bad field."""
    if not isinstance(raw, dict):
        raise BundleError(f"{where}: bundle metadata must be a JSON object, got "
                          f"{type(raw).__name__}; {RETRAIN_HINT}")
    schema = raw.get("schema_version")
    if schema == BUNDLE_SCHEMA:
        kalman = raw.get("kalman")
        if isinstance(kalman, dict) and "radar_noise_factor" not in kalman:
            raw = _fill_noise_factors(copy.deepcopy(raw))
        data, migrated = raw, None
        header = f"{where}: invalid bundle metadata"
        advice = f"{RETRAIN_HINT} (bundles are never edited in place)"
    elif schema == BUNDLE_SCHEMA_V1:
        data, migrated = migrate_v1(raw), BUNDLE_SCHEMA_V1
        header = (f"{where}: this {BUNDLE_SCHEMA_V1} bundle cannot be migrated to "
                  f"{BUNDLE_SCHEMA}")
        advice = f"{RETRAIN_HINT}; the old bundle's files are left as they are"
    else:
        raise BundleError(f"{where}: bundle schema {schema!r}; this runtime reads "
                          f"{BUNDLE_SCHEMA!r} (and migrates {BUNDLE_SCHEMA_V1!r}): "
                          f"{RETRAIN_HINT}")
    try:
        return BundleMeta.model_validate(data), migrated
    except ValidationError as err:
        raise BundleError(f"{format_validation_error(err, header)}\n{advice}") from None


def _hidden(mlp: MLP) -> list[int]:
    return [int(w.shape[1]) for w in mlp.weights[:-1]]


@dataclass(frozen=True)
class ModelBundle:
    """A loaded bundle: the networks and the metadata."""

    path: Path
    meta: BundleMeta
    models: dict[str, MLP]
    #: the schema of the files when it was migrated in memory at load (else ``None``)
    migrated_from: str | None = None

    @property
    def version(self) -> str:
        return self.meta.model_version

    @property
    def default_predictor(self) -> str:
        return self.meta.default_predictor

    def thresholds(self, predictor: str) -> dict[str, float]:
        """Environment -> threshold (m/s^2) of ``predictor`` (a copy)."""
        for name, table in self.meta.thresholds.per_env.items():
            if name == predictor:
                return dict(table)
        raise KeyError(predictor)

    def comparator(self, predictor: str) -> Comparator:
        """``predictor``'s Comparator: its thresholds, persistence and adaptation."""
        return Comparator.from_thresholds(self.thresholds(predictor), self.persistence_steps,
                                          self.adaptive(predictor))

    def adaptive(self, predictor: str) -> Adaptive | None:
        """How ``predictor``'s thresholds adapt (None: they are fixed)."""
        for name, spec in (self.meta.thresholds.adaptive or {}).items():
            if name == predictor:
                return Adaptive(dict(spec.reference), spec.max_scale, spec.jerk_lag_s,
                                dict(spec.jerk_reference), spec.allowance_max_mps2,
                                spec.jerk_reference_pct)
        return None

    def target(self, model: str) -> str:
        """What ``model`` predicts: ``comp_accel`` (a_E^C directly) or ``v2v_accel``
        (the preceding vehicle's reported acceleration, mapped through COMP)."""
        for name, spec in self.meta.models.items():
            if name == model:
                return spec.target
        raise KeyError(model)

    @property
    def persistence_steps(self) -> int:
        return self.meta.thresholds.persistence_steps

    @property
    def world(self) -> WorldConfig:
        """The nominal world (vehicle, sensors, V2V, control step) the bundle was trained for:
        what the on-board runtime assumes about its own vehicle and sensors."""
        return self.meta.world

    @property
    def kalman_jerk_psd(self) -> float:
        """White-jerk PSD of the radar Kalman filter (m^2/s^5)."""
        return self.meta.kalman.jerk_psd

    @property
    def radar_noise_factor(self) -> dict[str, float]:
        """Per environment, the factor on the radar noise the filter assumes."""
        return dict(self.meta.kalman.radar_noise_factor)


# ------------------------------------------------------------------ writing and loading
def save_bundle(path: Path, meta: BundleMeta | Mapping[str, Any],
                models: Mapping[str, MLP]) -> Path:
    """Write a new bundle directory (refuses to overwrite an existing bundle).

    ``meta`` is validated (as :class:`BundleMeta`) before anything is written; each model's
    ``features``, ``activation`` and ``hidden`` are taken from the networks (a dict may leave
    them out), ``schema_version`` defaults to ``raccon.bundle/2``.
    """
    path = Path(path)
    if (path / "bundle.json").exists():
        raise BundleError(f"{path} already holds a bundle; bundles are never edited in place")
    if set(models) != set(MODEL_FEATURES):
        raise BundleError(f"{path}: a bundle holds exactly the networks "
                          f"{sorted(MODEL_FEATURES)}, got {sorted(models)}")
    data = meta.model_dump() if isinstance(meta, BundleMeta) else copy.deepcopy(dict(meta))
    data.setdefault("schema_version", BUNDLE_SCHEMA)
    specs = data.setdefault("models", {})
    if isinstance(specs, dict):
        for name, mlp in models.items():
            spec = specs.setdefault(name, {})
            if isinstance(spec, dict):
                spec.update(features=list(MODEL_FEATURES[name]), activation=mlp.activation,
                            hidden=_hidden(mlp))
    try:
        checked = BundleMeta.model_validate(data)
    except ValidationError as err:
        raise BundleError(format_validation_error(
            err, f"{path}: refusing to write invalid bundle metadata")) from None
    text = checked.to_json()
    arrays: dict[str, np.ndarray] = {}
    for name, mlp in models.items():
        arrays.update(mlp.to_arrays(name))
    path.mkdir(parents=True, exist_ok=True)
    tmp = path / "weights.npz.tmp"
    with tmp.open("wb") as f:
        np.savez(f, **arrays)  # type: ignore[arg-type]
    tmp.replace(path / "weights.npz")
    tmp = path / "bundle.json.tmp"
    tmp.write_text(text)
    tmp.replace(path / "bundle.json")  # last: its presence marks a complete bundle
    return path


def load_bundle(path: Path | str) -> ModelBundle:
    """Load and check a bundle (a ``raccon.bundle/1`` one is migrated in memory)."""
    path = Path(path)
    meta_path = path / "bundle.json"
    if not meta_path.is_file():
        raise BundleError(f"{path} is not a model bundle: no bundle.json")
    try:
        raw = json.loads(meta_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise BundleError(f"{meta_path} is corrupt: {err}") from None
    meta, migrated_from = parse_bundle_meta(raw, meta_path)
    try:
        with np.load(path / "weights.npz") as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as err:
        raise BundleError(f"{path}/weights.npz is missing or corrupt: {err}") from None
    models: dict[str, MLP] = {}
    for name, spec in meta.models.items():
        try:
            mlp = MLP.from_arrays(arrays, name, spec.activation)
        except (KeyError, ValueError, IndexError) as err:
            raise BundleError(f"{path}: model {name!r} is malformed: {err}") from None
        if mlp.n_features != len(spec.features):
            raise BundleError(f"{path}: model {name!r} takes {mlp.n_features} inputs, "
                              f"expected {len(spec.features)}")
        if any(a.shape[1] != b.shape[0] for a, b in zip(mlp.weights, mlp.weights[1:],
                                                        strict=False)):
            raise BundleError(f"{path}: model {name!r} is malformed: its weight matrices do "
                              f"not chain ({[w.shape for w in mlp.weights]})")
        if _hidden(mlp) != spec.hidden:
            raise BundleError(f"{path}: model {name!r} has hidden layers {_hidden(mlp)} in "
                              f"weights.npz, but bundle.json says models.{name}.hidden = "
                              f"{spec.hidden}")
        models[name] = mlp
    return ModelBundle(path, meta, models, migrated_from)
