"""Model bundles: a versioned directory that a vehicle loads without torch.

Layout::

    MODEL_DIR/
      bundle.json   metadata (schema below)
      weights.npz   numpy arrays of every network (framework-neutral)

``bundle.json`` holds: ``schema_version``; ``model_version``; ``created_utc``; ``models``
(for ``paper``, ``trusted`` and ``response_estimator``: feature names, activation, hidden
sizes); ``default_predictor``; ``thresholds`` (``method``, ``persistence_steps``,
``target_fp_pct``, and per predictor a table environment -> threshold in m/s^2);
``metrics`` (MAE per environment on the test split, per model); ``data`` (the data set's
manifest hash and seed); ``world`` (the world parameters the data came from: lag, noise,
sampling rates); ``kalman`` (filter settings); ``versions`` (libraries that made it).

Loading checks the schema version, the feature schema against this runtime's, the presence
and shapes of the weights, and finiteness, and refuses a bundle that does not match with an
error that says what is wrong.
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from raccon.onboard.features import PAPER_FEATURES, TRUSTED_FEATURES
from raccon.onboard.mlp import MLP

BUNDLE_SCHEMA = "raccon.bundle/1"
MODEL_FEATURES = {
    "paper": PAPER_FEATURES,
    "trusted": TRUSTED_FEATURES,
    "response_estimator": TRUSTED_FEATURES,
}


class BundleError(ValueError):
    """A model bundle is missing, corrupt or does not match this runtime."""


@dataclass(frozen=True)
class ModelBundle:
    """A loaded bundle: the networks and the metadata."""

    path: Path
    meta: dict[str, Any]
    models: dict[str, MLP]

    @property
    def version(self) -> str:
        return str(self.meta["model_version"])

    def thresholds(self, predictor: str) -> dict[str, float]:
        return {k: float(v) for k, v in self.meta["thresholds"]["per_env"][predictor].items()}

    def target(self, model: str) -> str:
        """What ``model`` predicts: ``comp_accel`` (a_E^C directly) or ``v2v_accel``
        (the preceding vehicle's reported acceleration, mapped through COMP)."""
        return str(self.meta["models"][model].get("target", "comp_accel"))

    @property
    def persistence_steps(self) -> int:
        return int(self.meta["thresholds"].get("persistence_steps", 1))


def save_bundle(path: Path, meta: dict[str, Any], models: dict[str, MLP]) -> Path:
    """Write a new bundle directory (refuses to overwrite an existing bundle)."""
    path = Path(path)
    if (path / "bundle.json").exists():
        raise BundleError(f"{path} already holds a bundle; bundles are never edited in place")
    path.mkdir(parents=True, exist_ok=True)
    arrays: dict[str, np.ndarray] = {}
    meta = dict(meta)
    meta["schema_version"] = BUNDLE_SCHEMA
    meta.setdefault("models", {})
    for name, mlp in models.items():
        arrays.update(mlp.to_arrays(name))
        meta["models"].setdefault(name, {})
        meta["models"][name].update({
            "features": list(MODEL_FEATURES[name]),
            "activation": mlp.activation,
            "hidden": [int(w.shape[1]) for w in mlp.weights[:-1]],
        })
    tmp = path / "weights.npz.tmp"
    with tmp.open("wb") as f:
        np.savez(f, **arrays)  # type: ignore[arg-type]
    tmp.replace(path / "weights.npz")
    (path / "bundle.json").write_text(json.dumps(meta, indent=1, sort_keys=True))
    return path


def load_bundle(path: Path | str) -> ModelBundle:
    """Load and check a bundle."""
    path = Path(path)
    meta_path = path / "bundle.json"
    if not meta_path.is_file():
        raise BundleError(f"{path} is not a model bundle: no bundle.json")
    try:
        meta = json.loads(meta_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise BundleError(f"{meta_path} is corrupt: {err}") from None
    if not isinstance(meta, dict) or meta.get("schema_version") != BUNDLE_SCHEMA:
        got = meta.get("schema_version") if isinstance(meta, dict) else None
        raise BundleError(f"{path}: bundle schema {got!r}, this runtime reads {BUNDLE_SCHEMA!r}")
    for key in ("model_version", "models", "thresholds", "default_predictor"):
        if key not in meta:
            raise BundleError(f"{meta_path} lacks {key!r}")
    try:
        with np.load(path / "weights.npz") as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as err:
        raise BundleError(f"{path}/weights.npz is missing or corrupt: {err}") from None
    models: dict[str, MLP] = {}
    for name, spec in meta["models"].items():
        expected = list(MODEL_FEATURES.get(name, ()))
        if spec.get("features") != expected:
            raise BundleError(
                f"{path}: model {name!r} was trained on features {spec.get('features')}, this "
                f"runtime computes {expected}")
        try:
            mlp = MLP.from_arrays(arrays, name, spec.get("activation", "tanh"))
        except (KeyError, ValueError) as err:
            raise BundleError(f"{path}: model {name!r} is malformed: {err}") from None
        if spec.get("target", "comp_accel") not in ("comp_accel", "v2v_accel"):
            raise BundleError(f"{path}: model {name!r} has unknown target {spec.get('target')!r}")
        if mlp.n_features != len(expected):
            raise BundleError(f"{path}: model {name!r} takes {mlp.n_features} inputs, "
                              f"expected {len(expected)}")
        models[name] = mlp
    for needed in ("paper", "trusted", "response_estimator"):
        if needed not in models:
            raise BundleError(f"{path}: the bundle has no {needed!r} model")
    for pred in ("paper", "trusted"):
        table = meta["thresholds"].get("per_env", {}).get(pred)
        if not isinstance(table, dict) or not table:
            raise BundleError(f"{path}: no threshold table for predictor {pred!r}")
        bad = [k for k, v in table.items() if not (isinstance(v, int | float)
                                                   and np.isfinite(v) and v > 0)]
        if bad:
            raise BundleError(f"{path}: invalid thresholds for {bad}")
    if meta["default_predictor"] not in ("paper", "trusted"):
        raise BundleError(f"{path}: unknown default predictor {meta['default_predictor']!r}")
    return ModelBundle(path, meta, models)
