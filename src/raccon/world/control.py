"""COMP, the acceleration computation module: ACC and CACC after Amoozadeh et al. (2015).

The equations are the paper's (section II-C)::

    g_safe = 0.1 v_E + v_E^2 / (2 D_E^max) - v_P^2 / (2 D_P^max) + G_min
    a_E(A) = -K_a D_P^max + K_v (v_P - v_E) + K_g (g - v_E T_gap^A - G_min)
    a_E(C) =  K_a a_P     + K_v (v_P - v_E) + K_g (g - v_E T_gap^C - G_min)

and both laws switch to collision-avoidance mode (maximum deceleration ``-D_E^max``) when
``g <= g_safe``. The scalar kernels are numba functions used inside the simulation loop;
the numpy wrappers take arrays with a leading batch axis.

Controllers are registered by name (:data:`CONTROLLERS`); a user registers their own with
:func:`register_controller`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numba as nb
import numpy as np

K_A = 0.66
K_V_PER_S = 0.99
K_G_PER_S2 = 4.08
G_MIN_M = 1.0
T_GAP_ACC_S = 1.2
T_GAP_CACC_S = 0.55
#: the COMP output is limited to what a passenger car's powertrain gives (m/s^2)
A_MAX_MPS2 = 2.5


@nb.njit(cache=True, error_model="numpy", inline="always")
def g_safe_m(v_e: float, v_p: float, d_e_max: float, d_p_max: float) -> float:
    """Safe space gap (m) of the paper's ACC/CACC."""
    return 0.1 * v_e + v_e * v_e / (2.0 * d_e_max) - v_p * v_p / (2.0 * d_p_max) + G_MIN_M


@nb.njit(cache=True, error_model="numpy", inline="always")
def acc_gap_control(v_p: float, v_e: float, gap: float, d_p_max: float) -> float:
    """ACC gap-control law a_E(A), unclipped (m/s^2): the CACC law's form with ``a_P = 0``,
    ``T_gap^A`` and the ``-K_a D_P^max`` term, as :func:`comp_law` computes it."""
    return -K_A * d_p_max + cacc_gap_control(0.0, v_p, v_e, gap, T_GAP_ACC_S)


@nb.njit(cache=True, error_model="numpy", inline="always")
def cacc_gap_control(a_p: float, v_p: float, v_e: float, gap: float, t_gap: float) -> float:
    """CACC gap-control law a_E(C) with time gap ``t_gap`` (s), unclipped (m/s^2)."""
    return K_A * a_p + K_V_PER_S * (v_p - v_e) + K_G_PER_S2 * (gap - v_e * t_gap - G_MIN_M)


@nb.njit(cache=True, error_model="numpy", inline="always")
def _limit(a: float, d_max: float) -> float:
    if a > A_MAX_MPS2:
        return A_MAX_MPS2
    if a < -d_max:
        return -d_max
    return a


@nb.njit(cache=True, error_model="numpy", inline="always")
def comp_law(a_p: float, v_p: float, v_e: float, gap: float, d_e_max: float, d_p_max: float,
             t_gap_s: float, extra_mps2: float) -> float:
    """COMP, the one implementation: the gap-control law with time gap ``t_gap_s`` plus
    ``extra_mps2``, collision-avoidance mode (``-D_E^max`` when ``g <= g_safe``) and limits.

    CACC is ``(a_P, T_gap^C, 0)``; the paper's ACC is ``(0, T_gap^A, -K_a D_P^max)``; RACCON's
    smooth fallback ramps between the two. The world's controllers, the on-board Comparator
    and the Mitigator's candidates all call this function.
    """
    if gap <= g_safe_m(v_e, v_p, d_e_max, d_p_max):
        return -d_e_max
    return _limit(extra_mps2 + cacc_gap_control(a_p, v_p, v_e, gap, t_gap_s), d_e_max)


@nb.njit(cache=True, error_model="numpy")
def acc_accel(
    a_p: float, v_p: float, v_e: float, gap: float, d_e_max: float, d_p_max: float
) -> float:
    """ACC desired acceleration with collision-avoidance mode (m/s^2). ``a_p`` is unused."""
    return comp_law(0.0, v_p, v_e, gap, d_e_max, d_p_max, T_GAP_ACC_S, -K_A * d_p_max)


@nb.njit(cache=True, error_model="numpy")
def cacc_accel(
    a_p: float, v_p: float, v_e: float, gap: float, d_e_max: float, d_p_max: float
) -> float:
    """CACC desired acceleration with collision-avoidance mode (m/s^2)."""
    return comp_law(a_p, v_p, v_e, gap, d_e_max, d_p_max, T_GAP_CACC_S, 0.0)


@nb.njit(cache=True, error_model="numpy")
def in_collision_avoidance(v_e: float, v_p: float, gap: float, d_e_max: float,
                           d_p_max: float) -> bool:
    return gap <= g_safe_m(v_e, v_p, d_e_max, d_p_max)


ScalarLaw = Callable[[float, float, float, float, float, float], float]


@dataclass(frozen=True)
class Controller:
    """A COMP law. ``law(a_p, v_p, v_e, gap, d_e_max, d_p_max)`` is a numba function."""

    name: str
    law: ScalarLaw
    uses_v2v: bool
    t_gap_s: float
    description: str

    def __call__(
        self,
        a_p_mps2: np.ndarray,
        v_p_mps: np.ndarray,
        v_e_mps: np.ndarray,
        gap_m: np.ndarray,
        d_e_max_mps2: np.ndarray | float,
        d_p_max_mps2: np.ndarray | float,
    ) -> np.ndarray:
        """Batch evaluation (arrays broadcast against each other)."""
        return _batch(self.law, *np.broadcast_arrays(
            np.asarray(a_p_mps2, float), np.asarray(v_p_mps, float),
            np.asarray(v_e_mps, float), np.asarray(gap_m, float),
            np.asarray(d_e_max_mps2, float), np.asarray(d_p_max_mps2, float)))


@nb.njit(cache=False)
def _batch_impl(law, a, vp, ve, g, de, dp):
    out = np.empty(a.shape[0])
    for i in range(a.shape[0]):
        out[i] = law(a[i], vp[i], ve[i], g[i], de[i], dp[i])
    return out


def _batch(law: ScalarLaw, *arrays: np.ndarray) -> np.ndarray:
    shape = arrays[0].shape
    flat = [np.ascontiguousarray(x).reshape(-1) for x in arrays]
    return np.asarray(_batch_impl(law, *flat)).reshape(shape)


CONTROLLERS: dict[str, Controller] = {}


def register_controller(controller: Controller) -> Controller:
    """Register a COMP law by name; registering a taken name is an error."""
    if controller.name in CONTROLLERS:
        raise ValueError(f"a controller named {controller.name!r} is already registered")
    if not isinstance(controller.law, nb.core.registry.CPUDispatcher):
        raise TypeError("a controller's law must be a numba.njit function")
    CONTROLLERS[controller.name] = controller
    return controller


register_controller(Controller("cacc", cacc_accel, True, T_GAP_CACC_S,
                               "Amoozadeh CACC, T_gap 0.55 s, V2V acceleration"))
register_controller(Controller("acc", acc_accel, False, T_GAP_ACC_S,
                               "Amoozadeh ACC, T_gap 1.2 s, radar only"))


def get_controller(name: str) -> Controller:
    try:
        return CONTROLLERS[name]
    except KeyError:
        raise ValueError(
            f"unknown controller {name!r}; registered: {', '.join(CONTROLLERS)}"
        ) from None
