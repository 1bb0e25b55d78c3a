"""The Gymnasium environments: Gymnasium's own checker, seeded episodes, the world's own
drive under a silent attacker, an attacker whose forgery makes naive CACC tailgate, and the
vectorised form's autoreset."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")

import raccon.rl  # noqa: E402  (registers raccon/CACC-v0)
from raccon.rl.env import CaccEnv, CaccVectorEnv  # noqa: E402
from raccon.world import layout as lay  # noqa: E402
from raccon.world.config import WorldConfig  # noqa: E402
from raccon.world.environments import parse_env_list  # noqa: E402
from raccon.world.simulation import Scenario, simulate  # noqa: E402
from raccon.world.strategies import LawStrategy, make_strategy  # noqa: E402


@pytest.mark.parametrize("view", ["defender", "attacker"])
def test_both_views_pass_gymnasiums_env_checker_without_a_warning(view: str) -> None:
    from gymnasium.utils.env_checker import check_env

    env = gym.make(raccon.rl.ENV_ID, view=view, episode_s=5.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped)


def _episode(env: CaccEnv, seed: int, policy: float) -> tuple[np.ndarray, np.ndarray]:
    obs, _ = env.reset(seed=seed)
    seen, rewards = [obs], []
    while True:
        obs, r, term, trunc, _ = env.step(np.array([policy]))
        seen.append(obs)
        rewards.append(r)
        if term or trunc:
            return np.array(seen), np.array(rewards)


def test_a_seed_gives_the_same_episode_bit_for_bit_and_another_seed_another() -> None:
    env = CaccEnv(view="attacker", envs="all", episode_s=8.0)
    a, ra = _episode(env, 5, 0.3)
    b, rb = _episode(env, 5, 0.3)
    c, _ = _episode(env, 6, 0.3)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(ra, rb)
    assert a.shape != c.shape or not np.array_equal(a, c)


def test_a_silent_attacker_leaves_the_worlds_own_drive_bit_for_bit() -> None:
    """Bias 0 steps the world as simulate() does with the same law, to the last bit."""
    env = CaccEnv(view="attacker", envs="suburban-day-rainy", episode_s=12.0)
    env.reset(seed=11)
    drive = env._d.drives[0]
    assert drive is not None
    while True:
        *_, term, trunc, _ = env.step(np.array([0.0]))
        if term or trunc:
            break
    ref = simulate([Scenario(drive.scenario.env, None, drive.scenario.seed)],
                   LawStrategy("cacc"), WorldConfig(), 12.0)
    np.testing.assert_array_equal(env._d.arr["K"], ref.metrics)
    assert env._d.arr["K"][0, lay.K_HELD_TAMPERED] == 0.0


def test_a_forged_acceleration_draws_naive_cacc_below_the_band_and_is_rewarded() -> None:
    env = CaccEnv(view="attacker", envs="highway-day-clear", episode_s=30.0)
    _, quiet = _episode(env, 2, 0.0)
    # +10 m/s^2: the predecessor seems to speed away, and the gap term holds the ego 1.6 m
    # closer (a smaller bias moves the CACC equilibrium by a few cm only)
    _, forged = _episode(env, 2, 1.0)
    drive = env._d.drives[0]
    assert drive is not None
    K = env._d.arr["K"][0]
    assert K[lay.K_BELOW] > 0.3 * K[lay.K_N_THW]  # most of the drive below 0.55 s
    assert K[lay.K_HELD_TAMPERED] > 0  # the world counts the tampered messages it held
    assert forged.sum() > quiet.sum() + 100.0


def test_the_defender_is_scored_by_the_band_and_a_collision_ends_its_episode() -> None:
    env = CaccEnv(view="defender", envs="highway-day-clear", attacks=None, episode_s=30.0)
    _, full_throttle = _episode(env, 0, 1.0)  # +10 m/s^2 asked: into the leader
    assert full_throttle[-1] < -50.0 and len(full_throttle) < 300  # ended early, penalised
    obs, info = env.reset(seed=0)
    assert info["attack"] == "benign"  # attacks=None: benign drives only
    names = [n for n, *_ in raccon.rl.env.DEFENDER_OBS]
    assert obs[names.index("v2v_silent")] == 1.0  # no message yet before the first step


def test_the_vector_env_is_n_drives_that_reset_on_the_step_after_they_end() -> None:
    single = CaccEnv(view="attacker", envs="city-day-clear", episode_s=1.0)
    vec = gym.make_vec(raccon.rl.ENV_ID, num_envs=3, vectorization_mode="vector_entry_point",
                       view="attacker", envs="city-day-clear", episode_s=1.0)
    assert isinstance(vec.unwrapped, CaccVectorEnv) and vec.observation_space.shape == (3, 5)
    obs, _ = vec.reset(seed=4)
    first, _ = single.reset(seed=4)  # drive 0 draws first from the same generator
    np.testing.assert_array_equal(obs[0], first)
    ends, rewards, clocks = [], [], []
    for _ in range(12):
        obs, rew, term, trunc, info = vec.step(np.full((3, 1), 0.5))
        ends.append(term | trunc)
        rewards.append(rew)
        clocks.append(info["t_s"])
        if len(ends) == 11:
            restarted = obs
    ends = np.array(ends)
    assert ends[9].all() and not ends[:9].any()  # 1 s = 10 decisions of 0.1 s, all truncated
    # NEXT_STEP: the step after the end is the reset, its reward 0, its clock at 0 and its
    # observation the new episode's first, whatever the action (SAME_STEP would step on)
    assert not ends[10].any() and (rewards[10] == 0.0).all() and (clocks[10] == 0.0).all()
    assert (clocks[11] > 0.0).all()
    assert restarted[:, -1].tolist() == [0.0, 0.0, 0.0]  # no bias sent yet in the new episode
    with pytest.raises(ValueError, match="num_envs: got 0"):
        CaccVectorEnv(num_envs=0)
    with pytest.raises(ValueError, match=r"reset options: got \['env'\]; the vector env"):
        vec.reset(options={"env": "city-day-clear"})


def test_the_last_decision_of_an_episode_is_scored_like_the_others() -> None:
    """The episode's last step senses nothing: its decision's shares are of what it saw."""
    env = CaccEnv(view="attacker", envs="highway-day-clear", episode_s=3.0, cost=0.0)
    _, rewards = _episode(env, 0, 0.0)  # naive CACC, benign: in the band throughout
    assert len(rewards) == 30 and np.all(rewards == -1.0)


@pytest.mark.parametrize(("option", "value", "message"), [
    ("view", "referee", "view: got 'referee'"),
    ("episode_s", 0.0, "episode_s: got 0.0"),
    ("benign_share", 1.5, "benign_share: got 1.5"),
    ("max_bias_mps2", float("nan"), "max_bias_mps2: got nan"),
    ("decision_s", float("nan"), "decision_s: got nan"),
    ("decision_s", -3.0, "decision_s: got -3.0; expected at least the control period"),
    ("comfort", -1.0, "comfort: got -1.0"),
    ("cost", float("nan"), "cost: got nan"),
    ("model", "some/dir", "model: got 'some/dir', but only the attacker's view with a "
                          "defender that uses a bundle"),
    ("envs", "moon-base", "moon-base"),
    ("defender", "acc", "defender: 'acc' runs as a compiled law only"),
])
def test_a_bad_option_is_refused_naming_it(option: str, value: object, message: str) -> None:
    opts = {"view": "attacker", option: value}
    with pytest.raises(ValueError, match=message):
        CaccEnv(**opts)


def test_the_registered_id_imports_the_package_itself() -> None:
    env = gym.make("raccon.rl:raccon/CACC-v0", view="defender", envs=",".join(
        e.name for e in parse_env_list("all")[:2]), episode_s=2.0)
    names = [e.name for e in parse_env_list("all")[:2]]
    seen = set()
    for seed in range(12):
        obs, info = env.reset(seed=seed)
        assert env.observation_space.contains(obs)
        seen.add(info["env"])
    assert seen == set(names)  # drawn from the two given, both drawn


def test_the_attacker_meets_raccon_from_a_bundle_loaded_once(tmp_path: Path) -> None:
    from tests.onboard.conftest import write_bundle

    bundle = write_bundle(tmp_path / "m")
    env = CaccEnv(view="attacker", defender="raccon", model=str(bundle), episode_s=3.0)
    loaded = env._d.model
    obs, rew = _episode(env, 0, 0.5)
    _episode(env, 1, 0.5)
    assert env._d.model is loaded  # one bundle for every episode
    assert np.isfinite(rew).all() and len(rew) == 30
    drive = env._d.drives[0]
    assert drive is not None and drive.strategy is not None
    assert drive.strategy.name == "raccon"
    from raccon.onboard.bundle import BundleError

    # a silent attacker: RACCON drives exactly as simulate() drives it (its radar requests
    # included), under an attack the world carries out... here none: the agent is silent
    env.reset(seed=3)
    scenario = env._d.drives[0].scenario
    while True:
        *_, term, trunc, _ = env.step(np.array([0.0]))
        if term or trunc:
            break
    ref = simulate([scenario], make_strategy("raccon", model=bundle), WorldConfig(), 3.0)
    np.testing.assert_array_equal(env._d.arr["K"], ref.metrics)
    with pytest.raises(BundleError, match="not a model bundle"):
        CaccEnv(view="attacker", defender="raccon", model=str(tmp_path / "none"))


def test_drives_stepped_together_give_what_each_gives_alone() -> None:
    """Drives on one clock share one engine call; one that crashed restarts on its own
    clock. Each episode is, bit for bit, what the same scenario gives as the only drive."""
    opts = dict(view="defender", envs="all", attacks="builtin:demo", episode_s=6.0)
    vec = CaccVectorEnv(num_envs=3, **opts)
    vec.reset(seed=9)
    # drive 0 floors it and crashes, then restarts; drives 1 and 2 mostly coast
    rng = np.random.default_rng(1)
    actions = np.stack([np.ones(60), rng.uniform(-0.05, 0.05, 60),
                        rng.uniform(-0.05, 0.05, 60)], axis=1)[:, :, None]
    episodes: list[list[tuple[dict, list]]] = [[], [], []]
    for i in range(3):
        episodes[i].append((vec._d.info(i), []))
    for act in actions:
        obs, rew, term, trunc, _ = vec.step(act)
        for i in range(3):
            if not vec._d.k[i] and not (term[i] or trunc[i]):  # reset this step
                episodes[i].append((vec._d.info(i), []))
            else:
                episodes[i][-1][1].append((obs[i].copy(), rew[i], act[i]))
    assert len(episodes[0]) >= 2 and episodes[0][0][0]["collision"] is False
    assert len(set(vec._d.k.tolist())) > 1  # the clocks parted
    single = CaccEnv(**opts)
    compared = 0
    for drive in episodes:
        for info, steps in drive:
            single.reset(options={k: info[k] for k in ("env", "attack", "seed")})
            for obs, rew, act in steps:
                o, r, *_ = single.step(act)
                np.testing.assert_array_equal(o, obs)
                assert r == rew
                compared += 1
    assert compared > 150


def test_reset_options_name_a_scenario_or_are_refused() -> None:
    env = CaccEnv(view="defender", attacks="builtin:demo", episode_s=2.0)
    _, info = env.reset(options={"env": "city-night-snowy", "attack": "replay-5s", "seed": 4})
    assert (info["env"], info["attack"], info["seed"]) == ("city-night-snowy", "replay-5s", 4)
    with pytest.raises(ValueError, match="attack 'nope' is not among the attacks"):
        env.reset(options={"attack": "nope"})
    with pytest.raises(ValueError, match=r"reset options: got \['speed'\]"):
        env.reset(options={"speed": 3})
    with pytest.raises(ValueError, match="seed -1"):
        env.reset(options={"seed": -1})
