"""``aptrl/KS-v0``: the Gymnasium contract, determinism, validation, and the uncontrolled return."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import aptrl  # noqa: F401  (registers the ids)
from aptrl.envs.ks import KSEnv
from aptrl.solvers.ks import SimulationDiverged


@pytest.fixture(scope="module")
def env() -> KSEnv:
    return gym.make("aptrl/KS-v0").unwrapped


def test_check_env_passes(env):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env)
    # The only warnings allowed: the observation Box is unbounded, truthfully (the
    # field has no hard bound; on the attractor |u| < ~3).
    others = [w for w in caught if "infinity" not in str(w.message)]
    assert not others, [str(w.message) for w in others]


def test_make_after_import_registers_the_time_limit():
    made = gym.make("aptrl/KS-v0")
    assert made.spec.max_episode_steps == 400
    assert isinstance(made.unwrapped, KSEnv)
    assert made.observation_space.shape == (64,) and made.observation_space.dtype == np.float32
    assert made.action_space == gym.spaces.Box(-1.0, 1.0, (4,), np.float32)
    assert made.unwrapped.metadata["physics_keys"] == ("dissipation", "power")


def _rollout(seed: int, steps: int) -> list:
    env = gym.make("aptrl/KS-v0")
    env.action_space.seed(seed)
    obs, info = env.reset(seed=seed)
    trace = [(obs, info)]
    for _ in range(steps):
        trace.append(env.step(env.action_space.sample()))
    return trace


def test_same_seed_gives_identical_rollouts():
    first, second = _rollout(7, 10), _rollout(7, 10)
    assert first[0][1] == second[0][1]
    for a, b in zip(first, second, strict=True):
        np.testing.assert_array_equal(a[0], b[0])
        assert a[1:] == b[1:]
    assert _rollout(8, 0)[0][1] != first[0][1]  # another seed, another start state


def test_start_index_picks_the_bank_state(env):
    obs, info = env.reset(options={"start_index": 17})
    assert info["start_index"] == 17
    np.testing.assert_array_equal(obs, env.bank[17].astype(np.float32))
    with pytest.raises(ValueError, match="start_index"):
        env.reset(options={"start_index": len(env.bank)})


def test_reward_is_minus_dissipation_plus_power_and_action_scaling(env):
    env.reset(options={"start_index": 3})
    action = np.array([1.0, -0.5, 0.25, 2.0], dtype=np.float32)  # the last one is clipped
    obs, reward, terminated, truncated, info = env.step(action)
    assert reward == -(info["dissipation"] + info["power"])
    assert not terminated and not truncated
    # The env's step is the solver's step at a_phys = 0.5 * clip(action, -1, 1).
    expected = env.solver.step(env.bank[3], 0.5 * np.array([1.0, -0.5, 0.25, 1.0]))
    np.testing.assert_array_equal(obs, expected.u.astype(np.float32))
    assert info["power"] == expected.power


@pytest.mark.parametrize(
    ("action", "message"),
    [
        (np.zeros(3), "shape"),
        (np.zeros((1, 4)), "shape"),
        (np.array([0.0, np.nan, 0.0, 0.0]), "finite"),
        (np.array([0.0, 0.0, np.inf, 0.0]), "finite"),
    ],
)
def test_bad_actions_raise(env, action, message):
    env.reset(seed=0)
    with pytest.raises(ValueError, match=message):
        env.step(action)


def test_step_before_reset_raises():
    with pytest.raises(RuntimeError, match="reset"):
        KSEnv().step(np.zeros(4, dtype=np.float32))


def test_non_finite_state_raises_simulation_diverged(env):
    env.reset(seed=0)
    env._u = np.full(64, 1e200)  # no parameter of the scheme diverges this fast; force it
    with pytest.raises(SimulationDiverged):
        env.step(np.zeros(4, dtype=np.float32))


def test_uncontrolled_episodes_truncate_at_400_with_the_reference_return():
    # docs/physics.md, "Reference measurements": about -470 over 400 uncontrolled steps from attractor states.
    returns = []
    for start in (0, 85, 170):
        env = gym.make("aptrl/KS-v0")
        env.reset(options={"start_index": start})
        total, steps, truncated = 0.0, 0, False
        while not truncated:
            _, reward, terminated, truncated, _ = env.step(np.zeros(4, dtype=np.float32))
            assert not terminated
            total += reward
            steps += 1
        assert steps == 400
        returns.append(total)
    assert -520.0 < np.mean(returns) < -420.0, returns
