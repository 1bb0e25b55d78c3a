"""The compiled network (mlp_forward, tanh_units) against numpy's."""

from __future__ import annotations

import numba as nb
import numpy as np
import pytest

from raccon.onboard.mlp import MLP, hidden_width, mlp_forward, tanh_units
from tests.onboard.conftest import random_mlp


@nb.njit(cache=True, error_model="numpy")
def _forward_rows(p: np.ndarray, X: np.ndarray, h: np.ndarray) -> np.ndarray:
    out = np.empty(X.shape[0])
    for b in range(X.shape[0]):
        out[b] = mlp_forward(p, X[b], h)
    return out


@nb.njit(cache=True, error_model="numpy")
def _tanh(x: np.ndarray) -> np.ndarray:
    h = x.copy()
    tanh_units(h, h.shape[0])
    return h


def _part_reader(seed: int, read: list[int], activation: str = "tanh") -> MLP:
    net = random_mlp(8, seed, hidden=32)
    w0 = net.weights[0].copy()
    w0[[i for i in range(8) if i not in read]] = 0.0
    return MLP((w0, net.weights[1]), net.biases, net.x_mean, net.x_std, net.y_mean,
               net.y_std, activation)


@pytest.mark.parametrize("activation", ["tanh", "relu"])
def test_compiled_forward_is_numpy_predict(activation: str) -> None:
    """Every row, every activation, inputs spanning the saturated units: within 1e-12."""
    X = np.random.default_rng(4).normal(0.0, 40.0, (2000, 8))
    for net in (_part_reader(5, list(range(8)), activation),
                _part_reader(6, [1, 2, 3, 4], activation)):
        p = net.pack()
        got = _forward_rows(p, X, np.zeros(hidden_width(p)))
        np.testing.assert_allclose(got, net.predict(X), rtol=1e-12, atol=1e-12)


def test_a_column_not_read_is_not_looked_at_even_a_nan() -> None:
    """A network reading columns 1-4 gives the same number whatever columns 0 and 5-7 hold,
    a NaN or an infinity included, compiled and in numpy; a NaN it reads gives a NaN (no
    number: the runtime's alarm)."""
    net = _part_reader(7, [1, 2, 3, 4])
    assert net.inputs_read == (1, 2, 3, 4)
    p = net.pack()
    h = np.zeros(hidden_width(p))
    X = np.random.default_rng(8).normal(0.0, 5.0, (50, 8))
    want = net.predict(X)
    hostile = X.copy()
    hostile[:, 0] = np.nan
    hostile[:, 5] = np.inf
    hostile[:, 7] = -1e308
    np.testing.assert_array_equal(net.predict(hostile), want)
    np.testing.assert_array_equal(_forward_rows(p, hostile, h), _forward_rows(p, X, h))
    X[:, 3] = np.nan
    assert np.isnan(net.predict(X)).all() and np.isnan(_forward_rows(p, X, h)).all()


def test_tanh_units_is_libm_tanh_to_a_few_units_of_1e_16() -> None:
    rng = np.random.default_rng(9)
    x = np.concatenate([rng.normal(0.0, 3.0, 200_000), rng.uniform(-30.0, 30.0, 100_000),
                        np.linspace(-1e-3, 1e-3, 2001), [0.0, 19.99, 20.0, 20.01, 1e300]])
    x = np.concatenate([x, -x])
    err = np.abs(_tanh(x) - np.tanh(x))
    assert err.max() <= 4.5e-16
    assert (np.abs(_tanh(x)) <= 1.0).all()
    special = _tanh(np.array([np.inf, -np.inf, np.nan, 40.0, -700.0]))
    np.testing.assert_array_equal(special[[0, 1, 3, 4]], [1.0, -1.0, 1.0, -1.0])
    assert np.isnan(special[2])
