"""Recorded-style leader traces the tests drive behind."""

from __future__ import annotations

import numpy as np

from raccon.world.leader import LeaderTrajectory


def emergency_stop_lead(d_max: float = 7.5, t0: float = 30.0, total_s: float = 60.0
                        ) -> LeaderTrajectory:
    """Cruise at 25 m/s, then brake at ``d_max`` (m/s^2) from ``t0`` to a stop; 100 Hz."""
    dt = 0.01
    t = np.arange(int(total_s / dt)) * dt
    a = np.where((t >= t0) & (t < t0 + 25.0 / d_max), -d_max, 0.0)
    v = np.maximum(0.0, 25.0 + np.cumsum(a) * dt)
    a = np.r_[np.diff(v) / dt, 0.0]
    return LeaderTrajectory(dt, v, a, 100.0 + np.cumsum(v) * dt, "test:emergency-stop")
