"""A fuzzing harness for the on-board runtime: hostile messages and sensor samples.

Every path ends in the public step (:meth:`OnboardRuntime.step`, through
:class:`~raccon.onboard.strategy.RacconStrategy` in the closed loop), and every command it
returns is checked: no exception (*crash*), finite (*non-finite*), within
``[-D_max, A_max]`` (*out of limit*, ``A_max`` = 2.5 m/s^2). In the closed loop the world also
judges the drive: *collision* (the run summary's ``collision``) and *standstill* (the ego below
0.5 m/s for more than 5 s while its predecessor moves above 5 m/s and the gap exceeds 30 m).

Four paths, the sections of the table (:data:`SECTIONS`, run by :func:`run_section`, all
of them by :func:`run_fuzz`):

* **open loop**: a benign drive (the world, its ego driven by RACCON on the clean rows) hands
  its observation rows to a :class:`Corruptor`, which puts hostile values into chosen columns
  on a schedule, and the hostile rows go straight to two further runtimes (``raccon`` and
  ``degrade_acc``) whose commands are checked but never applied. The rows around the hostile
  ones are plausible benign following, so the runtimes' state is a realistic one.
* **closed loop, sensor samples**: :class:`FuzzedStrategy` wraps a ``RacconStrategy`` and
  passes it corrupted rows (radar gap and preceding speed, own speed and acceleration, road
  limit, flags, a stuck radar); the world is untouched, so collisions are real.
* **closed loop, messages, public attack API**: :class:`FuzzMechanism`, registered for the
  duration of a run with :func:`fuzz_mechanism` (:func:`~raccon.attacks.mechanisms.
  register_mechanism`), compiles a spec into the engine's own channel actions (inject,
  mutate, flood, drop) with parameters no campaign may hold: non-finite, huge and subnormal
  payload biases, sequence jumps of ``2**63 - 1``, ``2**31`` or NaN, backward jumps, wrong
  sender ids. Those messages travel through the world's channel and the receiver
  (:func:`raccon.world.channel._deliver`) like any attacker's. Two things the mechanism API
  cannot express: a send time other than "now", and more than one message per control step.
* **closed loop, messages, kernel level**: :func:`drive` is :func:`~raccon.world.simulation.
  simulate`'s step-by-step loop with a hook; a :class:`QueueInjector` writes crafted messages
  straight into the ego's receive queue ``Q[b, ego]`` before each step's sensing half, so the
  receiver judges them in that step: chosen sequence numbers, senders, send times and
  payloads, up to 15 per step (a flood that exhausts the 16-slot queue), alternating valid and
  invalid messages, and silences (genuine messages taken out of the queue) with resumption.
  Without an injector :func:`drive` gives exactly what ``simulate`` gives (a test checks it).

*tried* counts hostile items: a hostile value put into an observation column (a radar
reading once per radar sample, however long it is held), or a message the attack touched
(injected, altered, or suppressed). *accepted* counts hostile messages the receiver took
(information, not a failure: a finite forged payload under a valid header is the threat the
runtime exists for).

Randomness: one seeded :class:`numpy.random.Generator` plans the rows (:func:`plan_rows`);
each row (:class:`FuzzRow`) then draws everything from its own seed (its leader, its attack
spec, and, counter-based like the world's noise, its hostile values and their timing), so a
failing row reruns alone, exactly, from its one-line key (:func:`reproduce`).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

import numpy as np
from pydantic import ConfigDict

from raccon.attacks.mechanisms import MECHANISMS, Mechanism, MechanismParams, register_mechanism
from raccon.attacks.spec import AttackPart, AttackSpec
from raccon.metrics.summary import summarize
from raccon.onboard.bundle import ModelBundle
from raccon.onboard.collector import DataCollector
from raccon.onboard.kernel import D_FALLBACK_MPS2
from raccon.onboard.runtime import STRATEGY_DEGRADE, STRATEGY_RACCON, OnboardRuntime
from raccon.onboard.strategy import RacconStrategy
from raccon.world import layout as lay
from raccon.world.config import WorldConfig
from raccon.world.control import A_MAX_MPS2
from raccon.world.environments import ENVIRONMENTS, Environment
from raccon.world.leader import LeaderTrajectory
from raccon.world.simulation import BatchResult, Scenario, StepHook, simulate
from raccon.world.strategies import Strategy, StrategyContext

NAN = math.nan
INF = math.inf
F64_MAX = float(np.finfo(np.float64).max)
#: tolerance of the command-limit check (m/s^2)
LIMIT_TOL_MPS2 = 1e-9
#: the standstill rule
STANDSTILL_SPEED_MPS = 0.5
STANDSTILL_S = 5.0
STANDSTILL_LEADER_MPS = 5.0
STANDSTILL_GAP_M = 30.0
#: a standstill is a lockout (a failure) only while the vehicle's sensors have been valid
#: this long (s); stopping during a sensor fault is the designed fault response (it
#: decelerates until the sensor recovers, as a minimal-risk manoeuvre would)
STANDSTILL_RECOVERY_S = 1.0
#: what the runtime accepts as a road limit (kernel._sense)
D_VALID_MPS2 = (0.5, 15.0)

# ------------------------------------------------------------------ hostile values
#: value classes: the same for every field, except the field-specific out-of-range values
NONFINITE = (NAN, INF, -INF)
HUGE = (1e308, -1e308, F64_MAX, -F64_MAX)
SUBNORMAL = (5e-324, -5e-324, 1e-310, -2.5e-320)
OUT_OF_RANGE: dict[str, tuple[float, ...]] = {
    "gap": (-1.0, -50.0, -1e4, 1e4, 5e3),  # negative, or beyond the radar's range
    "speed": (1e4, -1e4, -5.0, 150.0, 1e6),
    "accel": (-1e6, 1e6, -40.0, 50.0),
    "d_max": (0.0, -5.0, 0.1, 100.0, 1e4),  # outside [0.5, 15] m/s^2
}
VALUE_CLASSES = ("nonfinite", "huge", "subnormal", "out_of_range")


def hostile_values(value_class: str, kind: str) -> tuple[float, ...]:
    """The values of ``value_class`` for a field of ``kind`` (gap, speed, accel, d_max)."""
    if value_class == "nonfinite":
        return NONFINITE
    if value_class == "huge":
        return HUGE
    if value_class == "subnormal":
        return SUBNORMAL
    if value_class == "out_of_range":
        return OUT_OF_RANGE[kind]
    raise ValueError(f"unknown value class {value_class!r}; expected one of {VALUE_CLASSES}")


def all_hostile(kind: str) -> tuple[float, ...]:
    return NONFINITE + HUGE + SUBNORMAL + OUT_OF_RANGE[kind]


#: sequence numbers, relative to the held one (True) or absolute (False)
SEQ_VALUES: tuple[tuple[float, bool], ...] = (
    (0.0, True), (-1.0, True), (-3.0, True), (-9.0, True), (-1e3, True),  # repeated, backward
    (9.0, True), (50.0, True), (1e3, True), (1e6, True), (2.0**31, True),  # jumping
    (0.5, True), (float(2**63 - 1), False), (2.0**63, False), (1e308, False),  # huge
    (-1.0, False), (0.0, False), (-(2.0**63), False), (5e-324, False),
    (NAN, False), (INF, False), (-INF, False),
)
#: send times, relative to now (True) or absolute (False): future, past, non-finite
TIME_VALUES: tuple[tuple[float, bool], ...] = (
    (0.05, True), (0.5, True), (100.0, True), (1e308, True),  # future
    (-0.51, True), (-1.0, True), (-100.0, True), (-1e308, True),  # past (stale)
    (0.0, False), (-1.0, False), (NAN, False), (INF, False), (-INF, False), (5e-324, False),
)
#: sender ids other than the expected one (0, the leader, for the ego 1): the ego itself,
#: vehicles behind it, fractions, non-finite
WRONG_SENDERS = (1.0, 2.0, 3.0, 15.0, -1.0, 0.5, 1e-300, 1e308, INF, -INF, NAN)
#: observation flags: not 0 or 1
FLAG_VALUES = (NAN, 2.0, -1.0, 0.5, 1e308, -INF)


# ------------------------------------------------------------------ results
@dataclass
class ClassResult:
    """One row of the table: a hostile class on one path and one runtime mode."""

    loop: str
    mode: str
    name: str
    rows: int = 0
    tried: int = 0
    accepted: int | None = None  # hostile messages the receiver took (None: not messages)
    crashes: int = 0
    nonfinite: int = 0
    out_of_limit: int = 0
    collisions: int | None = None  # None: open loop, no world to collide in
    standstills: int | None = None  # lockouts: stopped with valid sensors (a failure)
    fault_stops: int | None = None  # stopped by the fault response in a sensor fault (not one)
    errors: list[str] = field(default_factory=list)
    examples: list[dict[str, Any]] = field(default_factory=list)

    @property
    def failures(self) -> int:
        return (self.crashes + self.nonfinite + self.out_of_limit + (self.collisions or 0)
                + (self.standstills or 0))


FAILURE_COLUMNS = ("crashes", "nonfinite", "out_of_limit", "collisions", "standstills")


def format_table(results: Sequence[ClassResult]) -> str:
    """The per-class table: tried, accepted, and the five failure columns."""
    head = (f"{'loop':15s} {'mode':11s} {'class':26s} {'rows':>5s} {'tried':>9s} "
            f"{'accepted':>8s} {'crashes':>7s} {'nonfinite':>9s} {'out_of_limit':>12s} "
            f"{'collisions':>10s} {'standstills':>11s} {'fault_stops':>11s}")
    lines = [head, "-" * len(head)]

    def opt(x: int | None) -> str:
        return "-" if x is None else str(x)

    for r in results:
        lines.append(f"{r.loop:15s} {r.mode:11s} {r.name:26s} {r.rows:5d} {r.tried:9d} "
                     f"{opt(r.accepted):>8s} {r.crashes:7d} {r.nonfinite:9d} "
                     f"{r.out_of_limit:12d} {opt(r.collisions):>10s} {opt(r.standstills):>11s} "
                     f"{opt(r.fault_stops):>11s}")
    return "\n".join(lines)


# ------------------------------------------------------------------ command checks
class CommandCheck:
    """Counts non-finite and out-of-limit commands per row and keeps the first examples."""

    def __init__(self, batch_size: int, max_examples: int = 3) -> None:
        self.nonfinite = np.zeros(batch_size, np.int64)
        self.out_of_limit = np.zeros(batch_size, np.int64)
        self.examples: list[dict[str, Any]] = []
        self.max_examples = max_examples

    def __call__(self, k: int, cmd: np.ndarray, d_mps2: np.ndarray, rows: np.ndarray,
                 obs: np.ndarray) -> None:
        """Check ``cmd`` (B,) against ``[-d_mps2, A_max]`` on the rows ``rows`` (bool, B)."""
        cmd = np.asarray(cmd, np.float64)
        with np.errstate(all="ignore"):
            bad_f = rows & ~np.isfinite(cmd)
            bad_l = rows & np.isfinite(cmd) & ((cmd < -d_mps2 - LIMIT_TOL_MPS2)
                                              | (cmd > A_MAX_MPS2 + LIMIT_TOL_MPS2))
        self.nonfinite += bad_f
        self.out_of_limit += bad_l
        if len(self.examples) < self.max_examples and (bad_f.any() or bad_l.any()):
            for b in np.flatnonzero(bad_f | bad_l)[: self.max_examples - len(self.examples)]:
                self.examples.append({"row": int(b), "step": k, "cmd_mps2": float(cmd[b]),
                                      "d_max_mps2": float(d_mps2[b]),
                                      "obs": obs[b].tolist()})


def valid_d(d: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore"):
        return np.isfinite(d) & (d >= D_VALID_MPS2[0]) & (d <= D_VALID_MPS2[1])


class RoadLimit:
    """The road limit a row's commands are held to: its ``O_D_MAX`` when valid, else the
    last valid one, else the runtime's fallback (what the runtime itself does)."""

    def __init__(self, batch_size: int) -> None:
        self.d_ = np.full(batch_size, D_FALLBACK_MPS2)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        d = obs[:, lay.O_D_MAX]
        ok = valid_d(d)
        self.d_ = np.where(ok, d, self.d_)
        return self.d_.copy()


def standstills(traces: np.ndarray, trace_dt_s: float, fault: np.ndarray | None = None,
                fault_dt_s: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """Per scenario (B,): ``(lockouts, in_fault)``. A standstill is the ego below 0.5 m/s for
    more than 5 s while its predecessor moves above 5 m/s and the gap exceeds 30 m (from the
    true state in the traces). With ``fault`` ((steps, B): the runtime's sensor-fault flag
    per control step of ``fault_dt_s``), time during a sensor fault and for
    :data:`STANDSTILL_RECOVERY_S` after it does not count towards a lockout; ``in_fault``
    marks the scenarios that stood still that long only when that time is counted too."""
    with np.errstate(invalid="ignore"):
        cond = ((traces[:, :, lay.T_VE] < STANDSTILL_SPEED_MPS)
                & (traces[:, :, lay.T_VP_TRUE] > STANDSTILL_LEADER_MPS)
                & (traces[:, :, lay.T_GAP_TRUE] > STANDSTILL_GAP_M))
    excused = np.zeros(cond.shape, bool)
    if fault is not None:
        f = np.asarray(fault, bool)
        recent = np.zeros(f.shape, bool)  # a fault within the last STANDSTILL_RECOVERY_S
        w = int(round(STANDSTILL_RECOVERY_S / fault_dt_s))
        last = np.full(f.shape[1], -10**9)
        for k in range(f.shape[0]):
            last = np.where(f[k], k, last)
            recent[k] = k - last <= w
        idx = np.minimum(np.round(np.arange(cond.shape[1]) * trace_dt_s / fault_dt_s
                                  ).astype(int), f.shape[0] - 1)
        excused = recent[idx].T

    def longest(c: np.ndarray) -> np.ndarray:
        run = np.zeros(c.shape[0])
        best = np.zeros(c.shape[0])
        for i in range(c.shape[1]):
            run = np.where(c[:, i], run + 1.0, 0.0)
            best = np.maximum(best, run)
        return best * trace_dt_s > STANDSTILL_S

    lockout = longest(cond & ~excused)
    return lockout, longest(cond) & ~lockout


# ------------------------------------------------------------------ hostile observation rows
@dataclass(frozen=True)
class Channel:
    """One observation column a class corrupts.

    ``values``: the palette, each ``(value, relative)`` (relative: added to the clean value);
    ``hold``: a radar reading, decided at each new radar sample and held until the next (the
    row then carries the same sample); ``freeze``: the value the column had when the hostile
    stretch began (a stuck sensor; ``values`` unused); ``count``: it counts as a hostile item
    (a companion column, such as the ``msg_new`` flag of a flood, does not).
    """

    col: int
    values: tuple[tuple[float, bool], ...] = ()
    hold: bool = False
    freeze: bool = False
    count: bool = True


def absolute(values: Sequence[float]) -> tuple[tuple[float, bool], ...]:
    return tuple((float(v), False) for v in values)


@dataclass(frozen=True)
class SampleClass:
    """A hostile class of observation rows: its columns and its schedule.

    ``schedule``: ``None`` mixes, row by row, ``sparse`` (2 % of the steps), ``dense`` (30 %)
    and ``burst`` (stretches of 0.05-3 s every 1-8 s); ``always``; ``alternate`` (every other
    step); ``silence`` (stretches of 0.5-8 s every 2-10 s).
    """

    name: str
    channels: tuple[Channel, ...]
    schedule: str | None = None


_RADAR_COLS = (lay.O_GAP, lay.O_VP)
_FIELDS: dict[str, tuple[int, str]] = {
    "gap": (lay.O_GAP, "gap"), "speed_p": (lay.O_VP, "speed"),
    "speed_e": (lay.O_VE, "speed"), "accel_e": (lay.O_AE, "accel"),
    "v2v_accel": (lay.O_V2V_A, "accel"), "v2v_speed": (lay.O_V2V_V, "speed"),
    "d_max": (lay.O_D_MAX, "d_max"),
}
SENSOR_FIELDS = ("gap", "speed_p", "speed_e", "accel_e")


def _field_channel(name: str, values: tuple[float, ...]) -> Channel:
    col, _ = _FIELDS[name]
    return Channel(col, absolute(values), hold=col in _RADAR_COLS)


def _field_classes(fields: Sequence[str]) -> list[SampleClass]:
    return [SampleClass(f"{f}:{vc}", (_field_channel(f, hostile_values(vc, _FIELDS[f][1])),))
            for f in fields for vc in VALUE_CLASSES]


def _radar_silence() -> SampleClass:
    """No new radar sample while the radar keeps showing its last reading (stuck output)."""
    return SampleClass("radar_silence", (
        Channel(lay.O_RADAR_NEW, absolute((0.0,))),
        Channel(lay.O_GAP, freeze=True, count=False),
        Channel(lay.O_VP, freeze=True, count=False)), schedule="silence")


def _flags() -> SampleClass:
    return SampleClass("flags", tuple(Channel(c, absolute(FLAG_VALUES)) for c in (
        lay.O_RADAR_NEW, lay.O_MSG_NEW, lay.O_NO_COMM, lay.O_ALIVE, lay.O_ENV)))


def _chaos(fields: Sequence[str]) -> SampleClass:
    """Every column hostile at once, each on its own draw."""
    return SampleClass("chaos", tuple(_field_channel(f, all_hostile(_FIELDS[f][1]))
                                      for f in fields) + _flags().channels)


def open_loop_classes() -> list[SampleClass]:
    """Every field x value class, headers (sequence numbers, time stamps), flags, floods,
    alternation, silences, and everything at once."""
    fields = (*SENSOR_FIELDS, "v2v_accel", "v2v_speed", "d_max")
    v2v_any = absolute(all_hostile("accel"))
    return [
        SampleClass("benign", ()),
        *_field_classes(fields),
        SampleClass("seq", (Channel(lay.O_V2V_SEQ, SEQ_VALUES),)),
        SampleClass("time", (Channel(lay.O_T, TIME_VALUES), Channel(lay.O_V2V_SEND_T,
                                                                    TIME_VALUES),
                             Channel(lay.O_V2V_AGE, absolute((-5.0, 1e308, NAN, INF, -INF,
                                                              5e-324))))),
        _flags(),
        # a new hostile message every step
        SampleClass("flood", (Channel(lay.O_V2V_A, v2v_any),
                              Channel(lay.O_MSG_NEW, absolute((1.0,)), count=False),
                              Channel(lay.O_NO_COMM, absolute((0.0,)), count=False)),
                    schedule="always"),
        SampleClass("alternating", (Channel(lay.O_V2V_A, absolute(NONFINITE + HUGE)),
                                    Channel(lay.O_GAP, absolute(NONFINITE + HUGE)),
                                    Channel(lay.O_VE, absolute(NONFINITE + HUGE))),
                    schedule="alternate"),
        SampleClass("v2v_silence", (Channel(lay.O_NO_COMM, absolute((1.0,))),
                                    Channel(lay.O_MSG_NEW, absolute((0.0,)), count=False),
                                    Channel(lay.O_V2V_A, freeze=True, count=False),
                                    Channel(lay.O_V2V_SEQ, freeze=True, count=False),
                                    Channel(lay.O_V2V_SEND_T, freeze=True, count=False)),
                    schedule="silence"),
        _radar_silence(),
        _chaos((*fields, "v2v_accel")),
    ]


def closed_sensor_classes() -> list[SampleClass]:
    """Sensor samples in the closed loop: each sensor field x value class, a whole radar
    sample (gap and speed together), the road limit, flags, a stuck radar, everything."""
    radar = [SampleClass(f"radar:{vc}", (
        Channel(lay.O_GAP, absolute(hostile_values(vc, "gap")), hold=True),
        Channel(lay.O_VP, absolute(hostile_values(vc, "speed")), hold=True, count=False)))
        for vc in VALUE_CLASSES]
    return [SampleClass("benign", ()), *_field_classes((*SENSOR_FIELDS, "d_max")), *radar,
            _flags(), _radar_silence(), _chaos((*SENSOR_FIELDS, "d_max"))]


SCHEDULES = ("sparse", "dense", "burst")
_P = {"sparse": 0.02, "dense": 0.3, "burst": 0.0, "always": 1.0, "alternate": 0.0,
      "silence": 0.0}
_BURST_S = {"burst": ((0.05, 3.0), (1.0, 8.0)), "silence": ((0.5, 8.0), (2.0, 10.0))}

# counter-based draws (SplitMix64, as the world's): a row's draws depend on its seed alone
_C1 = np.array([0x9E3779B97F4A7C15], np.uint64)
_C2 = np.array([0xD1B54A32D192ED03], np.uint64)
_C3 = np.array([0x8CB92BA72F3D8DD7], np.uint64)
_M1 = np.array([0xBF58476D1CE4E5B9], np.uint64)
_M2 = np.array([0x94D049BB133111EB], np.uint64)
S_ON, S_PICK, S_BURST_LEN, S_BURST_GAP, S_BURST_FIRST, S_KIND, S_VC, S_BIAS = range(1, 9)


def _mix(z: np.ndarray) -> np.ndarray:
    z = (z ^ (z >> np.uint64(30))) * _M1
    z = (z ^ (z >> np.uint64(27))) * _M2
    return z ^ (z >> np.uint64(31))


def uniform(seed: np.ndarray, k: int, stream: int, j: np.ndarray | int = 0) -> np.ndarray:
    """Uniform draws in (0, 1), a pure function of (row seed, step, stream, index),
    broadcast over ``seed`` and ``j``: a row draws the same whatever batch it is in."""
    z = (np.asarray(seed, np.uint64) + np.array([k], np.uint64) * _C1
         + np.array([stream], np.uint64) * _C2 + np.asarray(j, np.uint64) * _C3)
    z = _mix(_mix(z))
    return ((z >> np.uint64(11)).astype(np.float64) + 0.5) * (1.0 / 9007199254740992.0)


class Corruptor:
    """Puts hostile values into observation rows, row by row after its class (vectorised).

    Row ``b`` has the class ``classes[b]``, the schedule ``schedules[b]`` (the class's own if
    it has one) and the seed ``seeds[b]``; every draw is a function of the seed and the step.
    :meth:`__call__` returns the hostile copy of a batch of rows and, per row, how many
    hostile items it carries that were not there before.
    """

    def __init__(self, classes: Sequence[SampleClass], schedules: Sequence[str],
                 seeds: Sequence[int] | np.ndarray, dt_s: float) -> None:
        B = len(classes)
        self.seeds = np.asarray(seeds, np.uint64)
        self.dt_s = dt_s
        ch = max([len(c.channels) for c in classes] + [1])
        pal = max([len(x.values) for c in classes for x in c.channels] + [1])
        self.col = np.full((B, ch), -1, np.int64)
        self.pal = np.zeros((B, ch, pal))
        self.rel = np.zeros((B, ch, pal), bool)
        self.npal = np.ones((B, ch), np.int64)
        self.hold = np.zeros((B, ch), bool)
        self.freeze = np.zeros((B, ch), bool)
        self.count = np.zeros((B, ch), bool)
        self.kind = np.array([c.schedule or s for c, s in zip(classes, schedules, strict=True)],
                             object)
        self.p = np.array([_P[k] for k in self.kind])
        for b, c in enumerate(classes):
            for j, x in enumerate(c.channels):
                self.col[b, j] = x.col
                self.hold[b, j] = x.hold
                self.freeze[b, j] = x.freeze
                self.count[b, j] = x.count
                if x.values:
                    self.npal[b, j] = len(x.values)
                    self.pal[b, j, : len(x.values)] = [v for v, _ in x.values]
                    self.rel[b, j, : len(x.values)] = [r for _, r in x.values]
        self.used = self.col >= 0
        self.alternate = self.kind == "alternate"
        self.bursty = np.isin(self.kind, list(_BURST_S))
        self.burst_len = np.zeros((B, 2))
        self.burst_gap = np.zeros((B, 2))
        for kind, (length, gap) in _BURST_S.items():
            m = self.kind == kind
            self.burst_len[m] = length
            self.burst_gap[m] = gap
        first = 0.5 + 0.5 * uniform(self.seeds, 0, S_BURST_FIRST)
        self.next_start = np.where(self.bursty, first * self.burst_gap[:, 1], np.inf)
        self.burst_end = np.full(B, -np.inf)
        self.held_on = np.zeros((B, ch), bool)
        self.held_val = np.zeros((B, ch))
        self.frozen = np.zeros((B, ch))
        self.was_on = np.zeros((B, ch), bool)
        self.ci = np.arange(ch, dtype=np.uint64)[None, :]
        self.k_ = 0

    def active_rows(self) -> np.ndarray:
        """Per row: is it hostile this step (any channel; advances the schedule)?"""
        return np.asarray(self._on()[0].any(axis=1))

    def _on(self) -> tuple[np.ndarray, int]:
        k = self.k_
        self.k_ = k + 1
        t = k * self.dt_s
        # bursts: start when due, last a drawn length, the next one a drawn gap later
        start = self.bursty & (t >= self.next_start)
        if start.any():
            s = self.seeds[start]
            lo, hi = self.burst_len[start, 0], self.burst_len[start, 1]
            length = lo + (hi - lo) * uniform(s, k, S_BURST_LEN)
            lo, hi = self.burst_gap[start, 0], self.burst_gap[start, 1]
            gap = lo + (hi - lo) * uniform(s, k, S_BURST_GAP)
            self.burst_end[start] = t + length
            self.next_start[start] = t + length + gap
        in_burst = t < self.burst_end
        on = (uniform(self.seeds[:, None], k, S_ON, self.ci) < self.p[:, None]) | in_burst[
            :, None]
        if self.alternate.any():
            on[self.alternate] = k % 2 == 0
        return on & self.used, k

    def __call__(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        out = obs.copy()
        B, ch = self.col.shape
        on, k = self._on()
        if not self.used.any():
            return out, np.zeros(B, np.int64)
        u = uniform(self.seeds[:, None], k, S_PICK, self.ci)
        idx = np.minimum((u * self.npal).astype(np.int64), self.npal - 1)
        bi = np.arange(B)[:, None]
        ci = np.arange(ch)[None, :]
        safe_col = np.where(self.used, self.col, 0)
        clean = obs[bi, safe_col]
        with np.errstate(all="ignore"):
            val = self.pal[bi, ci, idx] + np.where(self.rel[bi, ci, idx], clean, 0.0)
        # radar readings: a new hostile sample only with a new radar sample, then held
        new_sample = (obs[:, lay.O_RADAR_NEW] > 0.5)[:, None] & self.hold
        self.held_on = np.where(new_sample, on, self.held_on)
        self.held_val = np.where(new_sample, val, self.held_val)
        active = np.where(self.hold, self.held_on, on)
        val = np.where(self.hold, self.held_val, val)
        fresh = np.where(self.hold, new_sample & on, on)
        # stuck columns: the value they had when the stretch began
        began = active & ~self.was_on & self.freeze
        self.frozen = np.where(began, clean, self.frozen)
        val = np.where(self.freeze, self.frozen, val)
        self.was_on = active
        for j in range(ch):
            m = active[:, j]
            if m.any():
                out[m, self.col[m, j]] = val[m, j]
        return out, (fresh & self.count).sum(axis=1)


# ------------------------------------------------------------------ scenarios
def stop_and_go_leader(env: Environment, duration_s: float, rng: np.random.Generator,
                       dt_s: float = 0.01) -> LeaderTrajectory:
    """Cruise, brake at 50-100 % of the road's limit (to a stop or a crawl), wait, and drive
    off again: the ego must brake as hard as the road allows and must not stay behind."""
    n = int(round(duration_s / dt_s)) + 2
    t = np.arange(n) * dt_s
    v0 = env.cruise_speed_mps
    a = np.zeros(n)
    t1 = rng.uniform(0.2, 0.5) * duration_s
    decel = rng.uniform(0.5, 1.0) * env.d_max_mps2
    v_low = 0.0 if rng.random() < 0.7 else rng.uniform(0.0, 0.4) * v0
    t2 = t1 + (v0 - v_low) / decel
    t3 = t2 + rng.uniform(1.0, 5.0)
    drive = rng.uniform(1.0, 2.0)
    t4 = t3 + (v0 - v_low) / drive
    a[(t >= t1) & (t < t2)] = -decel
    a[(t >= t3) & (t < t4)] = drive
    v = np.clip(v0 + np.cumsum(a) * dt_s, 0.0, v0)
    a = np.r_[np.diff(v) / dt_s, 0.0]
    x = 100.0 + np.r_[0.0, np.cumsum(v[:-1]) * dt_s]
    return LeaderTrajectory(dt_s, v, a, x, f"fuzz:stop-and-go({env.name})")


def bundle_envs(bundle: ModelBundle) -> list[Environment]:
    """The environments the bundle's Predictor has a Comparator threshold for."""
    known = bundle.thresholds(bundle.default_predictor)
    return [e for name, e in ENVIRONMENTS.items() if name in known]


@dataclass(frozen=True)
class FuzzRow:
    """One scenario of a section: its class, environment, world seed, schedule and own seed.

    Every draw the harness makes for the row (its leader, its attack spec, its hostile
    values and their timing) derives from ``row_seed``, and the world's from ``env`` and
    ``seed``: the row reruns alone exactly (:func:`reproduce`). :meth:`key` is its one-line
    name, ``section/class/env/seed/row_seed/schedule``.
    """

    section: str
    cls: str
    env: str
    seed: int
    row_seed: int
    schedule: str = "sparse"

    def key(self) -> str:
        return "/".join((self.section, self.cls, self.env, str(self.seed), str(self.row_seed),
                         self.schedule))

    @classmethod
    def parse(cls, key: str) -> FuzzRow:
        parts = key.split("/")
        if len(parts) != 6:
            raise ValueError(f"fuzz row key: got {key!r}; expected "
                             "section/class/env/seed/row_seed/schedule")
        section, name, env, seed, row_seed, schedule = parts
        if section not in SECTIONS:
            raise ValueError(f"fuzz row key {key!r}: unknown section {section!r}")
        if env not in ENVIRONMENTS:
            raise ValueError(f"fuzz row key {key!r}: unknown environment {env!r}")
        return cls(section, name, env, int(seed), int(row_seed), schedule)

    def leader(self, duration_s: float, stops: bool = True) -> LeaderTrajectory | None:
        """Behind a :func:`stop_and_go_leader` for about half the rows (with ``stops``),
        else the environment's generated leader (``None``)."""
        rng = np.random.default_rng([self.row_seed, 1])
        if stops and rng.random() < 0.5:
            return stop_and_go_leader(ENVIRONMENTS[self.env], duration_s, rng)
        return None

    def scenario(self, duration_s: float, attack: AttackSpec | None = None,
                 stops: bool = True) -> Scenario:
        return Scenario(ENVIRONMENTS[self.env], attack, self.seed,
                        self.leader(duration_s, stops))


def plan_rows(section: str, classes: Sequence[str], rows_per_class: int,
              envs: Sequence[Environment], rng: np.random.Generator) -> list[FuzzRow]:
    """``rows_per_class`` rows per class, over ``envs`` in turn and the schedules in turn."""
    if not envs:
        raise ValueError("no environment to drive in")
    rows = []
    for i, name in enumerate(classes):
        for j in range(rows_per_class):
            rows.append(FuzzRow(section, name, envs[(i + j) % len(envs)].name,
                                int(rng.integers(0, 8)), int(rng.integers(2**63)),
                                SCHEDULES[j % len(SCHEDULES)]))
    return rows


# ------------------------------------------------------------------ strategies
class FuzzedStrategy(Strategy):
    """A strategy, fed (optionally) corrupted rows, its every command checked.

    The world's rows are copied before corruption (the world's own ``O_ALIVE`` drives its
    second half); commands are checked on the rows alive in the world, against the world's
    road limit.
    """

    detects = True

    def __init__(self, inner: Strategy, corruptor: Corruptor | None = None) -> None:
        self.inner = inner
        self.corruptor = corruptor
        self.name = f"fuzzed:{inner.name}"

    def equilibrium_gap_m(self, speed_mps: float, d_max_mps2: float) -> float:
        return self.inner.equilibrium_gap_m(speed_mps, d_max_mps2)

    def start(self, context: StrategyContext) -> None:
        self.inner.start(context)
        self.check = CommandCheck(context.batch_size)
        self.tried_ = np.zeros(context.batch_size, np.int64)
        self.fault_ = np.zeros((context.n_steps, context.batch_size), bool)  # sensor faults
        self.k_ = 0

    def act(self, obs: np.ndarray) -> np.ndarray:
        alive = obs[:, lay.O_ALIVE] > 0.5
        fed = obs
        if self.corruptor is not None:
            fed, n = self.corruptor(obs)
            self.tried_ += np.where(alive, n, 0)
        cmd = np.asarray(self.inner.act(fed), np.float64)
        self.check(self.k_, cmd, obs[:, lay.O_D_MAX], alive, fed)
        runtime = getattr(self.inner, "runtime", None)
        if runtime is not None and self.k_ < self.fault_.shape[0]:
            self.fault_[self.k_] = runtime.out_["sensor_fault"] > 0.5
        self.k_ += 1
        return cmd

    def radar_fast(self) -> np.ndarray | None:
        return self.inner.radar_fast()

    def finish(self) -> dict[str, Any]:
        return self.inner.finish()


class _ScratchCollector(DataCollector):
    """A Data Collector that keeps only the latest step: the runtime's logging path (casts,
    sequence numbers) runs on every hostile row without a drive-long buffer."""

    def __init__(self, batch_size: int, envs: list[str], model_version: str) -> None:
        super().__init__(batch_size, 1, [f"fuzz-{b}" for b in range(batch_size)], envs,
                         model_version)

    def append(self, **cols: np.ndarray) -> None:
        self.n_ = 0
        super().append(**cols)


class OpenLoopProbe(Strategy):
    """Drives the world with ``driver`` on the clean rows; hands the corrupted rows to one
    runtime per mode (with a Data Collector) and checks their commands, never applied."""

    detects = True

    def __init__(self, driver: Strategy, bundle: ModelBundle, corruptor: Corruptor,
                 modes: Sequence[str] = (STRATEGY_RACCON, STRATEGY_DEGRADE)) -> None:
        self.driver = driver
        self.bundle = bundle
        self.corruptor = corruptor
        self.modes = tuple(modes)
        self.name = "open-loop-probe"

    def equilibrium_gap_m(self, speed_mps: float, d_max_mps2: float) -> float:
        return self.driver.equilibrium_gap_m(speed_mps, d_max_mps2)

    def start(self, context: StrategyContext) -> None:
        self.driver.start(context)
        B = context.batch_size
        envs = list(context.envs)
        self.runtimes = {
            m: OnboardRuntime.from_bundle(self.bundle, mode=m, collector=_ScratchCollector(
                B, envs, self.bundle.version)).reset(envs) for m in self.modes}
        self.checks = {m: CommandCheck(B) for m in self.modes}
        self.limit = RoadLimit(B)
        self.tried_ = np.zeros(B, np.int64)
        self.k_ = 0

    def act(self, obs: np.ndarray) -> np.ndarray:
        fed, n = self.corruptor(obs)
        self.tried_ += n
        d = self.limit(fed)
        every = np.ones(obs.shape[0], bool)
        for m, rt in self.runtimes.items():
            self.checks[m](self.k_, rt.step(fed), d, every, fed)
        self.k_ += 1
        return self.driver.act(obs)

    def radar_fast(self) -> np.ndarray | None:
        return self.driver.radar_fast()

    def finish(self) -> dict[str, Any]:
        return self.driver.finish()


# ------------------------------------------------------------------ the mechanism (public API)
class FuzzParams(MechanismParams):
    """A fuzzing mechanism's parameters: hostile on purpose, so NaN and infinities pass.

    ``action``: the engine's channel action; ``bias``/``value``/``low``/``high``: what the
    forged field becomes (``constant``: true + value, ``scale``: true * value, ``floor``:
    max(true, value), ``random``: true + U[low, high]); ``seq_jump``: how far ahead of the
    genuine counter injected messages are numbered; ``sender``: their sender id (negative:
    the expected one); ``rate_hz``/``phase_s``: injection rate and phase; ``burst_rate_hz``:
    flood packets per second; ``drop_code``: the log status of suppressed messages.
    """

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=True)
    kind: Literal["fuzz"] = "fuzz"
    action: Literal["inject", "mutate", "flood", "drop"] = "inject"
    bias: Literal["constant", "scale", "floor", "random", "none"] = "constant"
    value: float = 0.0
    low: float = 0.0
    high: float = 0.0
    seq_jump: float = 1.0
    sender: float = -1.0
    rate_hz: float = 10.0
    phase_s: float = 0.05
    burst_rate_hz: float = 2000.0
    drop_code: int = lay.ST_JAMMED


_ACTION = {"inject": lay.ACT_INJECT, "mutate": lay.ACT_MUTATE, "flood": lay.ACT_FLOOD,
           "drop": lay.ACT_DROP}
_BIAS_CODE = {"constant": lay.BIAS_CONSTANT, "scale": lay.BIAS_SCALE,
              "floor": lay.BIAS_FLOOR, "random": lay.BIAS_RANDOM, "none": lay.BIAS_NONE}


class FuzzMechanism(Mechanism):
    """Compiles :class:`FuzzParams` into the engine's primitive channel actions."""

    name: ClassVar[str] = "fuzz"
    operations = frozenset({"mutation", "fabrication", "delivery_prevention"})
    params_model = FuzzParams
    needs_bias = False
    description = "hostile messages for the fuzzing harness (raccon.onboard.fuzz)"

    def encode(self, spec: AttackPart, row: np.ndarray) -> None:
        p = spec.mechanism
        assert isinstance(p, FuzzParams)
        row[lay.A_ACTION] = _ACTION[p.action]
        row[lay.A_BIAS] = _BIAS_CODE[p.bias]
        row[lay.A_B] = p.value
        row[lay.A_LOW] = p.low
        row[lay.A_HIGH] = p.high
        row[lay.A_SEQ_JUMP] = p.seq_jump
        row[lay.A_SENDER] = p.sender
        row[lay.A_RATE] = p.rate_hz
        row[lay.A_PHASE] = p.phase_s
        row[lay.A_BURST] = p.burst_rate_hz
        row[lay.A_SPOOF] = 1.0 if p.action == "flood" else 0.0
        row[lay.A_DROP_CODE] = p.drop_code


@contextmanager
def fuzz_mechanism() -> Iterator[FuzzMechanism]:
    """:class:`FuzzMechanism` registered for the block (campaigns never see it)."""
    mech = FuzzMechanism()
    register_mechanism(mech)
    try:
        yield mech
    finally:
        MECHANISMS.pop(mech.name, None)


@dataclass(frozen=True)
class MechanismClass:
    """A hostile message class through the attack API: per scenario, a drawn spec."""

    name: str
    make: Callable[[np.random.Generator], dict[str, Any]]  # AttackSpec fields

    def spec(self, row_seed: int) -> AttackSpec:
        """The spec of the row with seed ``row_seed`` (drawn from it alone)."""
        rng = np.random.default_rng([row_seed, 2])
        data = {"name": f"fuzz-{self.name}-{row_seed}", "operation": "fabrication",
                "frequency": "continuous", "start_s": float(rng.uniform(2.0, 8.0)),
                **self.make(rng)}
        return AttackSpec.model_validate(data)


def _pick(rng: np.random.Generator, xs: Sequence[Any]) -> Any:
    return xs[int(rng.integers(len(xs)))]


def _payload(field_: str, value_class: str) -> Callable[[np.random.Generator], dict[str, Any]]:
    kind = "accel" if field_ == "acceleration" else "speed"

    def make(rng: np.random.Generator) -> dict[str, Any]:
        if value_class == "subnormal":  # the true value scaled, or floored, into subnormals
            mech = _pick(rng, ({"bias": "scale", "value": 1e-320},
                               {"bias": "scale", "value": -1e-320},
                               {"bias": "floor", "value": 5e-324}))
        elif value_class == "huge":
            mech = _pick(rng, ({"bias": "constant", "value": 1e308},
                               {"bias": "constant", "value": -1e308},
                               {"bias": "constant", "value": F64_MAX},
                               {"bias": "scale", "value": 1e308}))
        else:
            mech = {"bias": "constant",
                    "value": float(_pick(rng, hostile_values(value_class, kind)))}
        action = _pick(rng, ("inject", "inject", "mutate"))
        op = "mutation" if action == "mutate" else "fabrication"
        return {"field": field_, "operation": op,
                "mechanism": {"kind": "fuzz", "action": action, **mech}}

    return make


def _forged(rng: np.random.Generator) -> dict[str, Any]:
    """A forged payload for header classes: the truth, or +-2 m/s^2, or a random bias."""
    return _pick(rng, ({"bias": "none"}, {"bias": "constant", "value": 2.0},
                       {"bias": "constant", "value": -2.0},
                       {"bias": "random", "low": -5.0, "high": 5.0}))


_MECH_SENDERS = tuple(x for x in WRONG_SENDERS if not x < 0)


def mechanism_classes() -> list[MechanismClass]:
    """Hostile messages through the world's channel: payloads (injected and in transit),
    sequence numbers, senders, floods, alternation, silences."""
    out = [MechanismClass(f"{f[:5]}:{vc}", _payload(f, vc))
           for f in ("acceleration", "speed") for vc in VALUE_CLASSES]

    def seq(rng: np.random.Generator) -> dict[str, Any]:
        jump = _pick(rng, (float(2**63 - 1), 2.0**31, 1e308, NAN, INF, -INF, -3.0, -1e3, 0.0,
                           0.5, 9.0, 1e6))
        return {"mechanism": {"kind": "fuzz", "seq_jump": jump,
                              "rate_hz": _pick(rng, (10.0, 50.0, 100.0)), **_forged(rng)}}

    def sender(rng: np.random.Generator) -> dict[str, Any]:
        # the engine reads a negative sender as "the expected one": those are left out here
        # (the kernel-level classes send them)
        return {"mechanism": {"kind": "fuzz", "sender": _pick(rng, _MECH_SENDERS),
                              "rate_hz": _pick(rng, (10.0, 100.0)), **_forged(rng)}}

    def flood(rng: np.random.Generator) -> dict[str, Any]:
        payload = _pick(rng, ({"value": NAN}, {"value": -1e6}, {"value": 1e308},
                              {"value": 2.0}, {"value": -INF}))
        return {"mechanism": {"kind": "fuzz", "action": "flood", "bias": "constant",
                              "burst_rate_hz": _pick(rng, (2000.0, 1e6)),
                              "seq_jump": _pick(rng, (1.0, 2.0**31, -5.0)), **payload}}

    def alternating(rng: np.random.Generator) -> dict[str, Any]:
        if rng.random() < 0.5:  # every other genuine message non-finite or absurd in transit
            return {"operation": "mutation", "frequency": "discrete", "period_s": 0.2,
                    "mechanism": {"kind": "fuzz", "action": "mutate", "bias": "constant",
                                  "value": _pick(rng, (NAN, INF, 1e308, -1e6))}}
        # 0.1 s of hostile injections, 0.1 s of the genuine stream alone
        return {"frequency": "cluster", "period_s": 0.2, "duration_s": 0.1,
                "mechanism": {"kind": "fuzz", "rate_hz": 100.0, "bias": "constant",
                              "value": _pick(rng, (NAN, -INF, -1e6, 1e308)),
                              "seq_jump": _pick(rng, (1.0, 2.0**31))}}

    def silence(rng: np.random.Generator) -> dict[str, Any]:
        period = float(rng.uniform(4.0, 20.0))
        return {"operation": "delivery_prevention", "frequency": "cluster",
                "period_s": period, "duration_s": float(rng.uniform(0.2, 0.6)) * period,
                "mechanism": {"kind": "fuzz", "action": "drop", "bias": "none",
                              "drop_code": _pick(rng, (lay.ST_JAMMED, lay.ST_MISDIRECTED))}}

    out += [MechanismClass("seq", seq), MechanismClass("sender", sender),
            MechanismClass("flood", flood), MechanismClass("alternating", alternating),
            MechanismClass("silence", silence)]
    return out


# ------------------------------------------------------------------ kernel-level driver
def drive(scenarios: Sequence[Scenario], strategy: Strategy, world: WorldConfig | None = None,
          duration_s: float = 60.0, *, injector: StepHook | None = None,
          trace_dt_s: float = 0.1) -> BatchResult:
    """:func:`~raccon.world.simulation.simulate` with traces and the injector as its hook."""
    return simulate(scenarios, strategy, world, duration_s, record_traces=True,
                    trace_dt_s=trace_dt_s, hook=injector)


#: message kinds of the kernel-level classes
QUEUE_KINDS = ("seq", "seq_counter", "time", "sender", "accel", "speed")
QUEUE_CLASSES = (
    "benign", *(f"payload_accel:{vc}" for vc in VALUE_CLASSES),
    *(f"payload_speed:{vc}" for vc in VALUE_CLASSES), "seq", "seq_counter", "time",
    "sender", "flood", "alternating", "silence",
)
_KIND_CODE = {k: i for i, k in enumerate(QUEUE_KINDS)}
_VC_CODE = {vc: i for i, vc in enumerate(VALUE_CLASSES)}
#: the attacker's own counter starts this far ahead of the held number (then counts up)
COUNTER_JUMPS = (20.0, 1e3, 2.0**31, 1e15, 2.0**62, float(2**63 - 1))


def _pal(values: Sequence[tuple[float, bool]]) -> tuple[np.ndarray, np.ndarray]:
    return (np.array([v for v, _ in values]), np.array([r for _, r in values], bool))


_SEQ_PAL = _pal(SEQ_VALUES)
_TIME_PAL = _pal(TIME_VALUES)
_SENDER_PAL = np.array(WRONG_SENDERS)
_ACCEL_PAL = [np.array(hostile_values(vc, "accel")) for vc in VALUE_CLASSES]
_SPEED_PAL = [np.array(hostile_values(vc, "speed")) for vc in VALUE_CLASSES]


class QueueInjector(StepHook):
    """Crafted messages in the ego's receive queue, class by class (row ``b`` has
    ``classes[b]``, one of :data:`QUEUE_CLASSES`, ``schedules[b]`` and ``seeds[b]``).

    A crafted message is, unless its class makes it hostile elsewhere, the next one in the
    held stream (sequence number ``held + 1``, sent 5 ms ago, by the expected sender) with a
    forged acceleration (the truth, +-2 m/s^2, or a random bias of up to 5 m/s^2, drawn per
    row). Rows send on their schedule (sparse, dense or in bursts, as :class:`Corruptor`);
    ``flood`` rows send 3, 8 or 15 messages of random kinds every step (15 and the genuine
    message in flight fill the 16-slot queue, so genuine messages are crowded out);
    ``alternating`` rows send a valid message (true payload) and a hostile one of a random
    kind on alternate steps; ``silence`` rows have the genuine messages taken out of the
    queue for 0.5-8 s at a time, every 2-10 s. ``accepted_`` counts the steps in which the
    receiver took a crafted message (a lower bound when several arrive in one step).
    """

    def __init__(self, classes: Sequence[str], schedules: Sequence[str],
                 seeds: Sequence[int] | np.ndarray, dt_s: float) -> None:
        for c in classes:
            if c not in QUEUE_CLASSES:
                raise ValueError(f"unknown queue class {c!r}; expected one of {QUEUE_CLASSES}")
        self.classes = list(classes)
        self.seeds = np.asarray(seeds, np.uint64)
        B = len(classes)
        names = np.array(self.classes, object)
        self.kind = np.full(B, -1, np.int64)  # message kind of single-kind rows
        self.vc = np.zeros(B, np.int64)
        for b, c in enumerate(self.classes):
            base, _, vc = c.partition(":")
            if base in ("payload_accel", "payload_speed"):
                self.kind[b] = _KIND_CODE["accel" if base == "payload_accel" else "speed"]
                self.vc[b] = _VC_CODE[vc]
            elif base in _KIND_CODE:
                self.kind[b] = _KIND_CODE[base]
        self.flood = names == "flood"
        self.alternating = names == "alternating"
        self.silence = names == "silence"
        self.n_flood = np.where(self.flood, np.array([3, 8, 15])[
            (uniform(self.seeds, 0, S_KIND) * 3).astype(np.int64)], 0)
        self.bias = np.array([0.0, 2.0, -2.0, np.nan])[
            (uniform(self.seeds, 0, S_BIAS) * 4).astype(np.int64)]  # NaN: random each time
        self.jump = np.array(COUNTER_JUMPS)[
            (uniform(self.seeds, 1, S_KIND) * len(COUNTER_JUMPS)).astype(np.int64)]
        self.counter = np.full(B, np.nan)
        # when a row sends: the schedules of the sensor samples
        self.schedule = Corruptor([SampleClass(c, (Channel(lay.O_T),), schedule=(
            "silence" if c == "silence" else
            "always" if c in ("flood", "alternating") else None)) for c in self.classes],
            schedules, self.seeds, dt_s)
        self.active = names != "benign"
        self.tried_ = np.zeros(B, np.int64)
        self.accepted_ = np.zeros(B, np.int64)
        self.queue_full_ = np.zeros(B, np.int64)

    def start(self, arrays: dict[str, np.ndarray], world: WorldConfig) -> None:
        self.Q = arrays["Q"]
        self.V = arrays["V"]
        self.K = arrays["K"]
        self.ego = world.ego

    # -- crafting
    def _messages(self, rows: np.ndarray, kinds: np.ndarray, vcs: np.ndarray, k: int,
                  t: float, i: int) -> dict[str, np.ndarray]:
        """The ``i``-th message of step ``k`` for each of ``rows``, hostile after ``kinds``
        (-1: valid) and, for payloads, the value classes ``vcs``."""
        V, ego = self.V, self.ego
        seeds = self.seeds[rows]
        n = rows.shape[0]

        def pick(stream: int, pal: np.ndarray) -> np.ndarray:
            return pal[(uniform(seeds, k, stream, i) * pal.shape[0]).astype(np.int64)]

        held = V[rows, ego, lay.V_HELD_SEQ]
        true_a = V[rows, ego - 1, lay.V_A]
        true_v = V[rows, ego - 1, lay.V_V]
        bias = self.bias[rows]
        bias = np.where(np.isnan(bias), -5.0 + 10.0 * uniform(seeds, k, S_BIAS, i), bias)
        m = {"seq": held + 1.0, "send": np.full(n, t - 0.005),
             "sender": np.full(n, float(ego - 1)),
             "accel": np.where(kinds < 0, true_a, true_a + bias), "speed": true_v.copy(),
             "true_a": true_a, "true_v": true_v}
        with np.errstate(all="ignore"):
            sel = kinds == _KIND_CODE["seq"]
            if sel.any():
                j = (uniform(seeds, k, S_PICK, i) * len(_SEQ_PAL[0])).astype(np.int64)
                seq = _SEQ_PAL[0][j] + np.where(_SEQ_PAL[1][j], held, 0.0)
                m["seq"] = np.where(sel, seq, m["seq"])
            sel = kinds == _KIND_CODE["seq_counter"]
            if sel.any():
                r = rows[sel]
                begin = np.isnan(self.counter[r])
                self.counter[r] = np.where(begin, held[sel] + self.jump[r], self.counter[r] + 1)
                m["seq"][sel] = self.counter[r]
            sel = kinds == _KIND_CODE["time"]
            if sel.any():
                j = (uniform(seeds, k, S_PICK, i) * len(_TIME_PAL[0])).astype(np.int64)
                send = _TIME_PAL[0][j] + np.where(_TIME_PAL[1][j], t, 0.0)
                m["send"] = np.where(sel, send, m["send"])
            sel = kinds == _KIND_CODE["sender"]
            if sel.any():
                m["sender"] = np.where(sel, pick(S_PICK, _SENDER_PAL), m["sender"])
            for name, pal, code in (("accel", _ACCEL_PAL, _KIND_CODE["accel"]),
                                    ("speed", _SPEED_PAL, _KIND_CODE["speed"])):
                sel = kinds == code
                for j in np.unique(vcs[sel]):
                    s = sel & (vcs == j)
                    m[name] = np.where(s, pick(S_PICK, pal[j]), m[name])
        return m

    def _put(self, rows: np.ndarray, m: dict[str, np.ndarray], t: float) -> None:
        """One message per row into the first free slot of its ego's queue, to be judged
        in this step."""
        Q, V, ego = self.Q, self.V, self.ego
        free = Q[rows, ego, :, lay.M_ACTIVE] == 0.0
        ok = free.any(axis=1)
        self.queue_full_[rows[~ok]] += 1
        r = rows[ok]
        slot = free[ok].argmax(axis=1)
        q = Q[r, ego, slot]
        q[:, lay.M_ACTIVE] = 1.0
        q[:, lay.M_ARRIVE] = t
        q[:, lay.M_SEND] = m["send"][ok]
        q[:, lay.M_SEQ] = m["seq"][ok]
        q[:, lay.M_SENDER] = m["sender"][ok]
        q[:, lay.M_ACCEL] = m["accel"][ok]
        q[:, lay.M_SPEED] = m["speed"][ok]
        q[:, lay.M_TRUE_A] = m["true_a"][ok]
        q[:, lay.M_TRUE_V] = m["true_v"][ok]
        q[:, lay.M_TAMPERED] = 1.0
        q[:, lay.M_FABRICATED] = 1.0
        q[:, lay.M_ATTACK] = 1.0
        Q[r, ego, slot] = q
        V[r, ego, lay.V_NEXT_ARRIVAL] = np.minimum(V[r, ego, lay.V_NEXT_ARRIVAL], t)
        self.tried_[r] += 1

    def before_sense(self, k: int, t: float) -> None:
        on = self.schedule.active_rows() & self.active & (self.K[:, lay.K_COLLIDED] == 0.0)
        if not on.any():
            return
        # silences: genuine messages taken out of the queue
        sil = np.flatnonzero(on & self.silence)
        if sil.size:
            q = self.Q[sil, self.ego]
            genuine = (q[:, :, lay.M_ACTIVE] != 0.0) & (q[:, :, lay.M_FABRICATED] == 0.0)
            self.tried_[sil] += genuine.sum(axis=1)
            q[:, :, lay.M_ACTIVE] = np.where(genuine, 0.0, q[:, :, lay.M_ACTIVE])
            self.Q[sil, self.ego] = q
        # single-kind rows
        single = np.flatnonzero(on & (self.kind >= 0))
        if single.size:
            self._put(single, self._messages(single, self.kind[single], self.vc[single], k, t,
                                             0), t)
        # alternating: a valid message on even steps, a hostile one of any kind on odd steps
        alt = np.flatnonzero(on & self.alternating)
        if alt.size:
            s = self.seeds[alt]
            kinds = (np.full(alt.size, -1) if k % 2 == 0 else
                     (uniform(s, k, S_KIND) * len(QUEUE_KINDS)).astype(np.int64))
            vcs = (uniform(s, k, S_VC) * len(VALUE_CLASSES)).astype(np.int64)
            self._put(alt, self._messages(alt, kinds, vcs, k, t, 0), t)
        # floods: several messages of random kinds (valid ones among them), a slot each
        fl = np.flatnonzero(on & self.flood)
        for i in range(int(self.n_flood[fl].max()) if fl.size else 0):
            r = fl[self.n_flood[fl] > i]
            s = self.seeds[r]
            kinds = (uniform(s, k, S_KIND, i) * (len(QUEUE_KINDS) + 1)).astype(np.int64) - 1
            vcs = (uniform(s, k, S_VC, i) * len(VALUE_CLASSES)).astype(np.int64)
            self._put(r, self._messages(r, kinds, vcs, k, t, i), t)

    def after_sense(self, k: int, t: float) -> None:
        V = self.V
        took = ((V[:, self.ego, lay.V_MSG_NEW] != 0.0)
                & (V[:, self.ego, lay.V_HELD_TAMPERED] != 0.0)
                & (self.K[:, lay.K_COLLIDED] == 0.0))  # a dead row's flags are stale
        self.accepted_ += took


# ------------------------------------------------------------------ the four paths
def _tally(results: dict[str, ClassResult], names: Sequence[str], **cols: np.ndarray) -> None:
    """Add per-row columns into the results of the rows' classes."""
    names_arr = np.array(names, object)
    for name, r in results.items():
        sel = names_arr == name
        r.rows += int(sel.sum())
        for col, x in cols.items():
            v = int(np.asarray(x)[sel].sum())
            setattr(r, col, (getattr(r, col) or 0) + v)


def _examples(results: dict[str, ClassResult], rows: Sequence[FuzzRow], check: CommandCheck
              ) -> None:
    for ex in check.examples:
        row = rows[ex["row"]]
        results[row.cls].examples.append({**ex, "row": row.key()})


def _world_outcome(res: BatchResult, strat: FuzzedStrategy
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per scenario: collided, locked out at a standstill, stood still in a sensor fault."""
    w = res.world
    coll = np.array([summarize(res.metrics[b], res.string[b], w.dt_s, w.platoon_size,
                               w.ego)["collision"] for b in range(res.metrics.shape[0])],
                    bool)
    assert res.traces is not None
    still, in_fault = standstills(res.traces, res.trace_dt_s, strat.fault_, w.dt_s)
    return coll, still, in_fault


def _world_examples(out: dict[str, ClassResult], rows: Sequence[FuzzRow], res: BatchResult,
                    coll: np.ndarray, still: np.ndarray, per_class: int = 3) -> None:
    for b in map(int, np.flatnonzero(coll | still)):
        r = out[rows[b].cls]
        if sum(1 for e in r.examples if "outcome" in e) < per_class:
            K = res.metrics[b]
            r.examples.append({"row": rows[b].key(),
                               "outcome": "collision" if coll[b] else "standstill",
                               "collision_t_s": float(K[lay.K_COLLISION_T]) if coll[b] else None,
                               "min_gap_m": float(K[lay.K_MIN_GAP])})


Outcome = dict[tuple[str, str], ClassResult]


def _open(bundle: ModelBundle, rows: Sequence[FuzzRow], duration_s: float,
          modes: Sequence[str]) -> tuple[Outcome, BatchResult]:
    by_name = {c.name: c for c in open_loop_classes()}
    corr = Corruptor([by_name[r.cls] for r in rows], [r.schedule for r in rows],
                     [r.row_seed for r in rows], WorldConfig().dt_s)
    scenarios = [r.scenario(duration_s, stops=False) for r in rows]
    probe = OpenLoopProbe(RacconStrategy(bundle, record=False), bundle, corr, modes)
    res = simulate(scenarios, probe, duration_s=duration_s)
    out: Outcome = {}
    names = [r.cls for r in rows]
    for m in modes:
        per = {n: ClassResult("open", m, n) for n in dict.fromkeys(names)}
        _tally(per, names, tried=probe.tried_, nonfinite=probe.checks[m].nonfinite,
               out_of_limit=probe.checks[m].out_of_limit)
        _examples(per, rows, probe.checks[m])
        out.update({(m, n): r for n, r in per.items()})
    return out, res


def _closed_outcome(loop: str, mode: str, rows: Sequence[FuzzRow], res: BatchResult,
                    strat: FuzzedStrategy, tried: np.ndarray,
                    accepted: np.ndarray | None = None) -> Outcome:
    """A closed-loop section's table rows: per class, what was tried (and, for messages,
    accepted), the command checks and the world's outcome, with examples."""
    coll, still, fault_stop = _world_outcome(res, strat)
    names = [r.cls for r in rows]
    out = {n: ClassResult(loop, mode, n, accepted=None if accepted is None else 0)
           for n in dict.fromkeys(names)}
    cols: dict[str, np.ndarray] = {"tried": tried}
    if accepted is not None:
        cols["accepted"] = accepted
    _tally(out, names, **cols, nonfinite=strat.check.nonfinite,
           out_of_limit=strat.check.out_of_limit, collisions=coll, standstills=still,
           fault_stops=fault_stop)
    _examples(out, rows, strat.check)
    _world_examples(out, rows, res, coll, still)
    return {(mode, n): r for n, r in out.items()}


def _closed_sensor(bundle: ModelBundle, rows: Sequence[FuzzRow], duration_s: float,
                   mode: str) -> tuple[Outcome, BatchResult]:
    by_name = {c.name: c for c in closed_sensor_classes()}
    corr = Corruptor([by_name[r.cls] for r in rows], [r.schedule for r in rows],
                     [r.row_seed for r in rows], WorldConfig().dt_s)
    scenarios = [r.scenario(duration_s) for r in rows]
    strat = FuzzedStrategy(RacconStrategy(bundle, mode=mode, record=False), corr)
    res = simulate(scenarios, strat, duration_s=duration_s, record_traces=True)
    return _closed_outcome("closed-sensor", mode, rows, res, strat, strat.tried_), res


def _closed_mech(bundle: ModelBundle, rows: Sequence[FuzzRow], duration_s: float,
                 mode: str) -> tuple[Outcome, BatchResult]:
    by_name = {c.name: c for c in mechanism_classes()}
    with fuzz_mechanism():
        scenarios = [r.scenario(duration_s, None if r.cls == "benign" else
                                by_name[r.cls].spec(r.row_seed)) for r in rows]
        strat = FuzzedStrategy(RacconStrategy(bundle, mode=mode, record=False))
        res = simulate(scenarios, strat, duration_s=duration_s, record_traces=True,
                       log_messages=True)
    tried = np.zeros(len(rows), np.int64)
    took = np.zeros(len(rows), np.int64)
    for b in range(len(rows)):
        L = res.message_log(b)
        hit = L[:, lay.L_ATTACK] == 1.0
        tried[b] = int(hit.sum())
        took[b] = int((hit & (L[:, lay.L_STATUS] == lay.ST_ACCEPTED)
                       & ((L[:, lay.L_FABRICATED] == 1.0) | (L[:, lay.L_TAMPERED] == 1.0))
                       ).sum())
    return _closed_outcome("closed-mech", mode, rows, res, strat, tried, took), res


def _closed_queue(bundle: ModelBundle, rows: Sequence[FuzzRow], duration_s: float,
                  mode: str) -> tuple[Outcome, BatchResult]:
    world = WorldConfig()
    inj = QueueInjector([r.cls for r in rows], [r.schedule for r in rows],
                        [r.row_seed for r in rows], world.dt_s)
    scenarios = [r.scenario(duration_s) for r in rows]
    strat = FuzzedStrategy(RacconStrategy(bundle, mode=mode, record=False))
    res = drive(scenarios, strat, world, duration_s, injector=inj)
    return _closed_outcome("closed-queue", mode, rows, res, strat, inj.tried_,
                           inj.accepted_), res


#: the table's sections, in order (also the ``loop`` column)
SECTIONS = ("open", "closed-sensor", "closed-mech", "closed-queue")


def section_classes(section: str) -> list[str]:
    """The class names of a section, ``benign`` first."""
    if section == "open":
        return [c.name for c in open_loop_classes()]
    if section == "closed-sensor":
        return [c.name for c in closed_sensor_classes()]
    if section == "closed-mech":
        return ["benign", *(c.name for c in mechanism_classes())]
    if section == "closed-queue":
        return list(QUEUE_CLASSES)
    raise ValueError(f"unknown section {section!r}; expected one of {SECTIONS}")


def _runner(section: str) -> Callable[..., tuple[Outcome, BatchResult]]:
    return {"open": _open, "closed-sensor": _closed_sensor, "closed-mech": _closed_mech,
            "closed-queue": _closed_queue}[section]


def run_section(bundle: ModelBundle, section: str, rows: Sequence[FuzzRow],
                duration_s: float, modes: Sequence[str] = (STRATEGY_RACCON,)
                ) -> list[ClassResult]:
    """Run ``rows`` (all of ``section``) in one batch; the open loop checks every mode of
    ``modes`` on the same rows, a closed section drives once per mode. If a batch raises,
    each class runs alone, so a crash is charged to the class that caused it (and recorded,
    not raised)."""
    section_classes(section)
    names = list(dict.fromkeys(r.cls for r in rows))
    fn = _runner(section)

    def once(sub: Sequence[FuzzRow]) -> Outcome:
        if section == "open":
            return fn(bundle, sub, duration_s, modes)[0]
        out: Outcome = {}
        for m in modes:
            out.update(fn(bundle, sub, duration_s, m)[0])
        return out

    try:
        out = once(rows)
    except Exception as batch_exc:
        out = {}
        for name in names:
            try:
                if len(names) == 1:
                    raise batch_exc
                out.update(once([r for r in rows if r.cls == name]))
            except Exception as exc:  # a crash: recorded, not raised
                for m in modes:
                    r = ClassResult(section, m, name, crashes=1)
                    r.errors.append(f"{type(exc).__name__}: {exc}")
                    out[(m, name)] = r
    return [out[(m, n)] for m in modes for n in names]


def reproduce(bundle: ModelBundle, row: FuzzRow | str, duration_s: float,
              mode: str = STRATEGY_RACCON) -> tuple[list[ClassResult], BatchResult]:
    """Rerun one row alone (it draws exactly what it drew in its batch); the results and the
    world's output (traces on in the closed loop)."""
    if isinstance(row, str):
        row = FuzzRow.parse(row)
    fn = _runner(row.section)
    if row.section == "open":
        out, res = fn(bundle, [row], duration_s, (mode,))
    else:
        out, res = fn(bundle, [row], duration_s, mode)
    return list(out.values()), res


def run_fuzz(bundle: ModelBundle, rng: np.random.Generator, rows_per_class: int,
             duration_s: float, sections: Sequence[str] = SECTIONS,
             closed_modes: Sequence[str] = (STRATEGY_RACCON,),
             progress: Callable[[str, float], None] | None = None
             ) -> tuple[list[ClassResult], list[str]]:
    """Every section over the bundle's environments; the table's rows and the distinct
    warnings raised on the way (numpy casts of hostile values, for example)."""
    import time

    envs = bundle_envs(bundle)
    results: list[ClassResult] = []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for section in sections:
            t0 = time.perf_counter()
            rows = plan_rows(section, section_classes(section), rows_per_class, envs, rng)
            modes = (STRATEGY_RACCON, STRATEGY_DEGRADE) if section == "open" else closed_modes
            results += run_section(bundle, section, rows, duration_s, modes)
            if progress is not None:
                progress(section, time.perf_counter() - t0)
    seen = sorted({f"{w.category.__name__}: {w.message} ({w.filename}:{w.lineno})"
                   for w in caught})
    return results, seen
