"""Ego strategies: what decides the ego's desired acceleration each control step (or, with
``WorldConfig.strategy_drives = "all"``, every follower's: one observation row each).

A strategy either names a built-in COMP law (``law_code``; the engine then runs the whole
drive in one compiled, disk-cached loop) or implements :meth:`Strategy.act` over a batch of
observations (numpy, batch-first; the engine calls it once per control step).
:class:`LawStrategy` wraps any registered controller (a user's own numba law included) that
way. Strategies are registered by name
in :data:`STRATEGIES`; :func:`register_strategy` adds a user's own, and a package registers
its strategies through the ``raccon.strategies`` entry points (RACCON's on-board strategies
do, from :mod:`raccon.onboard.strategy`: the world does not import them).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass
from importlib.metadata import entry_points
from typing import Any

import numpy as np

from raccon.world import layout as lay
from raccon.world.control import (
    G_MIN_M,
    K_A,
    K_G_PER_S2,
    T_GAP_ACC_S,
    T_GAP_CACC_S,
    Controller,
    get_controller,
)
from raccon.world.engine import LAW_ACC, LAW_CACC


@dataclass(frozen=True)
class StrategyContext:
    """What a strategy is told before a drive: only what the vehicle itself would know.

    Never the simulator's true parameters (actuator lag, sensor noise): an on-board strategy
    takes its nominal vehicle and sensor model from its own configuration or model bundle.
    """

    batch_size: int
    n_steps: int  # control steps the drive lasts at most
    dt_s: float  # the control period
    envs: tuple[str, ...]  # each row's environment class (road, weather, time of day)
    #: observation rows per scenario: 1 (its ego), or every follower of the string
    #: (``WorldConfig.strategy_drives = "all"``: rows ``b * rows_per_scenario + j - 1``)
    rows_per_scenario: int = 1
    #: the row, within a scenario's rows, of the vehicle the scenario's metrics are about
    ego_row: int = 0

    def ego_rows(self) -> np.ndarray:
        """Each scenario's ego row in the batch."""
        return np.arange(0, self.batch_size, self.rows_per_scenario) + self.ego_row


class Strategy:
    """Base class. Built-ins set ``law_code``; others override :meth:`act`."""

    name: str = "strategy"
    law_code: int | None = None
    detects: bool = False

    def equilibrium_gap_m(self, speed_mps: float, d_max_mps2: float) -> float:
        """Gap at which the drive starts (steady following at ``speed_mps``): CACC's."""
        return G_MIN_M + T_GAP_CACC_S * speed_mps

    def start(self, context: StrategyContext) -> None:
        """Called once before the first step."""

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Desired acceleration (m/s^2) for each row of ``obs`` (columns ``O_*``): one row
        per scenario (its ego), or one per follower (``StrategyContext.rows_per_scenario``)."""
        raise NotImplementedError

    def radar_fast(self) -> np.ndarray | None:
        """Rows that ask the radar for F_max (1.0) this step; ``None`` for none."""
        return None

    def finish(self) -> dict[str, Any]:
        """Per-strategy results after the last step (for example detection counters)."""
        return {}


class NaiveCacc(Strategy):
    """CACC with no resiliency: it keeps using the last V2V value it holds."""

    name = "naive_cacc"
    law_code = LAW_CACC


class AccOnly(Strategy):
    """ACC only: radar gap and speed, no V2V, T_gap 1.2 s."""

    name = "acc"
    law_code = LAW_ACC

    def equilibrium_gap_m(self, speed_mps: float, d_max_mps2: float) -> float:
        # the paper's ACC law is at rest in gap control when
        # K_g (g - v T_gap^A - G_min) = K_a D_P^max
        return G_MIN_M + T_GAP_ACC_S * speed_mps + K_A * d_max_mps2 / K_G_PER_S2


class LawStrategy(Strategy):
    """Any registered COMP law, evaluated step by step on the observation batch.

    ``LawStrategy("cacc")`` must give exactly what :class:`NaiveCacc` gives; it exercises the
    engine's step-by-step path, the one RACCON's on-board runtime uses.
    """

    def __init__(self, controller: str | Controller = "cacc") -> None:
        self.controller = (get_controller(controller) if isinstance(controller, str)
                           else controller)
        self.name = f"law:{self.controller.name}"

    def equilibrium_gap_m(self, speed_mps: float, d_max_mps2: float) -> float:
        return G_MIN_M + self.controller.t_gap_s * speed_mps

    def act(self, obs: np.ndarray) -> np.ndarray:
        return self.controller(
            obs[:, lay.O_V2V_A], obs[:, lay.O_VP], obs[:, lay.O_VE], obs[:, lay.O_GAP],
            obs[:, lay.O_D_MAX], obs[:, lay.O_D_MAX])


StrategyFactory = Callable[..., Strategy]
STRATEGIES: dict[str, StrategyFactory] = {}


def register_strategy(name: str, factory: StrategyFactory) -> None:
    """Register a strategy factory; ``factory(**options)`` returns a fresh strategy."""
    if name in STRATEGIES:
        raise ValueError(f"a strategy named {name!r} is already registered")
    STRATEGIES[name] = factory


#: entry-point group through which packages register strategies (the on-board ones included)
ENTRY_POINT_GROUP = "raccon.strategies"
_plugins_loaded = False


def load_strategy_plugins() -> None:
    """Import every module registered under the ``raccon.strategies`` entry points (once);
    importing it registers its strategies. The world itself knows none of them."""
    global _plugins_loaded
    if _plugins_loaded:
        return
    _plugins_loaded = True
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        try:
            ep.load()
        except Exception as err:  # one broken plugin must not hide the others
            warnings.warn(f"strategy plugin {ep.name!r} ({ep.value}) failed to load: {err}",
                          RuntimeWarning, stacklevel=2)


def make_strategy(name: str, **options: Any) -> Strategy:
    if name not in STRATEGIES:
        load_strategy_plugins()
    try:
        factory = STRATEGIES[name]
    except KeyError:
        raise ValueError(
            f"unknown strategy {name!r}; registered: {', '.join(STRATEGIES)} (packages add "
            f"theirs through the {ENTRY_POINT_GROUP!r} entry points: is raccon installed?)"
        ) from None
    return factory(**options)


@dataclass(frozen=True)
class StrategySpec:
    """A strategy by name and options (``model`` as a path, ``predictor``, ...): a factory
    that pickles, so each worker process builds its own strategy."""

    name: str
    options: tuple[tuple[str, Any], ...] = ()

    def __call__(self) -> Strategy:
        return make_strategy(self.name, **dict(self.options))


register_strategy("naive_cacc", lambda **_: NaiveCacc())
register_strategy("acc", lambda **_: AccOnly())
register_strategy("law", lambda controller="cacc", **_: LawStrategy(controller))
