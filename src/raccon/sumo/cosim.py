"""Co-simulation with SUMO through libsumo: SUMO drives the leader, raccon drives its string.

One drive, step by step at the world's control step (SUMO runs with that step length):

1. SUMO runs the scenario until the named leader is on the road with room behind it, on
   its lane, for raccon's string at its starting gaps (and no SUMO vehicle in that room).
2. raccon's followers are inserted into SUMO behind the leader, on the leader's lane and
   its remaining route (vehicle type ``raccon``, the world's length, lane changes off),
   and placed exactly where the world starts them; raccon's time 0 is that SUMO time.
3. Before each raccon step ``k``, every follower's speed of time ``k * dt`` is given to
   SUMO (``setSpeed`` with every SUMO check off), SUMO steps, and the leader's position,
   speed and acceleration are read into the world's lead table. SUMO integrates with the
   ballistic update (raccon sets ``--step-method.ballistic``), the world's own, so SUMO's
   followers are where raccon's are: every step, each one's gap to the vehicle ahead in SUMO
   is checked against raccon's (the drive reports the largest difference and stops with an
   error beyond a micrometre). The traffic behind sees them and reacts to them.
4. Everything between the leader and the ego is raccon's: V2V, the attacker, sensors,
   COMP, the ACM and the strategy, exactly as in ``raccon simulate``.

The leader is the scenario's: from the insertion on it makes only the lane changes its
route needs (:data:`LEADER_LANE_CHANGES`), so it stays the string's predecessor; nothing
else about it changes. The drive ends when its duration is over, when the string collides,
when the leader leaves the network, is teleported or changes lanes, or when a SUMO vehicle
cuts in between two vehicles of the string (raccon's radar would then see another
vehicle); each run reports which (``sumo.end``).

The leader's position is measured from its rear bumper plus the world's vehicle length, so
the world's gap to it is SUMO's bumper-to-bumper gap, whatever the leader's own length.
SUMO's acceleration of the leader at step ``k`` is the one of its last step (a vehicle's
measured acceleration); the V2V messages carry it.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib
import os
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from raccon.evaluation.campaign import check_lead_physics
from raccon.world import layout as lay
from raccon.world.config import WorldConfig
from raccon.world.environments import Environment
from raccon.world.leader import LeaderTrajectory
from raccon.world.simulation import (
    BatchResult,
    CoSimulation,
    ProgressFn,
    Scenario,
    simulate,
    string_positions,
)
from raccon.world.strategies import Strategy

SCENARIOS = Path(__file__).parent / "scenarios"
BUILTIN_SCENARIOS = {"highway-waves": SCENARIOS / "highway-waves" / "highway.sumocfg"}
RACCON_TYPE = "raccon"
ROOM_MARGIN_M = 5.0
"""Free road kept behind the last vehicle of the string when it is inserted (m), at least;
a SUMO car behind it must also have its own secure gap to it."""
FOLLOWER_SEARCH_M = 300.0
"""How far behind the string's tail a SUMO car is looked for at the insertion (m)."""
LEADER_LANE_CHANGES = 0b01_00_00_00_00_01
"""The leader's lane-change mode (SUMO's bits): the changes its route needs, none that would
cause a collision, no others (for speed, courtesy or keeping right)."""
MAX_POSITION_ERROR_M = 1e-6
"""A follower whose gap in SUMO differs from raccon's by more than this ends the drive with
an error: SUMO did not move it as told."""


OWN_OPTIONS = frozenset({"-c", "--configuration-file", "--step-length",
                         "--step-method.ballistic", "--seed", "--random"})
"""SUMO options raccon sets for every run, refused in ``--sumo-arg``."""


class SumoError(ValueError):
    """The co-simulation cannot go on (a scenario without the leader, no room for the
    string, a SUMO failure); the message says which and why."""


def resolve_sumocfg(text: str) -> Path:
    """``builtin:NAME`` (a scenario shipped with raccon) or a path to a ``.sumocfg`` file."""
    if text.startswith("builtin:"):
        name = text.removeprefix("builtin:")
        if name not in BUILTIN_SCENARIOS:
            raise SumoError(f"--sumocfg: got {text!r}; the built-in scenarios are "
                            + ", ".join(f"builtin:{n}" for n in BUILTIN_SCENARIOS))
        return BUILTIN_SCENARIOS[name]
    path = Path(text)
    if not path.is_file():
        raise SumoError(f"--sumocfg: got {text!r}; no such file (a SUMO configuration, "
                        "*.sumocfg, or builtin:highway-waves)")
    return path.resolve()


def libsumo() -> Any:
    """The libsumo module (the ``sumo`` extra), imported without its pyarrow version notice
    (raccon's pyarrow is not the one SUMO's own Parquet output was built with; raccon never
    asks SUMO for Parquet output)."""
    old = os.environ.get("LIBSUMO_AS_TRACI")
    os.environ["LIBSUMO_AS_TRACI"] = "quiet"
    try:
        return importlib.import_module("libsumo")
    finally:
        if old is None:
            del os.environ["LIBSUMO_AS_TRACI"]
        else:
            os.environ["LIBSUMO_AS_TRACI"] = old


def sumo_binary() -> str:
    import sumo

    return str(Path(sumo.SUMO_HOME) / "bin" / "sumo")


@dataclass(frozen=True)
class SumoScenario:
    """A SUMO scenario and the vehicle of it that leads raccon's string (picklable: a
    worker process runs its own SUMO)."""

    sumocfg: Path
    leader: str
    warmup_s: float = 3600.0
    """The most SUMO seconds, from the scenario's begin, to wait for the leader to have room
    behind it."""
    name: str = ""
    """The scenario as the user named it (``builtin:highway-waves``, a path as given): what
    the results record (the file's absolute path differs between installs)."""
    sumo_args: tuple[str, ...] = ()
    """More SUMO options, appended to the command line (they may override the file's)."""

    def __post_init__(self) -> None:
        for arg in self.sumo_args:
            name = arg.split("=", 1)[0]
            if name in OWN_OPTIONS:
                raise SumoError(f"--sumo-arg: got {arg!r}; raccon sets {name} itself (the "
                                "step length is the world's control step, positions update "
                                "ballistically as the world's do, the seed is the run's)")

    @property
    def label(self) -> str:
        return self.name or str(self.sumocfg)

    @property
    def source(self) -> str:
        return f"sumo:{self.sumocfg.name}:{self.leader}"

    def command(self, dt_s: float, seed: int) -> list[str]:
        return [sumo_binary(), "-c", str(self.sumocfg), "--step-length", repr(dt_s),
                "--step-method.ballistic", "true", "--seed", str(seed), "--random", "false",
                "--collision.action", "warn", "--no-step-log", "true",
                "--no-warnings", "true", "--duration-log.disable", "true",
                *self.sumo_args]

    def drive(self, chunk: Sequence[Scenario], strategy: Strategy, world: WorldConfig,
              duration_s: float, record_traces: bool, progress: ProgressFn | None
              ) -> tuple[BatchResult, list[dict[str, Any]]]:
        """Drive the one scenario of ``chunk`` in this SUMO scenario (SUMO's random seed is
        the scenario's seed): the batch result, and per run what SUMO adds (``sumo``)."""
        if len(chunk) != 1:
            raise ValueError(f"a SUMO co-simulation drives one scenario at a time, got "
                             f"{len(chunk)}")
        sc = chunk[0]
        with SumoBridge(self, world, sc.seed) as bridge, bridge.sumo_errors():
            lead = bridge.wait_for_room(sc.env.d_max_mps2, duration_s,
                                        strategy.equilibrium_gap_m)
            res = simulate([Scenario(sc.env, sc.attack, sc.seed, lead)], strategy, world,
                           duration_s, record_traces=record_traces, progress=progress,
                           cosim=bridge)
            report = bridge.report()
        # the leader SUMO drove, as far as the drive went: can this road brake like it?
        steps = int(res.metrics[0, lay.K_STEPS])
        table = bridge.lead_table(steps)
        physics = check_lead_physics(table, [sc.env], warn=False)
        for rec in physics:
            rec["seed"] = sc.seed
        report["lead_sha256"] = hashlib.sha256(table.position_m.tobytes()).hexdigest()[:16]
        return res, [{"sumo": report, "lead_exceeds_d_max": bool(physics),
                      "lead_physics": physics}]

    def check(self, world: WorldConfig, env: Environment, seed: int, strategy: Strategy
              ) -> None:
        """Run SUMO up to the string's insertion once, here: a leader that is not there or
        never has room is named before any worker starts."""
        with SumoBridge(self, world, seed) as bridge, bridge.sumo_errors():
            bridge.wait_for_room(env.d_max_mps2, world.dt_s, strategy.equilibrium_gap_m)


class SumoBridge(CoSimulation):
    """One SUMO run with raccon's string in it (a context manager: SUMO is closed on exit)."""

    def __init__(self, scenario: SumoScenario, world: WorldConfig, seed: int) -> None:
        self.scenario = scenario
        self.world = world
        self.seed = seed
        self.ls = libsumo()
        self.followers = [f"raccon.{j}" for j in range(1, world.platoon_size)]
        self.arr: dict[str, np.ndarray] | None = None
        self.t0 = 0.0
        self.odo0 = 0.0  # SUMO's odometer of the leader at raccon's time 0
        self.offset = 0.0  # the leader's length beyond the world's vehicle length
        self.max_error = 0.0
        self.end = "duration"
        self.end_t: float | None = None
        # SUMO's collisions with a vehicle of the string (a car behind running into the ego)
        self.collisions: list[dict[str, Any]] = []
        self._collided: dict[tuple[str, str, str], dict[str, Any]] = {}
        self._open = False
        self.begin = 0.0

    # ------------------------------------------------------------------ SUMO's life
    @contextlib.contextmanager
    def sumo_errors(self) -> Iterator[None]:
        """libsumo's refusals (TraCIException) as :class:`SumoError`, saying when."""
        try:
            yield
        except self.ls.TraCIException as err:
            when = "?"
            with contextlib.suppress(Exception):
                when = f"{self.ls.simulation.getTime():.2f}"
            raise SumoError(f"--sumocfg {self.scenario.label}, --leader "
                            f"{self.scenario.leader}: SUMO refused a request at {when} s: "
                            f"{err}") from None

    def __enter__(self) -> SumoBridge:
        ls = self.ls
        with contextlib.suppress(Exception):  # a SUMO of an earlier drive of this process
            ls.close()
        try:
            ls.start(self.scenario.command(self.world.dt_s, self.seed))
        except Exception as err:  # libsumo's own (TraCIException, FatalTraCIError)
            raise SumoError(f"--sumocfg {self.scenario.sumocfg}: SUMO did not start: "
                            f"{err}") from None
        self._open = True
        self.begin = ls.simulation.getTime()
        return self

    def __exit__(self, *exc: object) -> None:
        if self._open:
            with contextlib.suppress(Exception):
                self.ls.close()
            self._open = False

    def _step(self, until: float = 0.0) -> None:
        try:
            self.ls.simulationStep(until)
        except Exception as err:
            raise SumoError(f"SUMO stopped at {self.ls.simulation.getTime():.2f} s: "
                            f"{err}") from None

    def _present(self, veh: str) -> bool:
        try:  # a vehicle still waiting to depart is on no road
            return bool(self.ls.vehicle.getRoadID(veh))
        except Exception:  # libsumo.TraCIException: unknown (it arrived, or never was)
            return False

    # ------------------------------------------------------------------ before the drive
    def wait_for_room(self, d_max_mps2: float, duration_s: float,
                      ego_gap: Callable[[float, float], float] | None) -> LeaderTrajectory:
        """Run SUMO until the leader has room behind it for the string, insert the string,
        and return the lead trace the world starts from (the leader's state now; the co-
        simulation writes the rest as it goes)."""
        ls, sc, world = self.ls, self.scenario, self.world
        veh = ls.vehicle
        seen = False
        while True:
            t = ls.simulation.getTime()
            if self._present(sc.leader):
                seen = True
                room = self._room(ego_gap, d_max_mps2)
                if room is not None:
                    break
            elif seen:
                raise SumoError(f"--leader {sc.leader}: it left the network at {t:.1f} s "
                                "before the road behind it was ever free for raccon's "
                                f"{world.platoon_size - 1} follower(s)")
            if t - self.begin >= sc.warmup_s:
                what = ("never had the road behind it free for raccon's string (a SUMO "
                        "vehicle too close behind, or too near the start of its lane)"
                        if seen else "never entered the network")
                raise SumoError(f"--leader {sc.leader}: in the first {sc.warmup_s:g} s of "
                                f"{sc.sumocfg.name} it {what}")
            if ls.simulation.getMinExpectedNumber() <= 0 and not seen:
                raise SumoError(f"--leader {sc.leader}: no vehicle of that name in "
                                f"{sc.sumocfg.name} (the scenario ended at {t:.1f} s)")
            # until the leader departs, a second of SUMO at a time (SUMO's own loop)
            self._step(0.0 if seen else min(t + 1.0, self.begin + sc.warmup_s))
        lane, lane_pos, x_rel, v0 = room
        # no lane changes for speed, courtesy or keeping right: it stays the string's
        # predecessor; a change its route needs it still makes, and that ends the drive
        veh.setLaneChangeMode(sc.leader, LEADER_LANE_CHANGES)
        edges = veh.getRoute(sc.leader)[veh.getRouteIndex(sc.leader):]
        route = f"raccon.route.{self.seed}"
        ls.route.add(route, list(edges))
        if RACCON_TYPE not in ls.vehicletype.getIDList():
            ls.vehicletype.copy("DEFAULT_VEHTYPE", RACCON_TYPE)
            vt = ls.vehicletype
            vt.setLength(RACCON_TYPE, world.vehicle.length_m)
            vt.setMinGap(RACCON_TYPE, 0.0)
            vt.setMaxSpeed(RACCON_TYPE, 100.0)
            for set_ in (vt.setAccel, vt.setDecel, vt.setEmergencyDecel):
                set_(RACCON_TYPE, 50.0)
            vt.setImperfection(RACCON_TYPE, 0.0)
            vt.setColor(RACCON_TYPE, (220, 30, 30, 255))
        # the leader's class: the string may use every lane the leader uses
        ls.vehicletype.setVehicleClass(RACCON_TYPE, veh.getVehicleClass(sc.leader))
        # raccon's time 0: now. moveTo inserts each one at once, where the world starts it
        # (SUMO's insertion checks would refuse a CACC gap)
        self.t0 = ls.simulation.getTime()
        x0, v0, a0 = self._leader_state_raw()
        self.odo0 = x0
        lane_index = int(lane.rsplit("_", 1)[1])
        for name, dx in zip(self.followers, x_rel[1:], strict=True):
            veh.add(name, route, typeID=RACCON_TYPE, departLane=str(lane_index),
                    departPos=repr(float(lane_pos + dx)), departSpeed=repr(float(v0)))
            veh.moveTo(name, lane, float(lane_pos + dx))
            veh.setSpeedMode(name, 0)  # no SUMO check: raccon drives it
            veh.setLaneChangeMode(name, 0)
        missing = [f for f in self.followers if not self._present(f)]
        if missing:
            raise SumoError(f"SUMO did not insert raccon's {', '.join(missing)} behind "
                            f"--leader {sc.leader} at {self.t0:.2f} s")
        n = int(round(duration_s / world.dt_s)) + 1
        return LeaderTrajectory(
            dt_s=world.dt_s, speed_mps=np.full(n, v0), accel_mps2=np.full(n, a0),
            position_m=np.zeros(n), source=sc.source)

    def _room(self, ego_gap: Callable[[float, float], float] | None, d_max: float
              ) -> tuple[str, float, np.ndarray, float] | None:
        """Where the string goes if the road behind the leader is free for it now: the
        leader's lane, its front's position there, the string's positions relative to it,
        and the leader's speed; None while it is not."""
        veh, sc = self.ls.vehicle, self.scenario
        lane = veh.getLaneID(sc.leader)
        if lane.startswith(":"):  # on a junction: wait for a lane of a road
            return None
        v0 = veh.getSpeed(sc.leader)
        offset = veh.getLength(sc.leader) - self.world.vehicle.length_m
        x_rel = string_positions(self.world, 0.0, v0, d_max, ego_gap)
        tail = -x_rel[-1]  # from the leader's rear to the string's last rear bumper
        pos = veh.getLanePosition(sc.leader)
        if pos < veh.getLength(sc.leader) + tail + ROOM_MARGIN_M:  # the string fits the lane
            return None
        follower, gap = veh.getFollower(sc.leader, tail + FOLLOWER_SEARCH_M)
        if follower:  # a SUMO car behind: it must be able to brake for the string's tail
            secure = veh.getSecureGap(follower, veh.getSpeed(follower), v0, d_max)
            if gap - tail < max(secure, ROOM_MARGIN_M):
                return None
        return lane, pos - offset, x_rel, v0

    def _leader_state_raw(self) -> tuple[float, float, float]:
        veh, leader = self.ls.vehicle, self.scenario.leader
        return veh.getDistance(leader), veh.getSpeed(leader), veh.getAcceleration(leader)

    # ------------------------------------------------------------------ the drive
    def start(self, arrays: dict[str, np.ndarray], world: WorldConfig) -> None:
        self.arr = arrays
        if arrays["P"].shape[0] != 1:
            raise ValueError("a SUMO co-simulation drives one scenario at a time")

    def before_step(self, k: int, t: float) -> bool:
        if k == 0:
            return True
        assert self.arr is not None
        ls, veh, leader = self.ls, self.ls.vehicle, self.scenario.leader
        V = self.arr["V"][0]
        if self.arr["K"][0, lay.K_COLLIDED]:  # raccon's string crashed: its drive is over
            return self._stop("collision", t)
        length = self.world.vehicle.length_m
        for j, name in enumerate(self.followers, start=1):
            veh.setSpeed(name, float(V[j, lay.V_V]))
        self._step()
        for c in ls.simulation.getCollisions():  # each pair once: when it began, how long
            if c.collider in self.followers or c.victim in self.followers:
                key = (c.collider, c.victim, c.type)
                if key not in self._collided:
                    self._collided[key] = {"collider": c.collider, "victim": c.victim,
                                           "type": c.type, "t_s": t, "steps": 0}
                    self.collisions.append(self._collided[key])
                self._collided[key]["steps"] += 1
        if not self._present(leader):
            if leader in ls.simulation.getStartingTeleportIDList():
                return self._stop("SUMO teleported the leader (its jam rule)", t)
            return self._stop("the leader left the network", t)
        lane = veh.getLaneID(leader)
        if not lane.startswith(":") and lane != veh.getLaneID(self.followers[0]) and \
                veh.getRoadID(leader) == veh.getRoadID(self.followers[0]):
            return self._stop(f"the leader changed lanes (to {lane})", t)
        x, v, acc = self._leader_state_raw()
        lead = self.arr["lead"]
        lead[0, 0, k] = x - self.odo0
        lead[0, 1, k] = v
        lead[0, 2, k] = acc
        front, x_front = leader, lead[0, 0, k]
        for j, name in enumerate(self.followers, start=1):
            if not self._present(name):
                raise SumoError(f"SUMO removed raccon's {name} at "
                                f"{ls.simulation.getTime():.2f} s (raccon's t = {t:.2f} s)")
            gap = x_front - V[j, lay.V_X] - length  # raccon's
            ahead = veh.getLeader(name, max(gap, 0.0) + 50.0)
            if ahead is not None and ahead[0] and ahead[0] != front:
                return self._stop(f"{ahead[0]} cut in ahead of {name}", t)
            if ahead is None or not ahead[0]:  # it parked, left the lanes ahead, ...
                return self._stop(f"SUMO sees no vehicle ahead of {name} (raccon has "
                                  f"{front} {gap:.2f} m ahead)", t)
            err = abs(ahead[1] - gap)
            if err > MAX_POSITION_ERROR_M:
                raise SumoError(
                    f"SUMO has raccon's {name} {ahead[1]:.6f} m behind {front} at "
                    f"{ls.simulation.getTime():.2f} s, raccon {gap:.6f} m: SUMO did not "
                    "move it as told")
            self.max_error = max(self.max_error, err)
            front, x_front = name, V[j, lay.V_X]
        return True

    def lead_table(self, steps: int) -> LeaderTrajectory:
        """The leader SUMO drove over the drive's first ``steps`` steps."""
        assert self.arr is not None
        lead = self.arr["lead"][0, :, :max(steps, 1)]
        return LeaderTrajectory(self.world.dt_s, lead[1].copy(), lead[2].copy(),
                                lead[0].copy(), self.scenario.source)

    def _stop(self, why: str, t: float) -> bool:
        self.end, self.end_t = why, t
        return False

    def report(self) -> dict[str, Any]:
        """What the run adds to raccon simulate's: the SUMO side."""
        return {
            "scenario": self.scenario.label,
            "leader": self.scenario.leader,
            "seed": self.seed,
            "start_s": self.t0,
            "end": self.end,
            "end_t_s": self.end_t,
            "max_gap_difference_m": self.max_error,
            "collisions": self.collisions,
        }
