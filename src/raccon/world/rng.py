"""Counter-based random streams of the world's kernels.

Random numbers come from a counter-based generator (a SplitMix64 hash of the scenario's key,
a stream id, the vehicle and a counter), so every draw is a pure function of the run's seed
and never of the batch it shares, the chunking, or the order of evaluation. Each consumer
draws from its own stream (``S_*``).

Its kernels are inlined across module boundaries; :mod:`raccon.world.kernel_constants`
says why numba's cache stays right.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from raccon.world.kernel_constants import FASTMATH

# stream ids: one per consumer of random numbers, so that consumers never share draws
S_RADAR_GAP = 1
S_RADAR_SPEED = 2
S_EGO_V = 3
S_EGO_A = 4
S_LATENCY = 5
S_LOSS = 6
S_REPORT = 7
S_ATTACK = 8
S_CROWD = 9

_C1 = np.uint64(0x9E3779B97F4A7C15)
_C2 = np.uint64(0xD1B54A32D192ED03)
_C3 = np.uint64(0x8CB92BA72F3D8DD7)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_S30 = np.uint64(30)
_S27 = np.uint64(27)
_S31 = np.uint64(31)
_S11 = np.uint64(11)
_INV53 = 1.0 / 9007199254740992.0


@nb.njit(cache=True, error_model="numpy", fastmath=FASTMATH, inline="always")
def _mix(z: np.uint64) -> np.uint64:
    z = (z ^ (z >> _S30)) * _M1
    z = (z ^ (z >> _S27)) * _M2
    return z ^ (z >> _S31)


@nb.njit(cache=True, error_model="numpy", fastmath=FASTMATH, inline="always")
def rand_u(key: np.uint64, stream: int, veh: int, counter: int) -> float:
    """Uniform draw in (0, 1), a pure function of its arguments."""
    z = key + np.uint64(stream) * _C1 + np.uint64(veh) * _C2 + np.uint64(counter) * _C3
    z = _mix(_mix(z))
    return (float(z >> _S11) + 0.5) * _INV53


@nb.njit(cache=True, error_model="numpy", fastmath=FASTMATH, inline="always")
def rand_n2(key: np.uint64, stream: int, veh: int, counter: int) -> tuple[float, float]:
    """Two independent standard normal draws (Marsaglia's polar method).

    Rejected pairs move on to the next sub-counter, so the result stays a pure function of
    the arguments.
    """
    base = np.uint64(key + np.uint64(stream) * _C1 + np.uint64(veh) * _C2
                     + np.uint64(counter) * _C3)
    i = np.uint64(0)
    while True:
        z = _mix(_mix(base + i * _C1))
        x = float(z >> np.uint64(40)) * (2.0 / 16777216.0) - 1.0
        y = float((z >> np.uint64(16)) & np.uint64(0xFFFFFF)) * (2.0 / 16777216.0) - 1.0
        r2 = x * x + y * y
        if 0.0 < r2 < 1.0:
            f = math.sqrt(-2.0 * math.log(r2) / r2)
            return x * f, y * f
        i += np.uint64(1)


@nb.njit(cache=True, error_model="numpy", fastmath=FASTMATH, inline="always")
def rand_n(key: np.uint64, stream: int, veh: int, counter: int) -> float:
    """Standard normal draw (Box-Muller on two counter-based uniforms)."""
    u1 = rand_u(key, stream, veh, 2 * counter)
    u2 = rand_u(key, stream, veh, 2 * counter + 1)
    return math.sqrt(-2.0 * math.log(u1)) * math.cos(6.283185307179586 * u2)

