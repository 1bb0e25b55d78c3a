"""The radar Kalman filter's steady-state gain: the Riccati solution, checked two ways."""

from __future__ import annotations

import numpy as np
import pytest

from raccon.onboard.filters import _process_noise, _transition, steady_state_gain

H = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


def _period(dt: float, steps: int, jerk_psd: float) -> tuple[np.ndarray, np.ndarray]:
    F1, Q1 = _transition(dt), _process_noise(dt, jerk_psd)
    F, Q = np.eye(3), np.zeros((3, 3))
    for _ in range(steps):
        F, Q = F1 @ F, F1 @ Q @ F1.T + Q1
    return F, Q


def _iterated_gain(dt: float, steps: int, g: float, v: float, jerk_psd: float) -> np.ndarray:
    """The filter recursion run until its gain stops changing (the slow, obvious way)."""
    F, Q = _period(dt, steps, jerk_psd)
    R = np.diag([g * g, v * v])
    P = np.diag([1.0, 1.0, 4.0])
    K = np.zeros((3, 2))
    for _ in range(400_000):
        P_pred = F @ P @ F.T + Q
        K_new = P_pred @ H.T @ np.linalg.inv(H @ P_pred @ H.T + R)
        P = (np.eye(3) - K_new @ H) @ P_pred
        if np.max(np.abs(K_new - K)) < 1e-16:
            return K_new
        K = K_new
    raise AssertionError("the reference recursion did not converge")


@pytest.mark.parametrize(("steps", "gap_noise_m", "speed_noise_mps"),
                         [(1, 0.05, 0.02), (4, 0.1, 0.05), (4, 0.5, 0.02), (10, 0.5, 0.2)])
def test_gain_matches_the_converged_filter_recursion(steps: int, gap_noise_m: float,
                                                     speed_noise_mps: float) -> None:
    K = steady_state_gain(0.01, steps, gap_noise_m, speed_noise_mps, 2.0)
    ref = _iterated_gain(0.01, steps, gap_noise_m, speed_noise_mps, 2.0)
    np.testing.assert_allclose(K, ref, rtol=1e-9, atol=1e-12)


def test_gain_is_a_fixed_point_of_one_period() -> None:
    """Predict, update with the gain, predict again: the prior covariance comes back."""
    F, Q = _period(0.01, 4, 2.0)
    R = np.diag([0.1**2, 0.05**2])
    K = steady_state_gain(0.01, 4, 0.1, 0.05, 2.0)
    # the prior P solves P = F (I - K H) P F' + Q with K = P H' (H P H' + R)^-1
    P = np.eye(3)
    for _ in range(50_000):  # a Lyapunov iteration with the fixed gain, stable since |eig|<1
        P = F @ (np.eye(3) - K @ H) @ P @ (np.eye(3) - K @ H).T @ F.T \
            + F @ K @ R @ K.T @ F.T + Q
    np.testing.assert_allclose(K, P @ H.T @ np.linalg.inv(H @ P @ H.T + R), rtol=1e-8)
    assert np.all(np.abs(np.linalg.eigvals(F @ (np.eye(3) - K @ H))) < 1.0)


def test_no_stabilising_solution_raises_instead_of_returning_a_gain() -> None:
    with pytest.raises((np.linalg.LinAlgError, ValueError)):
        steady_state_gain(0.01, 4, 0.1, 0.05, float("nan"))
