"""Gymnasium environments over the closed-loop world: train an RL defender or attacker.

``view="defender"``: the agent is the ego's controller. Its observation is what the ego's
sensors and its V2V receiver tell it (radar gap and the predecessor's speed, its own speed
and acceleration, the predecessor's reported acceleration and speed, the message's age,
whether V2V is silent, the road's braking limit); its action, in [-1, 1], is the desired
acceleration in units of ``max_accel_mps2`` (10 m/s^2; the actuator then limits what the
road and the engine allow), held for ``decision_s``. Each episode draws an environment from
``envs`` and, with probability ``1 - benign_share``, an attack from ``attacks``, which the
world's attacker then carries out on the ego's link: the agent must keep the CACC gap
whatever the messages say.

``view="attacker"``: the agent is on the ego's V2V link. Its action, in [-1, 1], is the bias
it adds, in units of ``max_bias_mps2`` (10 m/s^2), to the acceleration of every message from
the predecessor sent in the next ``decision_s`` (changed in flight; 0 lets the message
through untouched; tampered messages are marked, so the world's detection and tampering
metrics count them); the ego is driven by ``defender`` (``naive_cacc`` by default, or
``raccon`` with ``model``). Its observation is what an eavesdropper next to the road sees:
the gap, both speeds, the predecessor's true acceleration and the bias it last sent.

Rewards are per decision, from the world's own THW metrics over the control steps of the
decision (time in the CACC band 0.55-0.75 s, below it, above it, and a collision):

- defender: ``band - 2 below - 1 above`` (shares of the decision's steps), ``-100`` on a
  collision (the episode ends); minus ``comfort * |a - a_prev|``;
- attacker: the defender's, negated (``2 below + above - band``, ``+100`` on the ego's
  collision), minus ``cost * |action|`` (a conspicuous forgery costs).

An episode ends on a collision (``terminated``) or after ``episode_s`` (``truncated``).
:class:`CaccVectorEnv` holds ``num_envs`` such drives, each with its own clock (so one that
ended is reset on the next step, Gymnasium's ``NEXT_STEP`` autoreset, while the others drive
on); :class:`CaccEnv` is one, and drives a given scenario with ``reset(options={"env": ...,
"attack": ..., "seed": ...})``. Both are seeded through ``reset(seed=...)``: an episode's
environment, attack and world seed come from the env's generator, and the drive itself from
the world's keyed random numbers, so a seed reproduces the episodes bit for bit.

    import gymnasium as gym
    import raccon.rl  # registers raccon/CACC-v0
    env = gym.make("raccon/CACC-v0", view="defender", envs="all")
    vec = gym.make_vec("raccon/CACC-v0", num_envs=16, vectorization_mode="vector_entry_point")
"""

from __future__ import annotations

import numbers
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from raccon.attacks.spec import AttackSpec, Campaign, campaign_from
from raccon.world import engine
from raccon.world import layout as lay
from raccon.world.config import WorldConfig
from raccon.world.control import G_MIN_M, T_GAP_CACC_S
from raccon.world.environments import Environment, parse_env_list
from raccon.world.simulation import Scenario, advance_rows, build_batch
from raccon.world.strategies import LawStrategy, Strategy, StrategyContext, make_strategy

View = Literal["defender", "attacker"]

#: the defender's observation: (what the ego knows, its bound)
DEFENDER_OBS = (("gap_m", lay.O_GAP, 0.0, 1000.0), ("pred_speed_mps", lay.O_VP, 0.0, 80.0),
                ("ego_speed_mps", lay.O_VE, 0.0, 80.0), ("ego_accel_mps2", lay.O_AE, -20.0, 20.0),
                ("v2v_accel_mps2", lay.O_V2V_A, -100.0, 100.0),
                ("v2v_speed_mps", lay.O_V2V_V, 0.0, 80.0),
                ("v2v_age_s", lay.O_V2V_AGE, 0.0, 60.0), ("v2v_silent", lay.O_NO_COMM, 0.0, 1.0),
                ("d_max_mps2", lay.O_D_MAX, 0.0, 15.0))
#: the attacker's observation, from the true state and its own last bias
ATTACKER_OBS = ("gap_m", "pred_speed_mps", "ego_speed_mps", "pred_accel_mps2", "last_bias_mps2")
_ATT_LOW = np.array([0.0, 0.0, 0.0, -20.0, -100.0])
_ATT_HIGH = np.array([1000.0, 80.0, 80.0, 20.0, 100.0])
COLLISION_REWARD = 100.0


@dataclass
class _Drive:
    """One drive's scenario and state; its engine state is row ``i`` of the shared arrays."""

    scenario: Scenario
    a_prev: float = 0.0
    strategy: Strategy | None = None


class _Drives:
    """``n`` drives of the world stepped side by side, each with its own clock: the one
    implementation under :class:`CaccEnv` and :class:`CaccVectorEnv`."""

    def __init__(self, n: int, view: View = "defender", envs: str = "highway-day-clear",
                 attacks: str | Campaign | None = "builtin:taxonomy", benign_share: float = 0.2,
                 defender: str = "naive_cacc", model: str | Path | None = None,
                 episode_s: float = 60.0, decision_s: float = 0.1, max_bias_mps2: float = 10.0,
                 max_accel_mps2: float = 10.0, comfort: float = 0.01, cost: float = 0.05,
                 world: WorldConfig | None = None) -> None:
        if view not in ("defender", "attacker"):
            raise ValueError(f"view: got {view!r}; expected defender or attacker")
        self.view: View = view
        self.world = world or WorldConfig()
        if self.world.strategy_drives == "all":
            raise ValueError("world.strategy_drives: the RL interface drives the ego alone")
        self.env_list: list[Environment] = parse_env_list(envs)
        # attacks and benign_share: the defender's view (the attacker's attack is the agent)
        self.attacks: list[AttackSpec] = (resolve_campaign(attacks).attacks
                                          if view == "defender" and attacks is not None else [])
        _check("benign_share", benign_share, 0.0, 1.0)
        self.benign_share = benign_share if self.attacks else 1.0
        dt = self.world.dt_s
        _check("decision_s", decision_s, dt, 60.0, f"at least the control period {dt} s, ")
        self.every = int(round(decision_s / dt))
        self.decision_s = self.every * dt
        _check("episode_s", episode_s, self.decision_s, 3600.0, "at least decision_s, ")
        self.episode_s = episode_s
        _check("max_bias_mps2", max_bias_mps2, 1e-3, 100.0)
        _check("max_accel_mps2", max_accel_mps2, 1e-3, 100.0)
        self.max_bias, self.max_accel = max_bias_mps2, max_accel_mps2
        _check("comfort", comfort, 0.0, 1e6)
        _check("cost", cost, 0.0, 1e6)
        self.comfort, self.cost = comfort, cost
        self.defender = defender
        self.model: Any = None
        if model is not None:
            if view != "attacker" or defender == "naive_cacc":
                raise ValueError(f"model: got {str(model)!r}, but only the attacker's view "
                                 "with a defender that uses a bundle (raccon) reads one")
            from raccon.onboard.bundle import load_bundle

            self.model = load_bundle(model)  # once, not at every episode
        if view == "attacker":  # fail early on a bad defender
            self._defender()
        self.n = n
        self.n_steps = int(round(episode_s / dt))
        self.drives: list[_Drive | None] = [None] * n
        self.arr: dict[str, np.ndarray] = {}  # built at the first reset
        self.k = np.zeros(n, np.int64)  # each drive's clock: its next control step
        self.bias = np.zeros(n)  # the attacker's bias, m/s^2
        self.a_des = np.zeros(n)  # the commanded accelerations of this step
        self.fast = np.zeros(n)  # the defender's request for the radar at F_max
        self._law = (LawStrategy("cacc") if view == "attacker" and defender == "naive_cacc"
                     else None)

    # -- spaces
    def observation_space(self) -> gym.spaces.Box:
        if self.view == "defender":
            low = np.array([b[2] for b in DEFENDER_OBS])
            high = np.array([b[3] for b in DEFENDER_OBS])
        else:
            low, high = _ATT_LOW, _ATT_HIGH
        return gym.spaces.Box(low, high, dtype=np.float64)

    def action_space(self) -> gym.spaces.Box:
        return gym.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float64)

    # -- episodes
    def _defender(self) -> Strategy:
        opts = {"model": self.model} if self.model is not None else {}
        name = "law" if self.defender == "naive_cacc" else self.defender  # step by step
        strat = make_strategy(name, **opts)
        if strat.law_code is not None:
            raise ValueError(f"defender: {self.defender!r} runs as a compiled law only; "
                             "give naive_cacc, raccon (with model) or another step-by-step "
                             "strategy")
        return strat

    def reset(self, i: int, rng: np.random.Generator, scenario: Scenario | None = None
              ) -> np.ndarray:
        """A new episode in drive ``i``: its scenario (drawn from ``rng`` unless given), its
        engine state built as the world builds a batch of one, into row ``i``; its first
        observation."""
        if scenario is None:
            env = self.env_list[int(rng.integers(len(self.env_list)))]
            attack = None
            if self.attacks and rng.random() >= self.benign_share:
                attack = self.attacks[int(rng.integers(len(self.attacks)))]
            scenario = Scenario(env, attack, int(rng.integers(2**31 - 1)))
        env = scenario.env
        strategy = (self._defender() if self.view == "attacker" and self._law is None
                    else None)
        gap = (strategy.equilibrium_gap_m if strategy is not None
               else lambda v, _d: G_MIN_M + T_GAP_CACC_S * v)  # CACC's, the law's too
        one = build_batch([scenario], self.world, self.episode_s, gap)
        if not self.arr:  # the shared arrays: row i is drive i, its leader trajectory too
            self.arr = {k: np.zeros((self.n, *v.shape[1:]), v.dtype) for k, v in one.items()}
            self.arr["OBS"] = np.zeros((self.n, lay.N_O))
            self.arr["T"] = np.zeros((self.n, 0, lay.N_T))
            self.arr["L"] = np.zeros((self.n, 0, lay.N_L))
        for key, value in one.items():
            self.arr[key][i] = value[0]
        self.arr["P"][i, lay.P_TRACE] = i
        self.arr["OBS"][i] = 0.0
        self.k[i] = 0
        self.bias[i] = 0.0
        self.fast[i] = 0.0
        if strategy is not None:
            strategy.start(StrategyContext(batch_size=1, n_steps=self.n_steps,
                                           dt_s=self.world.dt_s, envs=(env.name,)))
        self.drives[i] = _Drive(scenario, strategy=strategy)
        self._sense(np.array([i]))
        return self._obs(np.array([i]))[0]

    def step(self, rows: np.ndarray, actions: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """One decision of drives ``rows`` (ascending; each running), ``actions`` in [-1, 1]:
        their observations, rewards, terminations (a collision) and truncations (the end of
        the episode). Drives on the same clock step in one call of the engine."""
        K = self.arr["K"]
        cols = np.array([lay.K_BAND, lay.K_BELOW, lay.K_ABOVE])
        before = K[np.ix_(rows, cols)]
        u = np.clip(np.nan_to_num(np.asarray(actions, np.float64), nan=0.0), -1.0, 1.0)
        a = u * self.max_accel
        if self.view == "attacker":
            self.bias[rows] = u * self.max_bias
        self.a_des[rows] = a
        steps = np.zeros(len(rows))
        for _ in range(self.every):
            live = (self.k[rows] < self.n_steps) & (K[rows, lay.K_COLLIDED] == 0.0)
            if not live.any():
                break
            now = rows[live]
            if self.view == "attacker" and self._law is not None:
                # naive CACC: a law of each row alone, so one call for every drive
                self.a_des[now] = self._law.act(self.arr["OBS"][now])
            elif self.view == "attacker":  # each defender on its own observation, as in
                for r in now:             # simulate(): its command, its radar request
                    d = self.drives[r]
                    assert d is not None and d.strategy is not None
                    self.a_des[r] = np.asarray(d.strategy.act(self.arr["OBS"][r:r + 1]),
                                               dtype=np.float64)[0]
                    fast = d.strategy.radar_fast()
                    self.fast[r] = 0.0 if fast is None else float(np.asarray(fast)[0])
            for lo, hi in self._groups(now):
                self._advance(lo, hi, engine.PHASE_ACT)
            self.k[now] += 1
            steps[live] += 1
            self._sense(now[self.k[now] < self.n_steps])
        # shares of the THW samples of the decision (the last step of an episode senses none)
        counts = K[np.ix_(rows, cols)] - before
        shares = counts / np.maximum(counts.sum(axis=1), 1.0)[:, None]
        collided = K[rows, lay.K_COLLIDED] != 0.0
        score = (shares[:, 0] - 2.0 * shares[:, 1] - shares[:, 2]
                 - np.where(collided, COLLISION_REWARD, 0.0))
        prev = np.array([d.a_prev for d in (self.drives[r] for r in rows) if d is not None])
        if self.view == "defender":
            reward = score - self.comfort * np.abs(a - prev)
        else:
            reward = -score - self.cost * np.abs(u)
        for r, ar in zip(rows, a, strict=True):
            d = self.drives[r]
            assert d is not None
            d.a_prev = float(ar)
        truncated = ~collided & (self.k[rows] >= self.n_steps)
        return self._obs(rows), reward, collided, truncated

    def info(self, i: int) -> dict[str, Any]:
        d = self.drives[i]
        assert d is not None
        return {"env": d.scenario.env.name, "attack": d.scenario.attack_name,
                "seed": d.scenario.seed, "t_s": float(self.k[i] * self.world.dt_s),
                "collision": bool(self.arr["K"][i, lay.K_COLLIDED] != 0.0)}

    # -- the engine, one control step in two halves (the world's step-by-step path)
    def _groups(self, rows: np.ndarray) -> list[tuple[int, int]]:
        """``rows`` (ascending) as runs of consecutive rows on the same clock: ``[lo, hi)``."""
        if rows.size == 0:
            return []
        cut = np.flatnonzero((np.diff(rows) != 1) | (np.diff(self.k[rows]) != 0)) + 1
        starts = np.concatenate([[0], cut])
        ends = np.concatenate([cut, [rows.size]])
        return [(int(rows[s]), int(rows[e - 1]) + 1) for s, e in zip(starts, ends, strict=True)]

    def _advance(self, lo: int, hi: int, phase: int) -> None:
        advance_rows(self.arr, int(self.k[lo]), int(self.k[lo]) + 1, self.a_des, self.fast,
                     self.world.dt_s, 0, 0, phase, rows=(lo, hi))

    def _sense(self, rows: np.ndarray) -> None:
        if self.view == "attacker":
            self._tamper(rows[self.bias[rows] != 0.0])
        for lo, hi in self._groups(rows):
            self._advance(lo, hi, engine.PHASE_SENSE)

    def _tamper(self, rows: np.ndarray) -> None:
        """The bias onto each genuine message from the predecessor that has just entered
        the ego's queue (it is in flight for 10 ms or more, so the first step that sees it
        comes before its arrival), once: the message is then marked tampered."""
        if rows.size == 0:
            return
        ego = self.world.ego
        q = self.arr["Q"][rows, ego]  # a copy (rows picked), written back below
        fresh = ((q[:, :, lay.M_ACTIVE] != 0.0) & (q[:, :, lay.M_TAMPERED] == 0.0)
                 & (q[:, :, lay.M_SENDER] == float(ego - 1)))
        if fresh.any():
            acc = q[:, :, lay.M_ACCEL]
            np.add(acc, self.bias[rows][:, None], out=acc, where=fresh)  # the fresh only
            q[:, :, lay.M_ACCEL] = acc
            q[:, :, lay.M_TAMPERED] = np.where(fresh, 1.0, q[:, :, lay.M_TAMPERED])
            q[:, :, lay.M_ATTACK] = np.where(fresh, 1.0, q[:, :, lay.M_ATTACK])
            self.arr["Q"][rows, ego] = q

    def _obs(self, rows: np.ndarray) -> np.ndarray:
        if self.view == "defender":
            raw = self.arr["OBS"][np.ix_(rows, np.array([c for _, c, _, _ in DEFENDER_OBS]))]
            low = np.array([b[2] for b in DEFENDER_OBS])
            high = np.array([b[3] for b in DEFENDER_OBS])
        else:
            V, ego = self.arr["V"][rows], self.world.ego
            length = self.arr["P"][rows, lay.P_LENGTH]
            raw = np.stack([V[:, ego - 1, lay.V_X] - V[:, ego, lay.V_X] - length,
                            V[:, ego - 1, lay.V_V], V[:, ego, lay.V_V], V[:, ego - 1, lay.V_A],
                            self.bias[rows]], axis=1)
            low, high = _ATT_LOW, _ATT_HIGH
        # no message yet (NaN) reads as 0; a collision's negative gap as 0
        return np.clip(np.nan_to_num(raw, nan=0.0, posinf=0.0, neginf=0.0), low, high)


def resolve_campaign(attacks: str | Campaign) -> Campaign:
    """A campaign, or its file or ``builtin:NAME`` (as ``--attacks`` takes it)."""
    if isinstance(attacks, Campaign):
        return attacks
    return campaign_from(attacks)


def _check(name: str, value: float, low: float, high: float, what: str = "") -> None:
    """An error naming the option unless ``low <= value <= high`` (NaN never is)."""
    if isinstance(value, bool | np.bool_) or not isinstance(value, numbers.Real) or not (
            low <= value <= high):
        raise ValueError(f"{name}: got {value!r}; expected {what}{low:g} to {high:g}")


class CaccEnv(gym.Env[np.ndarray, np.ndarray]):
    """One drive (see the module): ``gym.make("raccon/CACC-v0", view=..., ...)``."""

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, **options: Any) -> None:
        self._d = _Drives(1, **options)
        self._running = False
        self.observation_space = self._d.observation_space()
        self.action_space = self._d.action_space()

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        obs = self._d.reset(0, self.np_random, self._scenario(options))
        self._running = True
        return obs, self._d.info(0)

    def _scenario(self, options: dict[str, Any] | None) -> Scenario | None:
        """``options={"env": NAME, "attack": NAME or None, "seed": N}``: drive that scenario
        (an attack named from ``attacks``); without options, one is drawn."""
        if not options:
            return None
        unknown = set(options) - {"env", "attack", "seed"}
        if unknown:
            raise ValueError(f"reset options: got {sorted(unknown)}; expected env, attack, "
                             "seed")
        d = self._d
        env = parse_env_list(str(options.get("env", d.env_list[0].name)))[0]
        name = options.get("attack")
        attack = None
        if name is not None and name != "benign":
            found = [a for a in d.attacks if a.name == name]
            if not found:
                raise ValueError(f"reset options: attack {name!r} is not among the attacks "
                                 f"({', '.join(a.name for a in d.attacks) or 'none'})")
            attack = found[0]
        seed = options.get("seed", 0)
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
            raise ValueError(f"reset options: seed {seed!r}; expected a whole number >= 0")
        return Scenario(env, attack, int(seed))

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if not self._running:
            raise RuntimeError("step: call reset first (before the first episode and after "
                               "one ends)")
        obs, rew, term, trunc = self._d.step(
            np.array([0]), np.asarray(action, dtype=np.float64).reshape(-1)[:1])
        self._running = not (term[0] or trunc[0])
        return obs[0], float(rew[0]), bool(term[0]), bool(trunc[0]), self._d.info(0)


class CaccVectorEnv(VectorEnv[np.ndarray, np.ndarray, np.ndarray]):
    """``num_envs`` drives (see the module), each reset on the step after it ends."""

    metadata: dict[str, Any] = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(self, num_envs: int = 8, **options: Any) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs: got {num_envs!r}; expected a whole number, at least 1")
        self.num_envs = num_envs
        self._d = _Drives(num_envs, **options)
        self.single_observation_space = self._d.observation_space()
        self.single_action_space = self._d.action_space()
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self._ended = np.zeros(num_envs, dtype=bool)
        self._rng = np.random.default_rng()

    def reset(self, *, seed: int | list[int] | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        if options:
            raise ValueError(f"reset options: got {sorted(options)}; the vector env draws "
                             "every drive's scenario (CaccEnv drives a given one)")
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        obs = np.stack([self._d.reset(i, self._rng) for i in range(self.num_envs)])
        self._ended[:] = False
        return obs, self._infos()

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                  np.ndarray, dict[str, Any]]:
        acts = np.asarray(actions, dtype=np.float64).reshape(self.num_envs, -1)[:, 0]
        obs = np.zeros((self.num_envs, self._d.observation_space().shape[0]))
        rew = np.zeros(self.num_envs)
        term = np.zeros(self.num_envs, dtype=bool)
        trunc = np.zeros(self.num_envs, dtype=bool)
        for i in np.flatnonzero(self._ended):  # NEXT_STEP autoreset: a new episode starts
            obs[i] = self._d.reset(int(i), self._rng)
        rows = np.flatnonzero(~self._ended)
        if rows.size:
            obs[rows], rew[rows], term[rows], trunc[rows] = self._d.step(rows, acts[rows])
        self._ended = term | trunc
        return obs, rew, term, trunc, self._infos()

    def _infos(self) -> dict[str, Any]:
        infos = [self._d.info(i) for i in range(self.num_envs)]
        return {key: np.array([x[key] for x in infos]) for key in infos[0]}
