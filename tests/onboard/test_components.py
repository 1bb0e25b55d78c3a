"""The components keep the scikit-learn contract: parameters in __init__ only, learned state
in ``_`` attributes after fit or loading, and tools that clone estimators take them."""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.base import clone

from raccon.onboard.comparator import Comparator
from raccon.onboard.message_checks import MessageChecker
from raccon.onboard.mitigator import Mitigator
from raccon.onboard.plausibility import PlausibilityChecker
from raccon.onboard.predictor import NotFittedError, Predictor, ResponseEstimator

COMPONENTS = [Predictor(features="paper", hidden=8, epochs=2, seed=3),
              ResponseEstimator(hidden=4), Comparator(persistence_steps=3, margin=1.2),
              PlausibilityChecker(horizon_s=0.4), Mitigator(hold_s=2.0, degrade=True),
              MessageChecker(tau_s=1.5, enabled=False)]


@pytest.mark.parametrize("component", COMPONENTS, ids=lambda c: type(c).__name__)
def test_parameters_round_trip_and_clone(component) -> None:
    params = component.get_params()
    twin = clone(component)
    assert type(twin) is type(component) and twin.get_params() == params
    assert not [k for k in vars(twin) if k.endswith("_")]  # nothing learned in __init__
    with pytest.raises(ValueError, match="has no parameter 'bogus'"):
        twin.set_params(bogus=1)
    key = next(iter(params))
    assert twin.set_params(**{key: params[key]}) is twin


def test_unfitted_components_say_so() -> None:
    with pytest.raises(NotFittedError, match="Predictor is not fitted"):
        Predictor().predict(np.zeros((1, 8)))
    with pytest.raises(NotFittedError, match="Comparator is not fitted"):
        Comparator().threshold_for(["highway-day-clear"])


def test_comparator_fit_learns_thresholds_with_its_floor() -> None:
    rng = np.random.default_rng(0)
    n = 4000
    seq = 1 + np.arange(n) // 10  # a message every 10 steps
    resid = {"a": np.abs(rng.normal(0, 0.1, n)), "b": np.abs(rng.normal(0, 0.2, n)),
             "c": np.abs(rng.normal(0, 0.01, n))}
    comp = Comparator(persistence_steps=1, target_fp_pct=1.0).fit(
        resid, dict.fromkeys(resid, seq))
    thr = comp.thresholds_
    assert thr["b"] > thr["a"] > 0
    # c's own value (about a tenth of a's) is floored at 0.75 x the median, which is a's
    assert thr["c"] == pytest.approx(0.75 * thr["a"])
    flagged = np.mean(resid["a"] > thr["a"])
    assert flagged <= 0.01 + 1e-9  # at most the target rate of benign steps above it
