"""The Predictor (paper section IV-B): the acceleration COMP should output, from trusted inputs.

A scikit-learn style estimator: ``__init__`` stores hyperparameters only; :meth:`fit`
trains off board (PyTorch, imported only there) and returns ``self``; learned state ends in
``_`` (``network_``, ``n_features_in_``). A vehicle never fits: it gets a fitted Predictor from
its bundle (:meth:`Predictor.from_network`).

``features`` names the input set (``"trusted"``: the radar Kalman history and the ego's own
motion; ``"paper"``: the previous step's COMP inputs; see :mod:`raccon.onboard.features`).
``target`` says what the network predicts: ``"comp_accel"``, the COMP output itself, or
``"v2v_accel"``, the acceleration P's messages should report, which the runtime then maps
through COMP (so COMP's switching and the raw radar noise cancel in the Comparator's residual).

Any object with ``features``, ``target`` and ``predict(X) -> (B,)`` can stand in for a
Predictor (an experiment's own model, for example); when it also has a single-hidden-layer
``network_`` the runtime runs it inside the compiled step.
"""

from __future__ import annotations

from typing import Literal, Protocol

import numpy as np

from raccon.onboard._params import Params
from raccon.onboard.features import N_PAPER, N_TRUSTED
from raccon.onboard.mlp import MLP

FeatureSet = Literal["paper", "trusted"]
Target = Literal["comp_accel", "v2v_accel"]
N_FEATURES = {"paper": N_PAPER, "trusted": N_TRUSTED}


class PredictorLike(Protocol):
    """What the runtime needs of a Predictor or a Response Estimator."""

    @property
    def features(self) -> str: ...  # "paper" or "trusted"

    @property
    def target(self) -> str: ...  # "comp_accel" or "v2v_accel"

    def predict(self, X: np.ndarray) -> np.ndarray: ...


class NotFittedError(RuntimeError):
    """A learned component was used before it was fitted (or loaded from a bundle)."""


class Predictor(Params):
    """A feed-forward network on one of the two feature sets (``features``)."""

    def __init__(self, features: FeatureSet = "trusted", target: Target = "comp_accel",
                 hidden: int = 32, epochs: int = 30, seed: int = 0) -> None:
        self.features = features
        self.target = target
        self.hidden = hidden
        self.epochs = epochs
        self.seed = seed

    @classmethod
    def from_network(cls, network: MLP, features: FeatureSet, target: Target = "comp_accel"
                     ) -> Predictor:
        """A fitted Predictor around an exported network (how a bundle is loaded)."""
        est = cls(features=features, target=target, hidden=int(network.weights[0].shape[1]))
        est._set_network(network)
        return est

    def _set_network(self, network: MLP) -> None:
        if network.n_features != N_FEATURES[self.features]:
            raise ValueError(f"a {self.features!r} Predictor takes {N_FEATURES[self.features]} "
                             f"inputs; the network takes {network.n_features}")
        self.network_ = network
        self.n_features_in_ = network.n_features

    def fit(self, X: np.ndarray, y: np.ndarray, X_val: np.ndarray, y_val: np.ndarray
            ) -> Predictor:
        """Train on rows ``X`` (n, n_features) with targets ``y`` (m/s^2), keeping the epoch
        with the best MAE on the validation rows; needs the ``train`` extra (PyTorch). It
        reads every column of its feature set (a bundle's trusted network reads P's track
        alone: :func:`raccon.training.train.train_bundle`'s ``trusted_inputs``)."""
        from raccon.training.train import MlpRegressor

        reg = MlpRegressor(hidden=self.hidden, epochs=self.epochs, seed=self.seed)
        self._set_network(reg.fit(X, y, X_val, y_val).mlp_)
        return self

    def check_is_fitted(self) -> None:
        if not hasattr(self, "network_"):
            raise NotFittedError(f"{type(self).__name__} is not fitted; call fit() or load a "
                                 "bundle")

    def predict(self, X: np.ndarray) -> np.ndarray:
        """The network's output for the rows of ``X`` (B, n_features) -> (B,) m/s^2."""
        self.check_is_fitted()
        return self.network_.predict(np.asarray(X, float))

    def __repr__(self) -> str:
        fitted = "fitted" if hasattr(self, "network_") else "not fitted"
        return (f"{type(self).__name__}(features={self.features!r}, target={self.target!r}, "
                f"hidden={self.hidden}) [{fitted}]")


class ResponseEstimator(Predictor):
    """The Mitigator's estimate of the ego's response ``a_E^est`` (Algorithm 2), from the
    trusted inputs only: in mitigation the V2V value is not believed."""

    def __init__(self, features: FeatureSet = "trusted", target: Target = "comp_accel",
                 hidden: int = 32, epochs: int = 30, seed: int = 0) -> None:
        super().__init__(features, target, hidden, epochs, seed)

    def _set_network(self, network: MLP) -> None:
        if self.features != "trusted":
            raise ValueError("the Response Estimator uses the trusted inputs only")
        super()._set_network(network)


def compiled_params(model: PredictorLike) -> np.ndarray | None:
    """The packed network of ``model`` when the compiled step can run it, else ``None``."""
    network = getattr(model, "network_", None)
    if isinstance(network, MLP) and network.compilable:
        return network.pack()
    return None
