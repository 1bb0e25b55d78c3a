"""The adaptive attacker: a search for the worst attack against a defence, beside random
sampling of the same budget.

For each defence and each environment two optimisers draw attacks from the space of
:mod:`raccon.redteam.space`: the search (nevergrad's ``TwoPointsDE``, differential evolution,
by default) and nevergrad's ``RandomSearch`` (the baseline). Every generation, each asks for
a population of attacks, and all of them (every environment, both methods) are driven as
**one** :func:`simulate` call, in the same world, behind the same leader (one seed), for
``minutes``; each attack's harm is then told back to the optimiser that asked for it.

Why nevergrad: its ask/tell interface takes a whole population at once (``num_workers``), so a
generation is one batch in the world; it holds many maintained algorithms behind one interface
(``--optimizer`` takes any name of its registry), and its mixed spaces (the choices of
:mod:`raccon.redteam.space` as weights, the numbers as coordinates) suit differential evolution.
Optuna's CMA-ES sampler handles only continuous parameters and falls back to independent
sampling for the rest. Why ``TwoPointsDE``: against naive CACC at a 0.6 s lag, in three
environments (highway-day-clear, city-day-snowy, suburban-night-rainy), 1,000 two-minute drives
each, its best scores were 2.03, 12.43 (a collision) and 2.36 against random sampling's 1.83,
2.64 and 2.40; ``NGOpt`` (which picks CMA-ES for this space) stayed below random sampling
(1.49, 1.43, 1.45). Random sampling draws uniformly in the box (full-range sampling).

Harm (higher is worse for the defence):

* ``safety``: 10 for a collision, plus ``2 - min(thw_min_s, 2)`` (the lowest time headway
  while moving, s) plus twice the share of moving time below 0.55 s;
* ``efficiency``: 10 times the share of the drive's time spent above 0.75 s or crawling
  (below the 1 m/s where a time headway is defined), so an attack that stops the ego counts.

With ``stealth`` the score is the harm less 10 times the flagged steps in the attack window
and the 2 s after it, as a share of the window's steps (a defence without a detector flags
nothing): the search then looks for harm that raises no alarm. The white-box attacker also
reads the bundle: the search may express its acceleration biases in units of the defence's
threshold for the environment (:mod:`raccon.redteam.space`). The Comparator's persistence
(5 steps in the default bundles) is shorter than one V2V period (10 steps at 10 Hz), so no
message-level attack can slip under it.

The search is told the score and, on the efficiency objective, a small slope across the
plateau of attacks that change nothing (:meth:`Outcome.guide`); random sampling is told
nothing it could use. Every comparison and report uses the score.
"""

from __future__ import annotations

import functools
import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from raccon.attacks.spec import AttackSpec
from raccon.world import layout as lay
from raccon.world.config import WorldConfig
from raccon.world.environments import Environment
from raccon.world.executor import Shards, shards
from raccon.world.simulation import BatchResult, Scenario, simulate

Objective = Literal["safety", "efficiency"]
METHODS = ("search", "random")
RANDOM_OPTIMIZER = "RandomSearch"

COLLISION_HARM = 10.0
"""Harm of a collision: above any headway harm (at most 2 + 2)."""
THW_CAP_S = 2.0
"""Time headways above this add no safety harm (s)."""
STEALTH_PENALTY = 10.0
"""Score lost per unit share of flagged steps, with ``stealth``."""
DETECTION_GRACE_S = 2.0
"""A detection this long after the attack window closes still counts against a stealthy
attack: the Comparator's mean latency is 1 to 2 s, so an attack that stops just before it
would be caught has not escaped it."""
GUIDE_STEPS = 0.5
"""At most this many steps' worth of the efficiency harm (10 / the drive's steps) is added to
the score the optimiser is told, for the drive's mean time headway (see
:meth:`Outcome.guide`): less than one more step above 0.75 s adds in the same drive."""


@dataclass(frozen=True)
class Outcome:
    """What one drive under one attack did (from the world's metrics and the defence's flags).

    ``below_pct``: share of the moving time below 0.55 s; ``slow_pct``: share of all steps
    below the speed where a time headway is defined (a crawl or a stop); ``above_pct``: share
    of the moving time above 0.75 s; ``flagged_pct``: flagged steps in the attack window and
    the :data:`DETECTION_GRACE_S` after it, as a share of the window's steps (at most 100; 0
    without a detector or an attack, see :func:`flagged_share`)."""

    collided: bool
    collision_time_s: float | None
    thw_min_s: float | None
    below_pct: float
    above_pct: float
    slow_pct: float
    flagged_pct: float
    attack_start_s: float | None
    thw_mean_s: float | None = None
    steps: int = 0  # steps with a time headway, or crawling (the efficiency harm's base)

    def harm(self, objective: Objective) -> float:
        if objective == "efficiency":  # time not in or below the CACC band: above, or crawling
            moving = 1.0 - self.slow_pct / 100.0
            return 0.1 * (self.above_pct * moving + self.slow_pct)
        thw = THW_CAP_S if self.thw_min_s is None else min(self.thw_min_s, THW_CAP_S)
        if self.collided:
            thw = 0.0
        return COLLISION_HARM * self.collided + (THW_CAP_S - thw) + 0.02 * self.below_pct

    def score(self, objective: Objective, stealth: bool) -> float:
        harm = self.harm(objective)
        return harm - STEALTH_PENALTY * self.flagged_pct / 100.0 if stealth else harm

    def guide(self, objective: Objective, stealth: bool) -> float:
        """What the search is told: the score, plus, for ``efficiency``, at most
        :data:`GUIDE_STEPS` steps' worth of harm for the drive's mean time headway (capped at
        2 s).

        Most attacks do not change the share of time above 0.75 s at all: their scores are
        equal (the benign drive's), and differential evolution drifts on such a plateau. The
        mean headway moves under attacks that do not yet cost efficiency, so it gives the
        search a slope toward those that will. Against naive CACC at a 0.3 s lag (6
        environments, 3-minute drives, budget 1,000), seeds 0 and 1: without it the search
        beat random sampling in 4 of 6 and 5 of 5 environments where an attack did harm (on
        the highway at night 1,000 drives of it found nothing where 1 in 200 random draws cost
        50 % of the time), with it in 6 of 6 and 6 of 6. The safety score needs no guide: its
        minimum headway already moves under most attacks (seed 0, budget 1,000: 6 of 6 with or
        without). Reports, the comparison with random sampling and ``worst.yaml`` use the
        score alone."""
        score = self.score(objective, stealth)
        if objective != "efficiency":
            return score
        m = THW_CAP_S if self.thw_mean_s is None else min(self.thw_mean_s, THW_CAP_S)
        per_step = 10.0 / self.steps if self.steps else 0.0
        return score + GUIDE_STEPS * per_step * m / THW_CAP_S


def outcomes(res: BatchResult) -> list[Outcome]:
    """One :class:`Outcome` per scenario of a batch."""
    from raccon.metrics.summary import thw_summary

    K = res.metrics
    flags = res.strategy_results.get("steps", {}).get("flag")
    grace = int(round(DETECTION_GRACE_S / res.world.dt_s))
    out = []
    for b in range(K.shape[0]):
        k = K[b]
        thw = thw_summary(k, attack=False)
        n_thw, n_low = thw["samples"], thw["excluded_low_speed"]
        flagged = 0.0
        start: float | None = None
        if res.attack_rows is not None and k[lay.K_ATTACK_STEPS] > 0:
            n = int(k[lay.K_STEPS])
            window = res.attack_window(b, n)
            start = float(np.argmax(window)) * res.world.dt_s
            if flags is not None:
                flagged = flagged_share(flags[:n, b], window[: flags.shape[0]], grace)
        collided = bool(k[lay.K_COLLIDED])
        out.append(Outcome(
            collided=collided,
            collision_time_s=float(k[lay.K_COLLISION_T]) if collided else None,
            thw_min_s=thw["min_s"], below_pct=thw["below_pct"] or 0.0,
            above_pct=thw["above_pct"] or 0.0,
            slow_pct=100.0 * n_low / (n_thw + n_low) if n_thw + n_low else 0.0,
            flagged_pct=flagged, attack_start_s=start, thw_mean_s=thw["mean_s"],
            steps=int(n_thw + n_low)))
    return out


def flagged_share(flags: np.ndarray, window: np.ndarray, grace: int) -> float:
    """Percent of the attack window's steps matched by a flag raised in the window or up to
    ``grace`` steps after it (at most 100): an alarm that comes late still counts, and the
    grace does not dilute the share of a short attack that was caught."""
    n = int(window.sum())
    if n == 0:
        return 0.0
    caught = int(flags[dilate(window, grace)[: flags.shape[0]]].sum())
    return 100.0 * min(caught, n) / n


def dilate(window: np.ndarray, steps: int) -> np.ndarray:
    """``window`` held open ``steps`` more steps after each of its steps."""
    cs = np.concatenate(([0], np.cumsum(window, dtype=np.int64)))
    i = np.arange(len(window))
    return (cs[i + 1] - cs[np.maximum(i - steps, 0)]) > 0


@dataclass(frozen=True)
class RedTeamConfig:
    """One red-team campaign: which defences, where, what harm, and how much search."""

    defences: tuple[str, ...]
    envs: tuple[Environment, ...]
    objective: Objective = "safety"
    stealth: bool = False
    budget: int = 200  # drives per environment, defence and method
    optimizer: str = "TwoPointsDE"
    seed: int = 0
    world: WorldConfig = field(default_factory=WorldConfig)
    duration_s: float = 300.0
    population: int = 50
    model: Path | None = None
    lead: Any = None  # a recorded LeaderTrajectory to drive behind instead of each env's own

    def __post_init__(self) -> None:
        if self.objective not in ("safety", "efficiency"):
            raise ValueError(f"objective: got {self.objective!r}; expected safety or efficiency")
        if not self.defences:
            raise ValueError("defences: give at least one strategy")
        if len(set(self.defences)) != len(self.defences):
            raise ValueError(f"defences: got {list(self.defences)}; each at most once")
        if not self.envs:
            raise ValueError("envs: give at least one environment")
        if self.budget < 1:
            raise ValueError(f"budget: got {self.budget}; must be at least 1")
        if self.population < 1:
            raise ValueError(f"population: got {self.population}; must be at least 1")
        if self.world.rows_per_scenario > 1:
            raise ValueError("world: the red team attacks the ego's link and scores the ego; "
                             "give a world where the strategy drives the ego alone "
                             "(strategy_drives 'ego')")


def _optimizer(name: str, seed: int, budget: int, workers: int) -> Any:
    import nevergrad as ng

    from raccon.redteam.space import parametrization

    try:
        cls = ng.optimizers.registry[name]
    except KeyError:
        close = [n for n in ng.optimizers.registry if n.lower() == name.lower()]
        hint = f" (did you mean {close[0]}?)" if close else ""
        raise ValueError(f"optimizer: got {name!r}; not a nevergrad optimizer{hint}; for "
                         "example TwoPointsDE, NGOpt, CMA, PortfolioDiscreteOnePlusOne, "
                         "RandomSearch") from None
    try:
        return cls(parametrization=parametrization(seed), budget=budget, num_workers=workers)
    except Exception as err:  # a missing optional package, a space it cannot take, ...
        raise ValueError(f"optimizer: {name!r} cannot run this search "
                         f"({type(err).__name__}: {err})") from None


def check_optimizer(name: str, budget: int, workers: int) -> None:
    """Refuse, before any drive, an optimizer that cannot run this search: one the registry
    lacks, or one that fails to build or to take a first ask and tell (some of nevergrad's
    need packages it does not install, some refuse a space or a budget)."""
    opt = _optimizer(name, 0, budget, workers)
    try:
        cand = opt.ask()
        opt.tell(cand, 0.0)
    except Exception as err:  # the library's own exceptions vary by algorithm
        raise ValueError(f"optimizer: {name!r} cannot run this search "
                         f"({type(err).__name__}: {err})") from None


def attack_name(defence: str, env: str, method: str, index: int) -> str:
    """The name an evaluated attack has in the world, ``search.parquet`` and ``worst.yaml``
    (the world seeds an attack's random draws with its name, so a replay keeps it)."""
    return f"redteam {defence} {env} {method} {index:05d}"


def parse_defence(name: str) -> tuple[str, str | None]:
    """``NAME`` or ``NAME[PREDICTOR]`` (as evaluate's columns): the strategy and predictor."""
    base, bracket, rest = name.partition("[")
    if bracket and (not rest.endswith("]") or len(rest) < 2):
        raise ValueError(f"defence {name!r}: expected NAME or NAME[PREDICTOR]")
    return base, rest[:-1] if bracket else None


def thresholds(strategy: Any, envs: Sequence[Environment], stealth: bool
               ) -> dict[str, float | None]:
    """Per environment, the defence's Comparator threshold (m/s^2) that a white-box stealthy
    attacker reads from the bundle; None for a black-box attacker or a defence without one."""
    bundle = getattr(strategy, "bundle", None)
    if not stealth or bundle is None:
        return {e.name: None for e in envs}
    try:
        table = bundle.thresholds(strategy.predictor)
    except KeyError:
        raise ValueError(f"bundle {bundle.version} has no predictor "
                         f"{strategy.predictor!r}") from None
    missing = [e.name for e in envs if e.name not in table]
    if missing:
        raise ValueError(f"bundle {bundle.version} has no {strategy.predictor} threshold for "
                         f"environment(s) {', '.join(missing)}")
    return {e.name: float(table[e.name]) for e in envs}


@dataclass
class _Track:
    """One optimiser's search in one environment."""

    env: Environment
    method: str
    optimizer: Any
    asked: int = 0
    best: float = -math.inf


@dataclass(frozen=True)
class Defences:
    """Builds a fresh defence by name (``NAME`` or ``NAME[PREDICTOR]``, as evaluate's columns)
    with the bundle at ``model``. Picklable, so each worker process builds its own (and loads
    the bundle once)."""

    model: Path | None = None

    def __call__(self, name: str) -> Any:
        from raccon.world.strategies import make_strategy

        base, predictor = parse_defence(name)
        bundle = None if self.model is None else _bundle(str(self.model))
        return make_strategy(base, model=bundle, predictor=predictor)


def _bundle(path: str) -> Any:
    """The bundle at ``path``, loaded once per process while its ``bundle.json`` is unchanged
    (a bundle rewritten in place is loaded again)."""
    meta = Path(path) / "bundle.json"
    try:
        stamp = meta.stat().st_mtime_ns
    except OSError:
        stamp = None  # load_bundle says what is wrong
    return _load_bundle(str(Path(path).resolve()), stamp)


@functools.lru_cache(maxsize=4)
def _load_bundle(path: str, stamp: int | None) -> Any:
    from raccon.onboard.bundle import load_bundle

    return load_bundle(path)


def drive(scenarios: Sequence[Scenario], make_strategy: Callable[[str], Any], defence: str,
          world: WorldConfig, duration_s: float) -> list[tuple[Outcome, float]]:
    """Drive ``scenarios`` with a fresh ``defence``: each one's outcome and steps driven (one
    shard of a generation's batch; results do not depend on the shard, see
    :mod:`raccon.world.executor`)."""
    res = simulate(scenarios, make_strategy(defence), world, duration_s)
    return list(zip(outcomes(res), res.metrics[:, lay.K_STEPS].tolist(), strict=True))


def run_redteam(cfg: RedTeamConfig, make_strategy: Callable[[str], Any],
                progress: Callable[[float], None] | None = None,
                workers: int | Shards = 1) -> dict[str, Any]:
    """Search every defence of ``cfg``; ``make_strategy(name)`` builds a fresh strategy.

    With ``workers`` above 1 each generation's batch is split over that many processes
    (``make_strategy`` must then be picklable, a :class:`Defences`); the rows are the same,
    bit for bit, as with one, apart from the ``timing``.

    Returns ``{"config": ..., "rows": [one dict per evaluated attack], "benign": {defence:
    {env: Outcome}}, "timing": {defence: {method: seconds}}}``: a method's seconds are its
    optimiser's own (ask, decode, tell) plus its share of each batch's simulation, by steps.
    """
    with shards(workers) as pool:
        return _search(cfg, make_strategy, progress, pool)


def _search(cfg: RedTeamConfig, make_strategy: Callable[[str], Any],
            progress: Callable[[float], None] | None, shards: Shards) -> dict[str, Any]:
    from raccon.redteam.space import decode, to_point

    rows: list[dict[str, Any]] = []
    benign: dict[str, dict[str, Outcome]] = {}
    timing: dict[str, dict[str, float]] = {}
    gens = math.ceil(cfg.budget / cfg.population)
    total = gens * len(cfg.defences)
    done = 0
    for defence in cfg.defences:
        probe = make_strategy(defence)
        units = thresholds(probe, cfg.envs, cfg.stealth)
        tracks = [_Track(env, method, _optimizer(
            cfg.optimizer if method == "search" else RANDOM_OPTIMIZER,
            _track_seed(cfg.seed, env, method), cfg.budget, cfg.population))
            for env in cfg.envs for method in METHODS]
        res = simulate([Scenario(env, None, cfg.seed, cfg.lead) for env in cfg.envs],
                       make_strategy(defence), cfg.world, cfg.duration_s)
        benign[defence] = dict(zip((e.name for e in cfg.envs), outcomes(res), strict=True))
        timing[defence] = {m: 0.0 for m in METHODS}
        for gen in range(gens):
            batch: list[tuple[_Track, Any, dict[str, Any], AttackSpec]] = []
            for tr in tracks:
                t_ask = time.perf_counter()
                for _ in range(min(cfg.population, cfg.budget - tr.asked)):
                    cand = tr.optimizer.ask()
                    name = attack_name(defence, tr.env.name, tr.method, tr.asked)
                    point = to_point(cand.value)
                    spec = decode(point, name, cfg.duration_s, units[tr.env.name])
                    batch.append((tr, cand, point, spec))
                    tr.asked += 1
                timing[defence][tr.method] += time.perf_counter() - t_ask
            # both methods' populations in one batch: time each method by its share of steps
            t0 = time.perf_counter()
            driven = shards.map(drive, [Scenario(tr.env, spec, cfg.seed, cfg.lead)
                                        for tr, _, _, spec in batch],
                                make_strategy, defence, cfg.world, cfg.duration_s)
            elapsed = time.perf_counter() - t0
            total_steps = max(sum(n for _, n in driven), 1.0)
            for (tr, cand, point, spec), (out, n) in zip(batch, driven, strict=True):
                score = out.score(cfg.objective, cfg.stealth)
                t_tell = time.perf_counter()
                guide = out.guide(cfg.objective, cfg.stealth)
                tr.optimizer.tell(cand, -guide)  # nevergrad minimises
                timing[defence][tr.method] += time.perf_counter() - t_tell
                tr.best = max(tr.best, score)
                timing[defence][tr.method] += elapsed * float(n) / total_steps
                rows.append({
                    "defence": defence, "env": tr.env.name, "method": tr.method,
                    "generation": gen, "index": int(spec.name.rsplit(" ", 1)[1]),
                    "name": spec.name, "score": float(score), "guide": float(guide),
                    "harm": float(out.harm(cfg.objective)),
                    "collided": out.collided, "collision_time_s": out.collision_time_s,
                    "thw_min_s": out.thw_min_s, "thw_mean_s": out.thw_mean_s,
                    "below_0.55_pct": out.below_pct,
                    "above_0.75_pct": out.above_pct, "slow_pct": out.slow_pct,
                    "flagged_pct": out.flagged_pct,
                    "attack_start_s": out.attack_start_s,
                    "point": json.dumps(point, sort_keys=True),
                    "attack": json.dumps(spec.model_dump(mode="json", exclude_none=True)),
                })
            done += 1
            if progress is not None:
                progress(done / total)
    return {"config": cfg, "rows": rows, "benign": benign, "timing": timing}


def _track_seed(seed: int, env: Environment, method: str) -> int:
    """Each optimiser's own seed, the same for every defence: random search draws the same
    points against each of them, and the search starts from the same first population (the
    same attacks, unless a stealthy attacker reads different thresholds)."""
    ss = np.random.SeedSequence([seed, env.index, METHODS.index(method), 7])
    return int(ss.generate_state(1)[0])

