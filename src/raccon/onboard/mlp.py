"""Feed-forward network inference in numpy and numba (the on-board runtime never imports torch).

:class:`MLP` holds exported weights; :meth:`MLP.predict` evaluates a batch in numpy, and
:func:`mlp_forward` one input vector inside a compiled kernel, from the flat parameter
vector of :meth:`MLP.pack` (single-hidden-layer networks, the on-board budget's size).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba as nb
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
        if not (np.isfinite(self.x_mean).all() and np.isfinite(self.x_std).all()
                and (self.x_std > 0).all() and np.isfinite(self.y_mean)
                and np.isfinite(self.y_std) and self.y_std > 0):
            raise ValueError("normalisation must be finite, with positive standard deviations")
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

    @property
    def inputs_read(self) -> tuple[int, ...]:
        """The input columns the network reads (a column whose first-layer weights are all
        zero changes nothing it computes)."""
        return tuple(int(i) for i in np.flatnonzero(np.any(self.weights[0] != 0.0, axis=1)))

    def predict(self, X: np.ndarray) -> np.ndarray:
        """Predictions for the rows of ``X`` (shape (B, n_features)) -> (B,). A column the
        network does not read (:attr:`inputs_read`) is not looked at: not even a NaN there
        changes a prediction."""
        if np.shape(X)[-1:] != (self.n_features,):
            raise ValueError(f"X: got shape {np.shape(X)}; this network takes "
                             f"{self.n_features} inputs per row")
        read = list(self.inputs_read)
        h = (X[:, read] - self.x_mean[read]) / self.x_std[read]
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            h = h @ (w[read] if i == 0 else w) + b
            if i < last:
                h = np.tanh(h) if self.activation == "tanh" else np.maximum(h, 0.0)
        return h[:, 0] * self.y_std + self.y_mean

    @property
    def compilable(self) -> bool:
        """Whether :func:`mlp_forward` can run it (one hidden layer)."""
        return len(self.weights) == 2

    def pack(self) -> np.ndarray:
        """[n_in, n_hidden, act, x_mean, x_std, W1 (in x h), b1, W2 (h), b2, y_mean, y_std,
        n_read, the columns read (:attr:`inputs_read`, in order)]."""
        if not self.compilable:
            raise ValueError("the compiled runtime takes single-hidden-layer networks")
        w1, w2 = self.weights
        n_in, n_h = w1.shape
        act = 0.0 if self.activation == "tanh" else 1.0
        read = self.inputs_read
        return np.concatenate([[n_in, n_h, act], self.x_mean, self.x_std, w1.ravel(),
                               self.biases[0], w2[:, 0], self.biases[1],
                               [self.y_mean, self.y_std, len(read)], read]).astype(np.float64)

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


#: ``2^k`` for ``k`` = 0 to 63, exact: the scale of :func:`tanh_units`' exponential
_POW2 = np.ldexp(1.0, np.arange(64))
#: ``ln 2`` split in two (fdlibm's): ``k ln 2`` is exact in its first part for ``k`` < 2^11
_LN2_HI = 6.93147180369123816490e-01
_LN2_LO = 1.90821492927058770002e-10
_INV_LN2 = 1.44269504088896338700e+00
#: ``1 / n!`` for ``n`` = 13 down to 2: Taylor's series of ``e^r`` on ``|r| <= ln 2 / 2``,
#: whose remainder is below 2e-18 there
_EXP_TAYLOR = tuple(1.0 / math.factorial(n) for n in range(13, 1, -1))
#: ``tanh`` of anything beyond half this is 1 to the last bit of a double
_TANH_ARG_MAX = 40.0


@nb.njit(cache=True, error_model="numpy", inline="always")
def tanh_units(h: np.ndarray, n: int) -> None:
    """``h[:n] = tanh(h[:n])`` as ``1 - 2 / (e^{2|x|} + 1)`` with the sign of ``x``, within a
    few units of 1e-16 of libm's ``tanh`` (an absolute error: the relative one grows near 0,
    where the unit's contribution is that small); a NaN stays a NaN.

    ``e^a`` is ``2^k e^r`` with ``k`` the nearest integer to ``a / ln 2`` (a table gives
    ``2^k``) and ``e^r`` Taylor's polynomial: arithmetic alone, with no branch and no call,
    so the compiler runs it on several units at once. It was a call of libm's ``exp`` per
    unit, a fifth of the on-board step."""
    c = _EXP_TAYLOR
    for j in range(n):
        x = h[j]
        a = 2.0 * abs(x)
        a = _TANH_ARG_MAX if a > _TANH_ARG_MAX else a  # a NaN stays one
        k = np.floor(a * _INV_LN2 + 0.5)
        ki = int(k) if a <= _TANH_ARG_MAX else 0  # a NaN gives k = 0, and a NaN below
        r = (a - k * _LN2_HI) - k * _LN2_LO
        q = c[0]
        for m in range(1, len(c)):
            q = q * r + c[m]
        e = ((q * r + 1.0) * r + 1.0) * _POW2[ki]
        t = 1.0 - 2.0 / (e + 1.0)
        h[j] = t if x >= 0.0 else -t


def hidden_width(*packed: np.ndarray | None) -> int:
    """The scratch :func:`mlp_forward` needs for the packed networks given (at least 1)."""
    return max([1, *(int(p[1]) for p in packed if p is not None)])


@nb.njit(cache=True, error_model="numpy")
def mlp_forward(p: np.ndarray, x: np.ndarray, h: np.ndarray) -> float:
    """The network packed in ``p`` (:meth:`MLP.pack`) on one input vector ``x``; ``h`` is
    scratch for the hidden layer (at least :func:`hidden_width` long: a kernel calls this
    for every row, and an allocation per call would cost more than the sums)."""
    n_in = int(p[0])
    n_h = int(p[1])
    relu = p[2] != 0.0
    o_xm = 3
    o_xs = o_xm + n_in
    o_w1 = o_xs + n_in
    o_b1 = o_w1 + n_in * n_h
    o_w2 = o_b1 + n_h
    o_b2 = o_w2 + n_h
    if h.shape[0] < n_h:  # no bounds checks in compiled code: a short scratch is no number
        return np.nan
    o_rd = o_b2 + 3
    # each input read normalised once; every hidden unit still sums its terms in input
    # order, so the result is the same, bit for bit, as normalising inside the sum; a column
    # whose weights are all zero adds nothing and is skipped (the trusted Predictor reads 4
    # of its 8)
    for j in range(n_h):
        h[j] = p[o_b1 + j]
    for r in range(int(p[o_rd])):
        i = int(p[o_rd + 1 + r])
        z = (x[i] - p[o_xm + i]) / p[o_xs + i]
        row = o_w1 + i * n_h
        for j in range(n_h):
            h[j] += z * p[row + j]
    if relu:
        for j in range(n_h):
            h[j] = max(h[j], 0.0)
    else:
        tanh_units(h, n_h)
    y = p[o_b2]
    for j in range(n_h):
        y += h[j] * p[o_w2 + j]
    return y * p[o_b2 + 2] + p[o_b2 + 1]
