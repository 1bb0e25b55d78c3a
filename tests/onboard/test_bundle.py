"""Typed bundle metadata: round trip, migration of raccon.bundle/1, refusals that name the field."""

from __future__ import annotations

import copy
import json
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pydantic import ValidationError

from raccon.onboard.bundle import (
    BUNDLE_SCHEMA,
    BUNDLE_SCHEMA_V1,
    BundleError,
    BundleMeta,
    ModelSpec,
    ThresholdSpec,
    load_bundle,
    migrate_v1,
    save_bundle,
)
from raccon.onboard.features import PAPER_FEATURES, TRUSTED_FEATURES
from raccon.world.config import WorldConfig
from raccon.world.environments import ENVIRONMENTS

from .conftest import bundle_meta, bundle_models

ENVS = ("highway-day-clear", "city-day-rainy")
HASH = "ab" * 32


def v1_meta(**changes: Any) -> dict[str, Any]:
    """bundle.json as training wrote it before the typed format (schema raccon.bundle/1)."""
    world = WorldConfig().with_lag(0.25).model_dump()
    meta: dict[str, Any] = {
        "schema_version": BUNDLE_SCHEMA_V1,
        "model_version": "1-0123456789ab",
        "created_utc": "2025-03-04T05:06:07Z",
        "default_predictor": "trusted",
        "models": {
            "paper": {"target": "comp_accel", "target_column": "comp_accel_mps2",
                      "best_epoch": 7, "features": list(PAPER_FEATURES),
                      "activation": "tanh", "hidden": [16]},
            "trusted": {"target": "v2v_accel", "target_column": "v2v_accel_mps2",
                        "best_epoch": 9, "features": list(TRUSTED_FEATURES),
                        "activation": "tanh", "hidden": [16]},
            "response_estimator": {"target": "v2v_accel", "target_column": "v2v_accel_mps2",
                                   "same_as": "trusted", "features": list(TRUSTED_FEATURES),
                                   "activation": "tanh", "hidden": [16]},
        },
        "thresholds": {
            "method": "raccon-val-message-fp", "split": "val", "target_fp_pct": 0.5,
            "persistence_steps": 5, "safety_margin": 1.1, "floor_fraction_of_median": 0.75,
            "per_env": {"paper": {ENVS[0]: 0.21, ENVS[1]: 0.42},
                        "trusted": {ENVS[0]: 0.11, ENVS[1]: 0.33}},
            "val_message_fp_pct": {"paper": {ENVS[0]: 0.2, ENVS[1]: float("nan")},
                                   "trusted": {ENVS[0]: 0.0, ENVS[1]: 0.4}},
        },
        "metrics": {"mae_test": {m: {ENVS[0]: 0.05, ENVS[1]: None}
                                 for m in ("paper", "trusted", "response_estimator")},
                    "mae_val": {m: {ENVS[0]: 0.04, ENVS[1]: 0.07}
                                for m in ("paper", "trusted", "response_estimator")}},
        "data": {"manifest_sha256": HASH, "seed": 0, "minutes": 2.0, "path": "/data/ds",
                 "environments": list(ENVS), "warmup_s": 1.0,
                 "fleet": {"batches_used": ["b1"], "rows": {"kept": 10, "guard": 2},
                           "rows_per_vehicle": {"car-1": 10}, "guard_s": 5.0,
                           "vehicle_cap": 0.25, "screen": True, "quarantine_pct": 2.0,
                           "sustained_thresholds": {ENVS[0]: 0.03},
                           "sustained_window_s": 5.0,
                           "residual": "server-side, current version"}},
        "world": world,
        "kalman": {"jerk_psd": 0.7, "radar_noise": "sensors noise x radar_noise_factor"},
        "versions": {"raccon": "0.1.0", "numpy": "2.0", "torch": "2.13.0", "python": "3.11"},
        "training": {"epochs": 30, "hidden": 16, "seed": 0, "lr": 0.003, "batch_size": 512,
                     "best_epoch": {"paper": 7, "trusted": 9}, "loss": "mse",
                     "optimizer": "adam", "selection": "best val MAE"},
    }
    meta.update(changes)
    return meta


def write_raw(path: Path, meta: dict[str, Any]) -> Path:
    """A bundle directory with ``meta`` written verbatim and matching weights."""
    path.mkdir(parents=True)
    arrays: dict[str, np.ndarray] = {}
    for name, mlp in bundle_models().items():
        arrays.update(mlp.to_arrays(name))
    np.savez(path / "weights.npz", **arrays)  # type: ignore[arg-type]
    (path / "bundle.json").write_text(json.dumps(meta))
    return path


def v2_raw(tmp_path: Path) -> dict[str, Any]:
    """A valid raccon.bundle/2 bundle.json content (written by save_bundle)."""
    src = save_bundle(tmp_path / "src", bundle_meta(), bundle_models())
    return json.loads((src / "bundle.json").read_text())


# ------------------------------------------------------------------ round trip
def test_round_trip_of_a_typed_meta(tmp_path: Path) -> None:
    models = bundle_models()
    meta = BundleMeta.model_validate(migrate_v1(v1_meta()))
    path = save_bundle(tmp_path / "m", meta, models)
    b = load_bundle(path)
    assert b.meta == meta and b.migrated_from is None
    assert b.meta.schema_version == BUNDLE_SCHEMA
    raw = json.loads((path / "bundle.json").read_text())
    assert raw["schema_version"] == "raccon.bundle/2"
    assert raw["created_utc"] == "2025-03-04T05:06:07Z"
    assert raw["thresholds"]["val_message_fp_pct"]["paper"][ENVS[1]] is None  # not NaN
    # the convenience API
    assert b.version == "1-0123456789ab" and b.default_predictor == "trusted"
    assert b.thresholds("trusted") == {ENVS[0]: 0.11, ENVS[1]: 0.33}
    assert b.target("paper") == "comp_accel" and b.target("response_estimator") == "v2v_accel"
    assert b.persistence_steps == 5 and b.kalman_jerk_psd == 0.7
    assert isinstance(b.world, WorldConfig) and b.world.vehicle.lag_s == 0.25
    assert b.meta.data is not None and b.meta.data.fleet is not None
    assert b.meta.data.fleet.batches_used == ["b1"]
    for name, mlp in models.items():
        np.testing.assert_array_equal(b.models[name].weights[0], mlp.weights[0])
    # saving the loaded meta again gives the same file
    again = save_bundle(tmp_path / "again", b.meta, b.models)
    assert (again / "bundle.json").read_text() == (path / "bundle.json").read_text()
    with pytest.raises(KeyError):
        b.thresholds("fancy")


def test_round_trip_of_a_dict_fills_in_the_networks(tmp_path: Path) -> None:
    path = save_bundle(tmp_path / "m", bundle_meta(), bundle_models())
    b = load_bundle(path)
    assert b.meta.models["trusted"].features == list(TRUSTED_FEATURES)
    assert b.meta.models["paper"].hidden == [16] and b.meta.models["paper"].activation == "tanh"
    assert b.meta.created_utc == datetime(2024, 5, 1, 12, tzinfo=UTC)
    assert set(b.thresholds("paper")) == set(ENVIRONMENTS)
    assert b.meta.data is None and b.meta.metrics == {} and b.meta.versions == {}


def test_meta_is_frozen_and_strict() -> None:
    meta = BundleMeta.model_validate(migrate_v1(v1_meta()))
    with pytest.raises(ValidationError):
        meta.model_version = "other"  # type: ignore[misc]
    with pytest.raises(ValueError, match="extra_key: got 1; unknown field 'extra_key'"):
        BundleMeta(**{**meta.model_dump(), "extra_key": 1})
    spec = ModelSpec.for_network("paper", bundle_models()["paper"], target="comp_accel")
    assert spec.features == list(PAPER_FEATURES) and spec.hidden == [16]


# ------------------------------------------------------------------ migration
def test_v1_bundle_is_migrated_in_memory(tmp_path: Path) -> None:
    raw = v1_meta()
    path = write_raw(tmp_path / "old", raw)
    before = (path / "bundle.json").read_bytes()
    b = load_bundle(path)
    assert b.migrated_from == BUNDLE_SCHEMA_V1 and b.meta.schema_version == BUNDLE_SCHEMA
    for pred in ("paper", "trusted"):
        assert b.thresholds(pred) == raw["thresholds"]["per_env"][pred]
    for name, spec in raw["models"].items():
        assert b.target(name) == spec["target"]
        assert b.meta.models[name].hidden == spec["hidden"]
    assert b.version == raw["model_version"] and b.default_predictor == "trusted"
    assert b.persistence_steps == 5 and b.kalman_jerk_psd == 0.7
    assert b.world.model_dump() == raw["world"]
    assert b.meta.thresholds.val_message_fp_pct is not None
    assert b.meta.thresholds.val_message_fp_pct["paper"][ENVS[1]] is None  # was NaN
    assert b.meta.metrics == raw["metrics"] and b.meta.versions == raw["versions"]
    assert b.meta.data is not None and b.meta.data.model_dump(exclude={"fleet"}) == {
        k: v for k, v in raw["data"].items() if k != "fleet"}
    assert (path / "bundle.json").read_bytes() == before  # never rewritten
    assert sorted(p.name for p in path.iterdir()) == ["bundle.json", "weights.npz"]


def test_v1_defaults_of_the_old_reader_are_made_explicit(tmp_path: Path) -> None:
    raw = v1_meta()
    for spec in raw["models"].values():
        del spec["target"], spec["target_column"], spec["activation"]
    del raw["thresholds"]["persistence_steps"], raw["kalman"]
    original = json.dumps(raw)
    assert migrate_v1(raw)["kalman"] == {"jerk_psd": 0.5, "radar_noise_factor": {
        name: e.radar_noise_factor for name, e in ENVIRONMENTS.items()}}
    assert json.dumps(raw) == original  # the input is left alone
    b = load_bundle(write_raw(tmp_path / "old", raw))
    assert all(b.target(m) == "comp_accel" for m in raw["models"])  # v1's default
    assert all(s.activation == "tanh" for s in b.meta.models.values())
    assert b.persistence_steps == 1 and b.kalman_jerk_psd == 0.5


@pytest.mark.parametrize(("drop", "field"), [
    ("thresholds", "thresholds: not given; a required field"),
    ("world", "world: not given; a required field"),
    ("default_predictor", "default_predictor: not given"),
    ("models", "models: not given"),
])
def test_unmigratable_v1_bundle_is_refused(tmp_path: Path, drop: str, field: str) -> None:
    raw = v1_meta()
    del raw[drop]
    path = write_raw(tmp_path / "old", raw)
    with pytest.raises(BundleError) as info:
        load_bundle(path)
    msg = str(info.value)
    assert str(path / "bundle.json") in msg
    assert f"this {BUNDLE_SCHEMA_V1} bundle cannot be migrated to {BUNDLE_SCHEMA}" in msg
    assert field in msg
    assert "retrain with `raccon train --data DATASET --out NEW_DIR`" in msg


def test_v1_without_a_per_env_table_is_refused(tmp_path: Path) -> None:
    raw = v1_meta()
    del raw["thresholds"]["per_env"]["paper"]
    with pytest.raises(BundleError, match=r"thresholds\.per_env\.paper: not given; every "
                                          r"predictor needs a threshold table"):
        load_bundle(write_raw(tmp_path / "old", raw))


@pytest.mark.parametrize("schema", ["raccon.bundle/0", "raccon.bundle/3", None])
def test_unknown_schema_is_refused(tmp_path: Path, schema: str | None) -> None:
    raw = v1_meta(schema_version=schema)
    with pytest.raises(BundleError, match=rf"bundle schema {schema!r}; this runtime reads "
                                          r"'raccon.bundle/2' .*raccon train"):
        load_bundle(write_raw(tmp_path / "old", raw))


# ------------------------------------------------------------------ malformed values
def _set(path: tuple[str, ...], value: Any) -> Any:
    def change(meta: dict[str, Any]) -> None:
        d = meta
        for k in path[:-1]:
            d = d[k]
        d[path[-1]] = value
    return change


@pytest.mark.parametrize(("change", "expected"), [
    (_set(("thresholds", "per_env", "trusted", "highway-day-clear"), -0.5),
     "thresholds.per_env.trusted.highway-day-clear: got -0.5; expected greater than 0"),
    (_set(("thresholds", "per_env", "trusted", "highway-day-clear"), 0),
     "thresholds.per_env.trusted.highway-day-clear: got 0; expected greater than 0"),
    (_set(("thresholds", "per_env", "paper", "city-day-rainy"), float("nan")),
     "thresholds.per_env.paper.city-day-rainy: got nan; expected a finite number"),
    (_set(("thresholds", "per_env", "paper", "city-day-rainy"), float("inf")),
     "thresholds.per_env.paper.city-day-rainy: got inf; expected a finite number"),
    (_set(("thresholds", "per_env", "paper", "city-day-rainy"), True),
     "thresholds.per_env.paper.city-day-rainy: got True; expected a number, not a boolean"),
    (_set(("thresholds", "per_env", "paper", "city-day-rainy"), "0.2"),
     "thresholds.per_env.paper.city-day-rainy: got '0.2'; expected a valid number"),
    (_set(("thresholds", "per_env", "fancy"), {"highway-day-clear": 0.2}),
     "thresholds.per_env.fancy.[key]: got 'fancy'; expected one of 'paper', 'trusted'"),
    (_set(("thresholds", "per_env", "paper", "highway-day-clearr"), 0.2),
     "thresholds.per_env.paper.highway-day-clearr.[key]: got 'highway-day-clearr'; unknown "
     "environment (did you mean 'highway-day-clear'?)"),
    (_set(("thresholds", "persistence_steps"), 0),
     "thresholds.persistence_steps: got 0; expected greater than or equal to 1"),
    (_set(("thresholds", "persistence_steps"), 2.5),
     "thresholds.persistence_steps: got 2.5; expected a valid integer"),
    (_set(("default_predictor",), "fancy"),
     "default_predictor: got 'fancy'; expected one of 'paper', 'trusted'"),
    (_set(("models", "trusted", "features"), ["gap_m", "speed"]),
     "models.trusted.features: got ['gap_m', 'speed']; the model was trained on features "
     "other than the ones this runtime computes: expected ["),
    (_set(("models", "paper", "target"), "speed"),
     "models.paper.target: got 'speed'; expected one of 'comp_accel', 'v2v_accel'"),
    (_set(("models", "paper", "activation"), "sigmoid"),
     "models.paper.activation: got 'sigmoid'; expected one of 'tanh', 'relu'"),
    (_set(("models", "extra_net"), {"features": [], "activation": "tanh", "hidden": [],
                                    "target": "comp_accel"}),
     "models.extra_net.[key]: got 'extra_net'"),
    (_set(("world", "vehicle", "lag_s"), 0.9),
     "world.vehicle.lag_s: got 0.9; out of range: must be within (0, 0.75] s"),
    (_set(("world", "sensors", "radar_hz"), float("nan")),
     "world.sensors.radar_hz: got nan"),
    (_set(("kalman", "jerk_psd"), -1.0), "kalman.jerk_psd: got -1.0; expected greater than 0"),
    (_set(("created_utc",), "yesterday"), "created_utc: got 'yesterday'"),
    (_set(("model_version",), ""), "model_version: got ''"),
    (_set(("surprise",), 1), "surprise: got 1; unknown field 'surprise'"),
    (_set(("thresholds", "surprise"), 1), "thresholds.surprise: got 1; unknown field"),
])
def test_malformed_values_are_refused_naming_field_and_value(tmp_path: Path, change: Any,
                                                             expected: str) -> None:
    raw = v2_raw(tmp_path)
    change(raw)
    path = write_raw(tmp_path / "bad", raw)
    with pytest.raises(BundleError) as info:
        load_bundle(path)
    msg = str(info.value)
    assert expected in msg
    assert f"{path / 'bundle.json'}: invalid bundle metadata" in msg
    assert "raccon train" in msg
    # the same content is refused before writing (save_bundle takes a model's features and
    # activation from its network, so those two cannot go wrong there)
    if "features" in expected or "activation" in expected:
        return
    with pytest.raises(BundleError, match="refusing to write invalid bundle metadata"):
        save_bundle(tmp_path / "never", raw, bundle_models())
    assert not (tmp_path / "never").exists()


def test_several_faults_are_all_reported(tmp_path: Path) -> None:
    raw = v2_raw(tmp_path)
    raw["thresholds"]["per_env"]["trusted"]["highway-day-clear"] = -1.0
    raw["default_predictor"] = "fancy"
    with pytest.raises(BundleError) as info:
        load_bundle(write_raw(tmp_path / "bad", raw))
    assert "default_predictor: got 'fancy'" in str(info.value)
    assert "thresholds.per_env.trusted.highway-day-clear: got -1.0" in str(info.value)


def test_save_refuses_before_writing_anything(tmp_path: Path) -> None:
    meta = bundle_meta()
    meta["thresholds"]["persistence_steps"] = 0
    out = tmp_path / "m"
    with pytest.raises(BundleError, match=r"thresholds\.persistence_steps: got 0"):
        save_bundle(out, meta, bundle_models())
    assert not out.exists()
    models = bundle_models()
    del models["response_estimator"]
    with pytest.raises(BundleError, match="exactly the networks"):
        save_bundle(out, bundle_meta(), models)
    assert not out.exists()
    missing = bundle_meta()
    del missing["world"]
    with pytest.raises(BundleError, match="world: not given"):
        save_bundle(out, missing, bundle_models())
    assert not out.exists()


def test_weights_must_match_the_metadata(tmp_path: Path) -> None:
    raw = v2_raw(tmp_path)
    raw["models"]["trusted"]["hidden"] = [32]
    with pytest.raises(BundleError, match=r"model 'trusted' has hidden layers \[16\] in "
                                          r"weights.npz, but bundle.json says"):
        load_bundle(write_raw(tmp_path / "bad", raw))


def test_threshold_spec_typed_construction() -> None:
    spec = ThresholdSpec(method="m", persistence_steps=2,
                         per_env={"paper": {"highway-day-clear": 0.1},
                                  "trusted": {"highway-day-clear": 0.2}},
                         val_message_fp_pct={"paper": {"highway-day-clear": float("nan")}})
    assert spec.val_message_fp_pct == {"paper": {"highway-day-clear": None}}
    with pytest.raises(ValidationError, match="persistence_steps"):
        ThresholdSpec(method="m", persistence_steps=0, per_env=spec.per_env)


def test_radar_noise_factors_come_from_the_bundle(tmp_path: Path) -> None:
    """The runtime's filter assumes the bundle's radar noise factors, not the live
    environment table; a bundle/2 written before the field existed gets the release's at load
    (its file untouched); an environment the table lacks is refused by name."""
    from raccon.onboard.runtime import OnboardRuntime

    raw = v2_raw(tmp_path)
    assert raw["kalman"]["radar_noise_factor"][ENVS[0]] == ENVIRONMENTS[ENVS[0]].radar_noise_factor
    older = copy.deepcopy(raw)
    del older["kalman"]["radar_noise_factor"]
    path = write_raw(tmp_path / "older", older)
    before = (path / "bundle.json").read_bytes()
    b = load_bundle(path)
    assert b.radar_noise_factor == {n: e.radar_noise_factor for n, e in ENVIRONMENTS.items()}
    assert (path / "bundle.json").read_bytes() == before
    gains = OnboardRuntime.from_bundle(b).reset([ENVS[0]]).gains_
    noisier = copy.deepcopy(raw)
    noisier["kalman"]["radar_noise_factor"] = {ENVS[0]: 4.0}
    b4 = load_bundle(write_raw(tmp_path / "noisier", noisier))
    gains4 = OnboardRuntime.from_bundle(b4).reset([ENVS[0]]).gains_
    assert gains4[0, 0] < gains[0, 0]  # noisier radar: the filter trusts each sample less
    with pytest.raises(ValueError,
                       match=rf"no radar noise factor for environment\(s\) \['{ENVS[1]}'\]"):
        OnboardRuntime.from_bundle(b4).reset([ENVS[1]])
    empty = copy.deepcopy(raw)
    empty["kalman"]["radar_noise_factor"] = {}
    with pytest.raises(BundleError, match="kalman.radar_noise_factor"):
        load_bundle(write_raw(tmp_path / "empty", empty))
