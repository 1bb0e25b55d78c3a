"""Ego strategies: what decides the ego's desired acceleration each control step.

A strategy either names a built-in COMP law (``law_code``; the engine then runs the whole
drive in one compiled, disk-cached loop) or implements :meth:`Strategy.act` over a batch of
observations (numpy, batch-first; the engine calls it once per control step).
:class:`LawStrategy` wraps any registered controller (a user's own numba law included) that
way. Strategies are registered by name
in :data:`STRATEGIES`; :func:`register_strategy` adds a user's own.
"""

from __future__ import annotations

from collections.abc import Callable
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
from raccon.world.kernels import LAW_ACC, LAW_CACC


class Strategy:
    """Base class. Built-ins set ``law_code``; others override :meth:`act`."""

    name: str = "strategy"
    law_code: int | None = None
    detects: bool = False

    def equilibrium_gap_m(self, speed_mps: float, d_max_mps2: float) -> float:
        """Gap at which the drive starts (steady following at ``speed_mps``): CACC's."""
        return G_MIN_M + T_GAP_CACC_S * speed_mps

    def start(self, batch_size: int, context: dict[str, Any]) -> None:
        """Called once before the first step with the batch size and scenario context."""

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Desired ego acceleration (m/s^2) for each row of ``obs`` (columns ``O_*``)."""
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


def make_strategy(name: str, **options: Any) -> Strategy:
    try:
        factory = STRATEGIES[name]
    except KeyError:
        raise ValueError(
            f"unknown strategy {name!r}; registered: {', '.join(STRATEGIES)}"
        ) from None
    return factory(**options)


register_strategy("naive_cacc", lambda **_: NaiveCacc())
register_strategy("acc", lambda **_: AccOnly())
register_strategy("law", lambda controller="cacc", **_: LawStrategy(controller))


def _onboard(mode: str) -> StrategyFactory:
    def factory(model: Any = None, predictor: str | None = None, **_: Any) -> Strategy:
        from raccon.onboard.strategy import RacconStrategy

        if model is None:
            raise ValueError(f"strategy {mode!r} needs a model bundle (--model DIR)")
        return RacconStrategy(model, predictor=predictor, mode=mode)

    return factory


register_strategy("raccon", _onboard("raccon"))
register_strategy("degrade_acc", _onboard("degrade_acc"))
