"""Feed-forward network inference in plain numpy (the on-board runtime never imports torch)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

ACTIVATIONS = ("tanh", "relu")


@dataclass(frozen=True)
class MLP:
    """``y = W_n f(... f(W_1 ((x - x_mean) / x_std) + b_1) ...) + b_n``, then de-normalised.

    Weights are stored as (in, out) matrices, as exported from a trained model.
    """

    weights: tuple[np.ndarray, ...]
    biases: tuple[np.ndarray, ...]
    x_mean: np.ndarray
    x_std: np.ndarray
    y_mean: float
    y_std: float
    activation: str = "tanh"

    def __post_init__(self) -> None:
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"unknown activation {self.activation!r}")
        if len(self.weights) != len(self.biases) or not self.weights:
            raise ValueError("an MLP needs as many bias vectors as weight matrices")
        n_in = self.weights[0].shape[0]
        if self.x_mean.shape != (n_in,) or self.x_std.shape != (n_in,):
            raise ValueError("normalisation does not match the input width")
        for w, b in zip(self.weights, self.biases, strict=True):
            if b.shape != (w.shape[1],):
                raise ValueError("a bias does not match its weight matrix")
            if not (np.isfinite(w).all() and np.isfinite(b).all()):
                raise ValueError("non-finite weights")
        if self.weights[-1].shape[1] != 1:
            raise ValueError("the network must have one output")

    @property
    def n_features(self) -> int:
        return int(self.weights[0].shape[0])

    def predict(self, X: np.ndarray) -> np.ndarray:
        """Predictions for the rows of ``X`` (shape (B, n_features)) -> (B,)."""
        h = (X - self.x_mean) / self.x_std
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            h = h @ w + b
            if i < last:
                h = np.tanh(h) if self.activation == "tanh" else np.maximum(h, 0.0)
        return h[:, 0] * self.y_std + self.y_mean

    def to_arrays(self, prefix: str) -> dict[str, np.ndarray]:
        out = {f"{prefix}.x_mean": self.x_mean, f"{prefix}.x_std": self.x_std,
               f"{prefix}.y": np.array([self.y_mean, self.y_std])}
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            out[f"{prefix}.W{i}"] = w
            out[f"{prefix}.b{i}"] = b
        return out

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], prefix: str, activation: str) -> MLP:
        ws, bs = [], []
        i = 0
        while f"{prefix}.W{i}" in arrays:
            ws.append(np.asarray(arrays[f"{prefix}.W{i}"], float))
            bs.append(np.asarray(arrays[f"{prefix}.b{i}"], float))
            i += 1
        if not ws:
            raise ValueError(f"no weights for model {prefix!r}")
        y = np.asarray(arrays[f"{prefix}.y"], float)
        return cls(tuple(ws), tuple(bs), np.asarray(arrays[f"{prefix}.x_mean"], float),
                   np.asarray(arrays[f"{prefix}.x_std"], float), float(y[0]), float(y[1]),
                   activation)
