"""FinRay-v0 on a coarse grid and a short episode: action mapping, observation layout,
rewards against the step's physics, determinism, aborted simulations."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import aptrl  # noqa: F401
from aptrl.envs.rewards import reward_fn

FAST = {"cycles": 0.02, "steps_per_control": 5, "solver": {"cells_per_length": 16, "n_elements": 16}}


def make(**kw):
    return gym.make("aptrl/FinRay-v0", **{**FAST, **kw}).unwrapped


def test_episode_length_and_spaces():
    env = make()
    obs, _ = env.reset(seed=0)
    assert env.n_control == 4 and obs.shape == (112,) and env.action_space.shape == (1,)
    # the paper's defaults: 4 cycles at 2 Hz, dt 0.5 ms, n = 50 -> N = 80 control steps
    full = gym.make("aptrl/FinRay-v0", solver={"cells_per_length": 16, "n_elements": 16}).unwrapped
    assert full.n_control == 80 and full.n == 50
    with pytest.raises(ValueError, match="whole number of control steps"):
        make(cycles=0.0123)
    with pytest.raises(ValueError, match="solver"):
        make(solver={"no_such_field": 1})


def test_action_is_spread_evenly_over_the_numerical_steps():
    env = make()
    env.reset(seed=0)
    seen = []
    original = env.sim.step
    env.sim.step = lambda eps: (seen.append(eps), original(eps))[1]
    env.step(np.array([1.0], np.float32))
    env.step(np.array([-0.5], np.float32))
    bound = 3.14e-5 * env.n  # |a_i| < 3.14e-5 n (paper)
    expected = np.concatenate([bound * np.arange(1, 6) / 5, bound - 0.5 * bound * np.arange(1, 6) / 5])
    assert np.allclose(seen, expected)
    assert env.epsilon == pytest.approx(0.5 * bound)


def test_observation_layout():
    env = make()
    obs, _ = env.reset(seed=0)
    obs, *_ = env.step(np.array([1.0], np.float32))
    c = env.config
    u = env.sim.probe_u(env.probes)[:, 0] / c.inflow_speed
    assert np.allclose(obs[:104], u, atol=1e-6)
    s = np.linspace(0, c.length, 9)[1:]
    y = np.interp(s, env.sim.ray.s, env.sim.ray.positions[:, 1]) / c.length
    assert np.allclose(obs[104:], y, atol=1e-6)
    # probes: a 13 x 8 lattice from 0.25 L upstream to 1.5 L downstream, +-0.75 L across
    assert env.probes.shape == (104, 2)
    assert env.probes[:, 0].min() == pytest.approx(-0.25 * c.length)
    assert env.probes[:, 1].max() == pytest.approx(0.75 * c.length)


@pytest.mark.parametrize("reward", ["thrust", "lf", "gs", "efficiency_increment", "naive_ratio"])
def test_reward_is_the_named_function_of_the_step_physics(reward):
    env = make(reward=reward)
    env.reset(seed=0)
    total = 0.0
    for _ in range(env.n_control):
        _, r, terminated, truncated, info = env.step(np.array([0.7], np.float32))
        expected = reward_fn(reward)({k: np.array([info[k]]) for k in env.metadata["physics_keys"]})[0]
        assert r == pytest.approx(expected) and not terminated
        total += r
    assert truncated
    assert info["efficiency"] == pytest.approx(info["thrust_cum"] / info["power_cum"])
    if reward == "efficiency_increment":  # increments telescope to the episode efficiency
        assert total == pytest.approx(info["efficiency"])
    # coefficients: C_T = F_T / (0.5 rho v^2 L tau)
    c = env.config
    q = 0.5 * c.density * c.inflow_speed**2 * c.length * env.tau
    assert info["thrust"] == pytest.approx(info["thrust_physical"] / q)


def test_same_seed_same_rollout_and_check_env():
    from gymnasium.utils.env_checker import check_env

    runs = []
    for _ in range(2):
        env = make()
        obs, _ = env.reset(seed=3)
        traj = [obs]
        for a in (1.0, -1.0, 0.3):
            traj.append(env.step(np.array([a], np.float32))[0])
        runs.append(np.array(traj))
    assert np.array_equal(runs[0], runs[1])
    check_env(make(), skip_render_check=True)


def test_bad_actions_raise():
    env = make()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="one action"):
        env.step(np.zeros(2, np.float32))
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.nan], np.float32))


def test_diverged_simulation_truncates_with_a_reason():
    from aptrl.solvers.fsi.errors import SimulationDiverged

    env = make()
    obs0, _ = env.reset(seed=0)

    def boom(eps):
        raise SimulationDiverged(7, "cfl", 3.0, 0.8)

    env.sim.step = boom
    obs, r, terminated, truncated, info = env.step(np.array([1.0], np.float32))
    assert truncated and not terminated and r == 0.0
    assert "cfl" in info["aborted"] and np.array_equal(obs, obs0)


def test_baseline_prescribed_offsets():
    env = make()
    env.reset(seed=0, options={"epsilon": 0.001})
    assert env.epsilon == 0.001
    eps = np.linspace(0.001, 0.002, env.n)
    _, _, _, _, info = env.step_prescribed(eps)
    assert info["epsilon"] == pytest.approx(0.002)
    with pytest.raises(ValueError, match="offsets per control step"):
        env.step_prescribed(eps[:-1])


def test_periodic_start_is_generated_once_and_reused(tmp_path, monkeypatch):
    monkeypatch.setenv("APTRL_CACHE_DIR", str(tmp_path))
    env = make(start="periodic", periodic_cycles=0.01)
    obs1, _ = env.reset(seed=0)
    files = list(tmp_path.glob("finray_periodic_*.npz"))
    assert len(files) == 1
    assert env.sim.step_index == 10  # 0.01 cycles at 2 Hz, dt 0.5 ms
    other = make(start="periodic", periodic_cycles=0.01)  # a new env (another worker) loads the cache
    obs2, _ = other.reset(seed=0)
    assert np.array_equal(obs1, obs2)
    a, b = env.sim.get_state(), other.sim.get_state()  # the state read back from .npz is the same, bit for bit
    assert np.array_equal(a.flow.u, b.flow.u) and np.array_equal(a.ray.angles, b.ray.angles)
    assert a.step_index == b.step_index and a.flow.t == b.flow.t
    rest, _ = make().reset(seed=0)
    assert not np.array_equal(obs1, rest)


def test_reset_options_choose_distinct_fixed_starts(tmp_path, monkeypatch):
    """The dynamics ignore the seed, so distinct test starts come from reset options: from
    rest, and the flows after different numbers of unactuated cycles; each is the same every time."""
    monkeypatch.setenv("APTRL_CACHE_DIR", str(tmp_path))
    env = make()
    starts = [{}, {"start": "periodic", "periodic_cycles": 0.01}, {"start": "periodic", "periodic_cycles": 0.02}]
    first = [env.reset(seed=0, options=o)[0] for o in starts]
    env.reset(options=starts[1])
    assert env.sim.step_index == 10  # 0.01 cycles at 2 Hz, dt 0.5 ms
    again = [env.reset(seed=5, options=o)[0] for o in starts]
    for a, b in zip(first, again):
        assert np.array_equal(a, b)
    for i in range(3):
        for j in range(i):
            assert not np.array_equal(first[i], first[j]), (i, j)
    assert len(list(tmp_path.glob("finray_periodic_*.npz"))) == 2  # one cached flow per cycle count
    with pytest.raises(ValueError, match="unknown options.*'cycles'"):
        env.reset(options={"cycles": 1})
    with pytest.raises(ValueError, match="start must be 'rest' or 'periodic', got 'warm'"):
        env.reset(options={"start": "warm"})
    with pytest.raises(ValueError, match="periodic_cycles must be > 0"):
        env.reset(options={"start": "periodic", "periodic_cycles": 0})
    with pytest.raises(ValueError, match="needs start='rest'"):
        env.reset(options={"start": "periodic", "epsilon": 0.001})


def test_offset_is_bounded():
    env = make(epsilon_max=0.0002)  # less than one full action (3.14e-5 * 5 = 1.57e-4) x 2
    env.reset(seed=0)
    for _ in range(3):
        _, _, _, _, info = env.step(np.array([1.0], np.float32))
    assert info["epsilon"] == pytest.approx(0.0002)
    assert info["action_increment"] == pytest.approx(0.0)
    with pytest.raises(ValueError, match="epsilon_max"):
        make(epsilon_max=0.0)


def test_bad_test_start_options_are_refused_before_the_run(tmp_path):
    """A typo in eval.reset_options fails at once, naming the entry, not in the evaluator."""
    from aptrl.config import from_dict
    from aptrl.training.config import TrainConfig
    from aptrl.training.trainer import Trainer

    cfg = from_dict(TrainConfig, {"env": "aptrl/FinRay-v0", "env_kwargs": FAST, "strategy": "st", "interactions": 8,
                                  "out": str(tmp_path / "r"), "progress": False,
                                  "eval": {"episodes": 2, "reset_options": ({}, {"start": "periodc"})}})
    with pytest.raises(ValueError, match=r"eval.reset_options\[1\] = \{'start': 'periodc'\} is refused by its reset"):
        Trainer(cfg)
    assert not (tmp_path / "r").exists()
