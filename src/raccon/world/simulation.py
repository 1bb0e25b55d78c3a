"""Batch simulation of the closed loop: scenarios in, online metrics (and optional traces) out.

A :class:`Scenario` is an environment, an attack (or none), a seed and optionally a recorded
lead trace. :func:`simulate` packs a list of scenarios into the engine's batch arrays and runs
them with one strategy. Each scenario's random numbers derive from its own seed material
(``SeedSequence([seed, env.index, ...])``), so its result does not depend on what else shares
the batch; the benign run and the attacked runs of one environment and seed see the same
leader and the same sensor noise (common random numbers), which makes their difference the
attack's effect alone.
"""

from __future__ import annotations

import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from raccon.attacks.mechanisms import compile_attack
from raccon.attacks.spec import AttackSpec
from raccon.world import engine
from raccon.world import layout as lay
from raccon.world.attack_kernels import window_series
from raccon.world.config import WorldConfig
from raccon.world.control import G_MIN_M, T_GAP_CACC_S
from raccon.world.environments import Environment
from raccon.world.kernel_constants import AIR_DENSITY, GRAVITY
from raccon.world.leader import DURATION_RANGE, LeaderTrajectory, generate_leader
from raccon.world.strategies import Strategy, StrategyContext

ProgressFn = Callable[[int, int], None]


@dataclass(frozen=True)
class Scenario:
    """One run: an environment, an attack (``None`` for benign), a seed, a lead trace."""

    env: Environment
    attack: AttackSpec | None = None
    seed: int = 0
    lead: LeaderTrajectory | None = None

    @property
    def attack_name(self) -> str:
        return "benign" if self.attack is None else self.attack.name


@dataclass
class BatchResult:
    """Raw engine output for a batch; :mod:`raccon.metrics` turns it into run summaries."""

    scenarios: list[Scenario]
    world: WorldConfig
    strategy: str
    duration_s: float
    metrics: np.ndarray  # (B, N_K)
    string: np.ndarray  # (B, N, N_S)
    traces: np.ndarray | None  # (B, steps, N_T)
    trace_dt_s: float
    messages: np.ndarray | None  # (B, cap, N_L)
    strategy_results: dict[str, Any] = field(default_factory=dict)
    attack_rows: np.ndarray | None = None  # (B, N_A) the compiled attacks

    def attack_window(self, b: int, n_steps: int) -> np.ndarray:
        """Per control step: is scenario ``b``'s attack window open?"""
        if self.attack_rows is None:
            raise ValueError("no attack rows kept")
        dt = self.world.dt_s
        period = max(1, int(round(1.0 / (self.world.v2v.rate_hz * dt)))) * dt
        return window_series(self.attack_rows, b, n_steps, dt, period)

    def message_log(self, b: int) -> np.ndarray:
        """Every message addressed to scenario ``b``'s ego, in order of reception/drop."""
        if self.messages is None:
            raise ValueError("messages were not logged; pass log_messages=True")
        return self.messages[b, : int(self.metrics[b, lay.K_LOG_N])]

    def trace(self, b: int) -> np.ndarray:
        if self.traces is None:
            raise ValueError("traces were not recorded; pass record_traces=True")
        n = int(np.ceil(min(self.metrics[b, lay.K_STEPS], self.traces.shape[1] * self._decim)
                        / self._decim))
        return self.traces[b, :n]

    @property
    def _decim(self) -> int:
        return max(1, int(round(self.trace_dt_s / self.world.dt_s)))


def world_key(seed: int, env: Environment) -> np.uint64:
    return np.uint64(np.random.SeedSequence([seed, env.index, 0]).generate_state(1, np.uint64)[0])


def attack_key(seed: int, env: Environment, attack_name: str) -> np.uint64:
    tag = zlib.crc32(attack_name.encode("utf-8"))
    ss = np.random.SeedSequence([seed, env.index, 2, tag])
    return np.uint64(ss.generate_state(1, np.uint64)[0])


def leader_rng(seed: int, env: Environment) -> np.random.Generator:
    """The generator that draws the synthetic leader of ``env`` for ``seed``."""
    return np.random.default_rng(np.random.SeedSequence([seed, env.index, 1]))


def _lead_table(scenarios: Sequence[Scenario], duration_s: float, dt_s: float
                ) -> tuple[np.ndarray, np.ndarray]:
    """Stack the unique leader trajectories as (n_traj, 3, steps): position, speed, accel."""
    n_steps = int(round(duration_s / dt_s))
    cache: dict[Any, int] = {}
    trajs: list[LeaderTrajectory] = []
    index = np.empty(len(scenarios), dtype=np.int64)
    for i, sc in enumerate(scenarios):
        key: Any = ("gen", sc.env.name, sc.seed) if sc.lead is None else ("trace", id(sc.lead))
        if key not in cache:
            if sc.lead is None:
                traj = generate_leader(sc.env, duration_s, leader_rng(sc.seed, sc.env), dt_s)
            else:
                traj = sc.lead
                if abs(traj.dt_s - dt_s) > 1e-12:
                    raise ValueError(f"lead trace {traj.source} has dt {traj.dt_s} s, the "
                                     f"world runs at {dt_s} s")
                if traj.n_steps < n_steps:
                    raise ValueError(
                        f"lead trace {traj.source} lasts {traj.duration_s:.1f} s, shorter than "
                        f"the requested {duration_s:.1f} s")
            cache[key] = len(trajs)
            trajs.append(traj)
        index[i] = cache[key]
    lead = np.empty((len(trajs), 3, n_steps + 1))
    for t, traj in enumerate(trajs):
        m = min(traj.n_steps, n_steps + 1)
        lead[t, 0, :m] = traj.position_m[:m]
        lead[t, 1, :m] = traj.speed_mps[:m]
        lead[t, 2, :m] = traj.accel_mps2[:m]
        lead[t, :, m:] = lead[t, :, m - 1 : m]
    return lead, index


def string_positions(world: WorldConfig, x0: float, v0: float, d_max_mps2: float,
                     ego_gap: Callable[[float, float], float] | None = None) -> np.ndarray:
    """Where each vehicle of the string starts (m, its front; the leader at ``x0``):
    everyone at the leader's speed ``v0``, the followers at the CACC gap, a driven one at
    ``ego_gap(v0, d_max)`` (its strategy's equilibrium) when given."""
    x = np.empty(world.platoon_size)
    x[0] = x0
    for j in range(1, world.platoon_size):
        gap0 = G_MIN_M + T_GAP_CACC_S * v0
        if ego_gap is not None and world.drives(j):
            gap0 = ego_gap(v0, d_max_mps2)
        x[j] = x[j - 1] - world.vehicle.length_m - gap0
    return x


def build_batch(scenarios: Sequence[Scenario], world: WorldConfig, duration_s: float,
                ego_gap: Callable[[float, float], float] | None = None) -> dict[str, np.ndarray]:
    """Allocate and initialise the engine arrays for ``scenarios``."""
    B = len(scenarios)
    n = world.platoon_size
    dt = world.dt_s
    veh, sen, v2v = world.vehicle, world.sensors, world.v2v
    lead, trace_idx = _lead_table(scenarios, duration_s, dt)
    P = np.zeros((B, lay.N_P))
    A = np.zeros((B, lay.N_A))
    keys = np.zeros((B, 2), dtype=np.uint64)
    V = np.zeros((B, n, lay.N_V))
    brake_lag = veh.brake_lag_s if veh.brake_lag_s is not None else veh.lag_s
    v2v_steps = max(1, int(round(1.0 / (v2v.rate_hz * dt))))
    for b, sc in enumerate(scenarios):
        env = sc.env
        p = P[b]
        p[lay.P_D_MAX] = env.d_max_mps2
        p[lay.P_LAG] = 1.0 - np.exp(-dt / veh.lag_s)
        p[lay.P_BRAKE_LAG] = 1.0 - np.exp(-dt / brake_lag)
        p[lay.P_GAP_NOISE] = sen.gap_noise_m * env.radar_noise_factor
        p[lay.P_SPEED_NOISE] = sen.speed_noise_mps * env.radar_noise_factor
        p[lay.P_AR1] = 1.0 if sen.noise == "ar1" else 0.0
        p[lay.P_RHO] = sen.ar1_rho
        p[lay.P_GAP_OFFSET] = sen.gap_offset_m
        p[lay.P_SPEED_OFFSET] = sen.speed_offset_mps
        p[lay.P_RADAR_STEPS] = max(1, int(round(1.0 / (sen.radar_hz * dt))))
        p[lay.P_RADAR_MAX_STEPS] = max(1, int(round(1.0 / (sen.radar_max_hz * dt))))
        p[lay.P_EGO_V_NOISE] = sen.ego_speed_noise_mps
        p[lay.P_EGO_A_NOISE] = sen.ego_accel_noise_mps2
        p[lay.P_REP_A_OFFSET] = sen.reported_accel_offset_mps2
        p[lay.P_REP_A_NOISE] = sen.reported_accel_noise_mps2
        p[lay.P_V2V_STEPS] = v2v_steps
        p[lay.P_LAT_MIN] = v2v.latency_min_s
        p[lay.P_LAT_MAX] = v2v.latency_max_s
        p[lay.P_LOSS] = v2v.loss_prob
        p[lay.P_STALE] = v2v.staleness_s
        p[lay.P_CAPACITY] = v2v.capacity_hz
        p[lay.P_MASS] = veh.mass_kg
        p[lay.P_INV_MASS] = 1.0 / veh.mass_kg
        p[lay.P_ENV] = env.index
        p[lay.P_CDA] = veh.cda_m2
        p[lay.P_FF_MASS] = veh.controller_mass
        p[lay.P_FF_CDA] = veh.controller_cda
        p[lay.P_CRR] = veh.rolling_resistance
        p[lay.P_POWER] = veh.power_w
        p[lay.P_DRIVE_ACC] = veh.max_drive_accel_mps2
        p[lay.P_LENGTH] = veh.length_m
        p[lay.P_TRACE] = trace_idx[b]
        p[lay.P_N_VEH] = n
        p[lay.P_EGO] = world.ego
        p[lay.P_DRIVE_ALL] = 1.0 if world.rows_per_scenario > 1 else 0.0
        p[lay.P_T_END] = duration_s - 1e-9
        A[b] = compile_attack(sc.attack)
        for part in sc.attack.parts if sc.attack is not None else ():
            age = part.replay_age_s()
            if age is not None and age * v2v.rate_hz >= lay.REPLAY_SLOTS:
                raise ValueError(
                    f"attack {sc.attack_name!r} replays messages {age:g} s old; at "
                    f"{v2v.rate_hz:g} Hz the replay buffer holds {lay.REPLAY_SLOTS} messages "
                    f"({lay.REPLAY_SLOTS / v2v.rate_hz:g} s)")
        keys[b, 0] = world_key(sc.seed, env)
        keys[b, 1] = attack_key(sc.seed, env, sc.attack_name)
        # initial state: everyone at the leader's speed, followers at the CACC gap
        tr = trace_idx[b]
        v0 = lead[tr, 1, 0]
        V[b, :, lay.V_X] = string_positions(world, lead[tr, 0, 0], v0, env.d_max_mps2,
                                            ego_gap)
        V[b, 0, lay.V_V] = v0
        for j in range(1, n):
            V[b, j, lay.V_V] = v0
            f_res = 0.5 * AIR_DENSITY * veh.cda_m2 * v0 * v0 + (
                veh.rolling_resistance * veh.mass_kg * GRAVITY if v0 > 0.01 else 0.0)
            V[b, j, lay.V_FD] = f_res  # cruising: drive force balances resistance
            V[b, j, lay.V_HELD_ID] = -1.0
            V[b, j, lay.V_NEXT_ARRIVAL] = np.inf
            V[b, j, lay.V_LAST_RADAR] = -1e9
        for j in range(n):
            # stagger the send slots of the vehicles of the string
            V[b, j, lay.V_NEXT_SEND] = (3 * j) % v2v_steps
    K = np.zeros((B, lay.N_K))
    for c in (lay.K_THW_MIN, lay.K_A_THW_MIN, lay.K_MIN_TTC, lay.K_MIN_GAP):
        K[:, c] = np.inf
    for c in (lay.K_THW_MAX, lay.K_A_THW_MAX):
        K[:, c] = -np.inf
    S = np.zeros((B, n, lay.N_S))
    S[:, :, lay.S_THW_MIN] = np.inf
    return dict(
        P=P, A=A, V=V, keys=keys, lead=lead,
        Q=np.zeros((B, n, lay.QUEUE_SLOTS, lay.N_M)),
        R=np.zeros((B, lay.REPLAY_SLOTS, lay.N_R)),
        K=K,
        S=S,
    )


def _log_capacity(A: np.ndarray, world: WorldConfig, duration_s: float) -> int:
    """Rows for the ego's message log: genuine messages plus the most an attacker injects."""
    inject = 0.0
    for row in A:
        rate = 0.0
        for o in range(0, lay.N_A, lay.N_STAGE):
            action = row[o + lay.A_ACTION]
            if action in (lay.ACT_INJECT, lay.ACT_REPLAY):
                rate += row[o + lay.A_RATE]
            elif action == lay.ACT_FLOOD and row[o + lay.A_SPOOF]:
                rate += 1.0 / world.dt_s  # one spoofed packet a control step
        inject = max(inject, rate)
    return int(duration_s * (world.v2v.rate_hz + inject) * 1.05) + 64


class CoSimulation:
    """Another simulator in the loop (``raccon sumo``'s bridge, :mod:`raccon.sumo`): it
    drives the leader, and sees the followers, step by step. :func:`simulate` calls it with
    the engine's arrays before the first step and before every step ``k``, when the
    followers are at their state of time ``k * dt``: it writes the leader's state of that
    time into ``arrays["lead"][:, :, k]`` (the scenarios' lead table), and returns False to
    end the drive there (the leader left its simulation)."""

    def start(self, arrays: dict[str, np.ndarray], world: WorldConfig) -> None:
        """The engine arrays of the batch (its initial state built), before the first step."""

    def before_step(self, k: int, t: float) -> bool:
        """Bring the leader to step ``k``; False ends every drive of the batch at ``k``."""
        return True


class StepHook:
    """Called by :func:`simulate` around each step's sensing half (see ``hook``)."""

    def start(self, arrays: dict[str, np.ndarray], world: WorldConfig) -> None:
        """The engine arrays (``Q``, ``V``, ``K``, ...) of the batch, before the first step."""

    def before_sense(self, k: int, t: float) -> None:
        """Before step ``k`` senses: messages put in the queue now are judged in this step."""

    def after_sense(self, k: int, t: float) -> None:
        """After step ``k`` sensed (and the receiver judged what had arrived)."""


def advance_rows(arr: dict[str, np.ndarray], k0: int, k1: int, a_ext: np.ndarray,
                 fast: np.ndarray, dt: float, decim: int, law: int, phase: int,
                 rows: tuple[int, int] | None = None) -> None:
    """:func:`engine.advance` over the engine arrays ``arr`` (:func:`build_batch`'s, with
    ``T``, ``L`` and ``OBS``): every scenario, or the scenarios ``rows = (lo, hi)`` (their
    observation rows, ``a_ext`` and ``fast`` with them; the leader table is shared)."""
    if rows is None:  # every scenario: the arrays themselves (a step's hot path)
        engine.advance(arr["P"], arr["A"], arr["V"], arr["Q"], arr["L"], arr["R"], arr["K"],
                       arr["S"], arr["keys"], arr["lead"], arr["T"], arr["OBS"], a_ext, fast,
                       k0, k1, dt, decim, law, phase)
        return
    lo, hi = rows
    m = arr["OBS"].shape[0] // max(arr["P"].shape[0], 1)  # observation rows per scenario
    sl, ol = slice(lo, hi), slice(lo * m, hi * m)
    engine.advance(arr["P"][sl], arr["A"][sl], arr["V"][sl], arr["Q"][sl], arr["L"][sl],
                   arr["R"][sl], arr["K"][sl], arr["S"][sl], arr["keys"][sl], arr["lead"],
                   arr["T"][sl], arr["OBS"][ol], a_ext[ol], fast[ol], k0, k1, dt, decim,
                   law, phase)


def simulate(
    scenarios: Sequence[Scenario],
    strategy: Strategy,
    world: WorldConfig | None = None,
    duration_s: float = 900.0,
    *,
    record_traces: bool = False,
    trace_dt_s: float = 0.1,
    log_messages: bool = False,
    progress: ProgressFn | None = None,
    chunk_steps: int = 2000,
    hook: StepHook | None = None,
    cosim: CoSimulation | None = None,
) -> BatchResult:
    """Run ``scenarios`` for ``duration_s`` seconds with ``strategy`` driving the ego (or,
    with ``world.strategy_drives == "all"``, every follower: the strategy then sees
    ``len(scenarios) * (platoon_size - 1)`` observation rows, see :class:`StrategyContext`).

    ``hook`` (step-by-step strategies only) is called with the engine's arrays before the
    first step and around each step's sensing half: a test harness uses it to put crafted
    messages into the ego's receive queue. ``cosim`` drives the leader step by step from
    another simulator (:class:`CoSimulation`); the batch then runs one step at a time.
    """
    world = world or WorldConfig()
    if not scenarios:
        raise ValueError("no scenario to simulate")
    DURATION_RANGE.require(duration_s, "duration_s")  # finite, positive, at most 24 h
    dt = world.dt_s
    n_steps = int(round(duration_s / dt))
    arr = build_batch(scenarios, world, duration_s, strategy.equilibrium_gap_m)
    B = len(scenarios)
    decim = max(1, int(round(trace_dt_s / dt))) if record_traces else 0
    T = (np.full((B, n_steps // decim + 1, lay.N_T), np.nan, dtype=np.float64)
         if record_traces else np.zeros((B, 0, lay.N_T)))
    cap = _log_capacity(arr["A"], world, duration_s) if log_messages else 0
    L = np.zeros((B, cap, lay.N_L))
    # one observation row per scenario (its ego), or one per follower of its string
    m = world.rows_per_scenario
    rows = B * m
    strategy.start(StrategyContext(
        batch_size=rows, n_steps=n_steps, dt_s=dt,
        envs=tuple(sc.env.name for sc in scenarios for _ in range(m)),
        rows_per_scenario=m, ego_row=world.ego_row))
    OBS = np.zeros((rows, lay.N_O))
    arr.update(T=T, L=L, OBS=OBS)
    K = arr["K"]
    a_ext = np.zeros(rows)
    fast = np.zeros(rows)
    if hook is not None:
        if strategy.law_code is not None:
            raise ValueError("a step hook needs a step-by-step strategy, not a compiled law")
        hook.start(arr, world)
    if cosim is not None:
        cosim.start(arr, world)
    if strategy.law_code is not None:
        span = chunk_steps if cosim is None else 1
        for k0 in range(0, n_steps, span):
            if cosim is not None and not cosim.before_step(k0, k0 * dt):
                break
            k1 = min(n_steps, k0 + span)
            advance_rows(arr, k0, k1, a_ext, fast, dt, decim, strategy.law_code,
                         engine.PHASE_BOTH)
            if progress is not None and (cosim is None or k1 % chunk_steps == 0):
                progress(k1, n_steps)
    else:
        for k in range(n_steps):
            if cosim is not None and not cosim.before_step(k, k * dt):
                break
            if hook is not None:
                hook.before_sense(k, k * dt)
            advance_rows(arr, k, k + 1, a_ext, fast, dt, decim, 0, engine.PHASE_SENSE)
            if hook is not None:
                hook.after_sense(k, k * dt)
            if not OBS[:, lay.O_ALIVE].any():
                break
            a_des = np.asarray(strategy.act(OBS), dtype=np.float64)
            if a_des.shape != (rows,):
                raise ValueError(f"strategy {strategy.name} returned shape {a_des.shape}, "
                                 f"expected ({rows},)")
            want_fast = strategy.radar_fast()
            fast[:] = 0.0 if want_fast is None else want_fast
            advance_rows(arr, k, k + 1, a_des, fast, dt, decim, 0, engine.PHASE_ACT)
            if progress is not None and (k + 1) % chunk_steps == 0:
                progress(k + 1, n_steps)
    if progress is not None:
        progress(n_steps, n_steps)
    return BatchResult(
        scenarios=list(scenarios), world=world, strategy=strategy.name,
        duration_s=duration_s, metrics=K, string=arr["S"],
        traces=T if record_traces else None,
        trace_dt_s=decim * dt if record_traces else 0.0,
        messages=L if log_messages else None,
        strategy_results=strategy.finish(),
        attack_rows=arr["A"],
    )
