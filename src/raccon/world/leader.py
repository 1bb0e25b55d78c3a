"""Embedded generator of the preceding (lead) vehicle's trajectory.

The paper drove a physical simulator (RDS1000) with ambient traffic; we generate the leader's
driving instead, from a small behavioural model that is physical by construction:

* a driver who tracks a target speed (speed limit x weather/night factor x a traffic factor
  that changes at random times, exponential holding time) with an IDM-like free-road term;
* stops at signals (city and suburban) and stop-and-go waves, approached with the kinematic
  stopping deceleration ``v^2 / (2 d)``;
* occasional hard braking and emergency braking (to the road's ``d_max_mps2``);
* bounded jerk (2 m/s^3 in normal driving, 8 m/s^3 in hard braking, after Bosetti et al. 2014
  and the jerk distributions in naturalistic driving data), since infinite jerk inflates any
  detector's false positives (see FINDINGS);
* driver fluctuations (an Ornstein-Uhlenbeck acceleration noise) and wind gusts acting on
  aerodynamic drag in windy weather.

All randomness is drawn from the ``numpy.random.Generator`` handed in, so a trajectory
reproduces bit for bit from its seed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np

from raccon.validation_errors import Range
from raccon.world.environments import Environment
from raccon.world.kernel_constants import AIR_DENSITY

MAX_DURATION_S = 24 * 3600.0
"""Longest drive (and lead trace) raccon simulates: 24 h. Every array of a run grows with
its length (the leader, the traces, the message log), so an unbounded one (``--minutes
1e9``) would try to allocate hundreds of TiB instead of failing with a clear message."""

DURATION_RANGE = Range(0.0, MAX_DURATION_S, "s", lo_open=True, note="at most 24 h")
"""What ``duration_s`` of a drive may be; :meth:`Range.require` states it when it is not."""

LEAD_CDA_M2 = 0.66
LEAD_MASS_KG = 1500.0


@dataclass(frozen=True)
class LeaderTrajectory:
    """A preceding vehicle's trajectory sampled every ``dt_s``."""

    dt_s: float
    speed_mps: np.ndarray
    accel_mps2: np.ndarray
    position_m: np.ndarray
    source: str

    @property
    def n_steps(self) -> int:
        return int(self.speed_mps.shape[0])

    @property
    def time_s(self) -> np.ndarray:
        return np.arange(self.n_steps) * self.dt_s

    @property
    def duration_s(self) -> float:
        return self.n_steps * self.dt_s


@nb.njit(cache=True)
def _generate(
    n: int,
    dt: float,
    cruise: float,
    d_max: float,
    a_comf: float,
    b_comf: float,
    signal_spacing: float,
    red_prob: float,
    sg_rate: float,
    hb_rate: float,
    emerg_share: float,
    gust_std: float,
    is_city: bool,
    uni: np.ndarray,
    nrm: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    speed = np.empty(n)
    accel = np.empty(n)
    pos = np.empty(n)
    ui = 0
    nu = uni.shape[0]

    v = cruise * (0.6 + 0.3 * uni[ui % nu])
    ui += 1
    a = 0.0
    s = 0.0
    traffic = 0.85 + 0.2 * uni[ui % nu]
    ui += 1
    next_traffic_t = 20.0 + 40.0 * uni[ui % nu]
    ui += 1
    next_signal = 1e18
    if signal_spacing > 0:
        next_signal = signal_spacing * (0.5 + uni[ui % nu])
        ui += 1
    signal_decided = False
    signal_red = False
    wait_until = -1.0
    sg_active = False
    sg_speed = 0.0
    sg_until = 0.0
    hb_until = -1.0
    hb_decel = 0.0
    hb_jerk = 8.0
    noise = 0.0
    gust = 0.0
    tau_noise = 1.5
    tau_gust = 3.0
    sig_noise = 0.06
    k_noise = np.sqrt(2.0 * dt / tau_noise) * sig_noise
    k_gust = np.sqrt(2.0 * dt / tau_gust) * gust_std
    p_sg = sg_rate / 60.0 * dt
    p_hb = hb_rate / 60.0 * dt
    stopped_at_signal = False

    for k in range(n):
        t = k * dt
        # --- random processes
        noise += -noise * dt / tau_noise + k_noise * nrm[(2 * k) % nrm.shape[0]]
        gust += -gust * dt / tau_gust + k_gust * nrm[(2 * k + 1) % nrm.shape[0]]
        if t >= next_traffic_t:
            lo = 0.45 if is_city else 0.6
            traffic = lo + (1.05 - lo) * uni[ui % nu]
            ui += 1
            next_traffic_t = t + 15.0 - 40.0 * np.log(1e-12 + uni[ui % nu])
            ui += 1
        # stop-and-go wave: slow to a crawl or a stop, hold, resume
        if not sg_active and hb_until < t and v > 5.0:
            if uni[ui % nu] < p_sg:
                sg_active = True
                sg_speed = 4.0 * uni[(ui + 1) % nu]
                sg_until = -1.0
                ui += 2
            ui += 1
        # hard / emergency braking events
        if hb_until < t and v > 3.0:
            if uni[ui % nu] < p_hb:
                if uni[(ui + 1) % nu] < emerg_share:
                    hb_decel = d_max
                    hb_until = t + 1.5 + 2.0 * uni[(ui + 2) % nu]
                else:
                    hb_decel = min(d_max, 3.5 + 2.5 * uni[(ui + 2) % nu])
                    hb_until = t + 1.0 + 2.0 * uni[(ui + 3) % nu]
                ui += 4
            ui += 1

        v_target = cruise * traffic
        # --- desired acceleration: speed-dependent acceleration ceiling (CARMA's leaders reach
        # 2.2-2.4 m/s^2 from low speed and 1.25-1.5 m/s^2 at 15-25 m/s), gentle free-road
        # braking when the target speed drops (no -2 m/s^2 spikes outside events)
        a_cap = max(0.35 * a_comf, a_comf - 0.05 * a_comf / 2.4 * v)
        a_free = a_cap * (1.0 - (v / max(v_target, 0.5)) ** 4)
        if a_free < -0.8:
            a_free = -0.8
        a_des = a_free
        if sg_active:
            if v > sg_speed + 0.3 and sg_until < 0:
                a_des = min(a_des, -min(b_comf, 0.3 + 0.08 * (v - sg_speed) ** 2 / 2.0))
            else:
                if sg_until < 0:
                    sg_until = t + 5.0 + 15.0 * uni[ui % nu]
                    ui += 1
                if t < sg_until:
                    a_des = min(a_des, 0.5 * (sg_speed - v))
                else:
                    sg_active = False
        if signal_spacing > 0:
            dist = next_signal - s
            if not signal_decided and dist < 200.0:
                signal_decided = True
                signal_red = uni[ui % nu] < red_prob
                ui += 1
                wait_until = -1.0
            if signal_red:
                if v < 0.05 and dist < 6.0:
                    if wait_until < 0:
                        wait_until = t + 8.0 + 30.0 * uni[ui % nu]
                        ui += 1
                    stopped_at_signal = True
                    if t < wait_until:
                        a_des = -1.0
                    else:
                        signal_red = False
                        stopped_at_signal = False
                else:
                    b_req = v * v / (2.0 * max(dist - 2.0, 0.3))
                    if b_req > 0.6 * b_comf or dist < 8.0:
                        a_des = min(a_des, -min(b_req, 1.6 * b_comf))
            if dist < 0.0:
                next_signal = s + signal_spacing * (0.5 + uni[ui % nu])
                ui += 1
                signal_decided = False
                signal_red = False
        a_des = max(-b_comf * 1.6, min(a_cap, a_des)) + noise
        jerk_lim = 2.0
        if t < hb_until:
            a_des = -hb_decel
            jerk_lim = hb_jerk
        elif a_des < a - 0.5 and a < -2.5:
            jerk_lim = 4.0
        # --- jerk-limited response plus wind on drag
        da = a_des - a
        step = jerk_lim * dt
        if da > step:
            da = step
        elif da < -step:
            da = -step
        a = a + da
        drag_gust = (
            0.5 * AIR_DENSITY * LEAD_CDA_M2 / LEAD_MASS_KG * ((v + gust) * abs(v + gust) - v * v)
        )
        a_act = a - drag_gust
        if a_act < -d_max:
            a_act = -d_max
        # drivers release the brake as the car comes to rest (no infinite stopping jerk)
        if a_act < 0.0 and a_act < -v / 0.3:
            a_act = -v / 0.3
            if a < a_act:
                a = a_act
        if v <= 0.0 and a_act < 0.0:
            a_act = 0.0
            if a < 0.0:
                a = 0.0
        if stopped_at_signal and v <= 0.0:
            a_act = 0.0
        v_new = v + a_act * dt
        if v_new < 0.0:
            a_act = -v / dt
            v_new = 0.0
        s += v * dt + 0.5 * a_act * dt * dt
        v = v_new
        speed[k] = v
        accel[k] = a_act
        pos[k] = s
    return speed, accel, pos


def generate_leader(
    env: Environment,
    duration_s: float,
    rng: np.random.Generator,
    dt_s: float = 0.01,
) -> LeaderTrajectory:
    """Generate ``duration_s`` seconds of the preceding vehicle's driving in ``env``."""
    DURATION_RANGE.require(duration_s, "duration_s")
    if not 0 < dt_s <= 0.1:
        raise ValueError(f"dt_s must be in (0, 0.1], got {dt_s!r}")
    n = int(round(duration_s / dt_s))
    uni = rng.random(6 * n + 64)  # at most a few draws a step: never recycled
    nrm = rng.standard_normal(2 * n)
    speed, accel, pos = _generate(
        n,
        dt_s,
        env.cruise_speed_mps,
        env.d_max_mps2,
        env.comfort_accel_mps2,
        env.comfort_decel_mps2,
        env.signal_spacing_m or -1.0,
        env.red_light_prob,
        env.stop_and_go_rate_per_min,
        env.hard_brake_rate_per_min,
        env.emergency_brake_share,
        env.wind_gust_std_mps,
        env.terrain == "city",
        uni,
        nrm,
    )
    return LeaderTrajectory(dt_s, speed, accel, pos, source=f"generator:{env.name}")
