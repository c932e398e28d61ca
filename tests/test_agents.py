"""The learners SAC, TD3 and DDPG: learning on a known optimum, determinism, checkpoints,
worker actors, configs. Small networks (64 x 64) keep every test to seconds on a CPU."""

from __future__ import annotations

import ast
import dataclasses
import inspect
import io
import json
import textwrap

import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

from aptrl.agents import (
    ALGOS,
    Agent,
    Batch,
    DDPGConfig,
    SACConfig,
    TD3Config,
    config_class,
    make_agent,
    resolve_device,
)
from aptrl.agents.config import AgentConfig
from aptrl.envs.toy import TargetEnv

torch.set_num_threads(1)

OBS_DIM, ACT_DIM = 3, 2
SMALL = (64, 64)


def small_agent(algo: str, seed: int = 0, **overrides: object) -> Agent:
    config = config_class(algo)(hidden=SMALL, device="cpu", **overrides)
    return make_agent(algo, OBS_DIM, ACT_DIM, config, seed=seed)


def random_batches(n: int, size: int = 32, seed: int = 0) -> list[Batch]:
    g = torch.Generator().manual_seed(seed)

    def batch() -> Batch:
        return Batch(
            obs=torch.randn(size, OBS_DIM, generator=g),
            action=torch.rand(size, ACT_DIM, generator=g) * 2 - 1,
            reward=torch.randn(size, generator=g),
            next_obs=torch.randn(size, OBS_DIM, generator=g),
            done=(torch.rand(size, generator=g) < 0.1).float(),
        )

    return [batch() for _ in range(n)]


# ----------------------------------------------------------------------------- learning


def per_step_return(env: TargetEnv, policy, steps: int = 200, seed: int = 123) -> float:
    obs, _ = env.reset(seed=seed)
    rewards = []
    for _ in range(steps):
        obs, reward, terminated, truncated, _ = env.step(policy(obs))
        rewards.append(reward)
        if terminated or truncated:
            obs, _ = env.reset()
    return float(np.mean(rewards))


def train_on_target(algo: str, interactions: int, seed: int = 0) -> Agent:
    """The simplest serial loop: act with exploration, store, one update per step."""
    env = TargetEnv(dim=2)
    learning_starts, batch_size = 256, 128
    config = config_class(algo)(hidden=SMALL, lr_actor=1e-3, lr_critic=1e-3, batch_size=batch_size, device="cpu")
    agent = make_agent(algo, 2, 2, config, seed=seed)
    obs_buf = torch.zeros(interactions, 2)
    act_buf = torch.zeros(interactions, 2)
    rew_buf = torch.zeros(interactions)
    next_buf = torch.zeros(interactions, 2)
    done_buf = torch.zeros(interactions)
    sampler = torch.Generator().manual_seed(seed)
    env.action_space.seed(seed)
    obs, _ = env.reset(seed=seed)
    for t in range(interactions):
        explore = t < learning_starts
        action = env.action_space.sample() if explore else agent.act(obs[None])[0]
        next_obs, reward, terminated, truncated, _ = env.step(action)
        obs_buf[t], act_buf[t], next_buf[t] = map(torch.as_tensor, (obs, action, next_obs))
        rew_buf[t], done_buf[t] = reward, float(terminated)  # truncated: bootstrapped
        obs = env.reset()[0] if terminated or truncated else next_obs
        if t >= learning_starts:
            i = torch.randint(0, t + 1, (batch_size,), generator=sampler)
            agent.update(Batch(obs_buf[i], act_buf[i], rew_buf[i], next_buf[i], done_buf[i]))
    return agent


@pytest.mark.parametrize("algo", sorted(ALGOS))
def test_learns_the_known_optimum(algo: str) -> None:
    agent = train_on_target(algo, interactions=1000)
    env = TargetEnv(dim=2)
    learned = per_step_return(env, lambda o: agent.act(o[None], deterministic=True)[0])
    rng = np.random.default_rng(0)
    uniform = per_step_return(env, lambda o: rng.uniform(-1, 1, 2))
    assert uniform < -0.9  # analytic mean: -2 (1 + 0.8^2) / 3 = -1.09
    assert learned > -0.05, f"{algo}: mean reward per step {learned:.4f}, optimum 0"


def test_target_env_optimum_and_api() -> None:
    env = TargetEnv(dim=3, episode_length=4)
    check_env(env, skip_render_check=True)
    assert per_step_return(env, env.optimal_action) == 0.0
    obs, _ = env.reset(seed=0)
    for t in range(4):
        obs, _, terminated, truncated, _ = env.step(np.zeros(3, np.float32))
        assert not terminated and truncated == (t == 3)
    assert env.metadata["physics_keys"] == ()


# ----------------------------------------------------------------------------- determinism


@pytest.mark.parametrize("algo", sorted(ALGOS))
def test_same_seed_same_losses_and_no_global_rng_use(algo: str) -> None:
    batches = random_batches(6)
    global_state = torch.random.get_rng_state()
    runs, actions = [], []
    for _ in range(2):
        agent = small_agent(algo, seed=7)
        runs.append([agent.update(b) for b in batches])
        actions.append(agent.act(np.ones((2, OBS_DIM))))  # with exploration noise
    assert torch.equal(torch.random.get_rng_state(), global_state)
    np.testing.assert_equal(runs[0], runs[1])  # TD3's actor_loss is NaN before its first
    assert np.array_equal(actions[0], actions[1])
    other = small_agent(algo, seed=8)
    assert [other.update(b) for b in batches] != runs[0]


@pytest.mark.parametrize("algo", sorted(ALGOS))
def test_checkpoint_round_trip_resumes_exactly(algo: str) -> None:
    first, second = random_batches(2, seed=1)
    agent = small_agent(algo, seed=3)
    for b in random_batches(3, seed=2):
        agent.update(b)
    buffer = io.BytesIO()
    torch.save(agent.state_dict(), buffer)  # before going on: the checkpoint must not alias
    expected = [agent.update(first), agent.update(second)]
    expected_actions = agent.act(np.zeros((4, OBS_DIM)))

    buffer.seek(0)
    resumed = small_agent(algo, seed=99)
    resumed.load_state_dict(torch.load(buffer, weights_only=False))
    assert resumed.updates == 3
    np.testing.assert_equal([resumed.update(first), resumed.update(second)], expected)
    assert resumed.updates == agent.updates == 5
    assert np.array_equal(resumed.act(np.zeros((4, OBS_DIM))), expected_actions)


def test_checkpoint_of_another_algorithm_is_refused() -> None:
    with pytest.raises(ValueError, match="td3"):
        small_agent("sac").load_state_dict(small_agent("td3").state_dict())


# ----------------------------------------------------------------------------- worker actors


@pytest.mark.parametrize("algo", sorted(ALGOS))
def test_worker_actor_from_spec_acts_like_the_agent(algo: str) -> None:
    agent = small_agent(algo, seed=5)
    for b in random_batches(2):
        agent.update(b)  # weights away from their initial values
    actor = agent.actor_spec().build()
    actor.load_flat_weights(agent.actor_flat_weights())
    obs = np.random.default_rng(0).normal(size=(16, OBS_DIM)) * 5
    deterministic = actor.act(obs, deterministic=True)
    assert np.array_equal(deterministic, agent.act(obs, deterministic=True))
    assert deterministic.dtype == np.float32 and deterministic.shape == (16, ACT_DIM)

    actor.seed(11)
    agent_actor_seeded = agent.actor_spec().build()
    agent_actor_seeded.load_flat_weights(agent.actor_flat_weights())
    agent_actor_seeded.seed(11)
    explored = actor.act(obs)
    assert np.array_equal(explored, agent_actor_seeded.act(obs))  # reproducible rollouts
    assert not np.array_equal(explored, deterministic)
    assert np.all(np.abs(explored) <= 1.0)
    assert not any(p.requires_grad for p in actor.parameters())


def test_flat_weights_are_a_cpu_float32_vector_and_checked_on_load() -> None:
    agent = small_agent("sac")
    flat = agent.actor_flat_weights()
    assert flat.dtype == np.float32 and flat.ndim == 1
    with pytest.raises(ValueError, match="actor needs"):
        agent.actor_spec().build().load_flat_weights(flat[:-1])
    with pytest.raises(ValueError, match="batch"):
        agent.act(np.zeros(OBS_DIM))



def test_loading_weights_copies_them_into_the_actors_own_parameters() -> None:
    """A loaded actor keeps its parameter tensors (their storage, hence their device, and any
    optimiser's references) and shares no memory with the vector it was given."""
    agent = small_agent("sac", seed=3)
    actor = agent.actor_spec().build()
    storage = [p.data_ptr() for p in actor.parameters()]
    flat = agent.actor_flat_weights()
    actor.load_flat_weights(flat)
    assert [p.data_ptr() for p in actor.parameters()] == storage
    obs = np.random.default_rng(1).normal(size=(4, OBS_DIM))
    before = actor.act(obs, deterministic=True)
    flat[:] = 0.0  # the caller reuses its buffer
    assert np.array_equal(actor.act(obs, deterministic=True), before)
    actor.load_flat_weights(torch.as_tensor(agent.actor_flat_weights(), dtype=torch.float64))
    assert np.array_equal(actor.act(obs, deterministic=True), before)  # cast to the actor's dtype

# ----------------------------------------------------------------------------- algorithm details


def test_squashed_gaussian_log_prob_matches_torch_distributions() -> None:
    """The stable tanh correction equals the change-of-variables density torch computes."""
    from torch.distributions import Normal, TanhTransform, TransformedDistribution

    from aptrl.agents.networks import SquashedGaussianActor

    actor = SquashedGaussianActor(OBS_DIM, ACT_DIM, SMALL)
    obs = torch.randn(256, OBS_DIM, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        action, log_prob = actor.sample(obs, torch.Generator().manual_seed(1))
        mean, log_std = actor._mean_log_std(obs)
        inside = action.abs().max(dim=-1).values < 0.999  # torch's atanh is inaccurate at +-1
        reference = TransformedDistribution(Normal(mean, log_std.exp()), TanhTransform()).log_prob(action).sum(-1)
    assert inside.sum() > 100
    torch.testing.assert_close(log_prob[inside], reference[inside], rtol=1e-4, atol=1e-3)


def test_sac_fixed_alpha_stays_fixed_and_tuned_alpha_moves() -> None:
    fixed = small_agent("sac", autotune_alpha=False, alpha=0.05)
    tuned = small_agent("sac")
    for b in random_batches(3):
        metrics_fixed, metrics_tuned = fixed.update(b), tuned.update(b)
    assert metrics_fixed["alpha"] == pytest.approx(0.05) and metrics_fixed["alpha_loss"] == 0.0
    assert metrics_tuned["alpha"] != pytest.approx(0.2, abs=1e-6)


def test_sac_temperature_step_equals_adam_on_the_autograd_gradient() -> None:
    """The closed-form gradient of J(alpha) gives the step and loss that autograd's would."""
    agent = small_agent("sac")
    log_prob = torch.randn(64, generator=torch.Generator().manual_seed(5)) - 1.0
    reference = agent.log_alpha.detach().clone().requires_grad_(True)
    optimizer = torch.optim.Adam([reference], lr=agent.config.lr_alpha)
    for _ in range(3):
        want = -(reference * (log_prob + agent.target_entropy)).mean()
        optimizer.zero_grad()
        want.backward()
        optimizer.step()
        got = agent._update_alpha(log_prob)  # type: ignore[attr-defined]
        assert got.item() == pytest.approx(want.item(), rel=1e-6)
        assert agent.log_alpha.item() == pytest.approx(reference.item(), rel=1e-6, abs=1e-9)
    assert agent.log_alpha.item() != pytest.approx(np.log(0.2), abs=1e-6)  # it moved


@pytest.mark.parametrize("algo, delay", [("td3", 2), ("ddpg", 1)])
def test_actor_updates_every_policy_delay_steps(algo: str, delay: int) -> None:
    agent = small_agent(algo)
    updated = []
    for b in random_batches(6):
        before = agent.actor_flat_weights()
        metrics = agent.update(b)
        changed = not np.array_equal(before, agent.actor_flat_weights())
        assert changed == bool(metrics["actor_updated"])
        updated.append(changed)
    assert updated == [(k + 1) % delay == 0 for k in range(6)]


def test_terminated_transitions_are_not_bootstrapped() -> None:
    """With done = 1 the critic's regression target is the reward alone."""
    agent = small_agent("ddpg", tau=1.0, gamma=0.99)
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(64, OBS_DIM, generator=g)
    batch = Batch(obs, torch.zeros(64, ACT_DIM), torch.full((64,), 0.5), obs, torch.ones(64))
    for _ in range(300):
        metrics = agent.update(batch)
    assert metrics["q_mean"] == pytest.approx(0.5, abs=0.02)


# ----------------------------------------------------------------------------- factory and configs


def test_unknown_algo_names_the_choices() -> None:
    with pytest.raises(ValueError, match="sac, td3, ddpg"):
        make_agent("ppo", OBS_DIM, ACT_DIM)
    with pytest.raises(ValueError, match="sac"):
        config_class("ppo")


def test_config_of_another_algorithm_is_refused() -> None:
    with pytest.raises(TypeError, match="DDPGConfig"):
        make_agent("ddpg", OBS_DIM, ACT_DIM, TD3Config())


@pytest.mark.parametrize(
    "cls, field, value",
    [
        (SACConfig, "lr_actor", -1e-3),
        (SACConfig, "lr_critic", 0.0),
        (SACConfig, "tau", 0.0),
        (TD3Config, "tau", 1.5),
        (DDPGConfig, "gamma", 1.1),
        (SACConfig, "gamma", float("nan")),
        (SACConfig, "batch_size", 0),
        (SACConfig, "hidden", ()),
        (SACConfig, "device", "tpu"),
        (SACConfig, "alpha", 0.0),
        (TD3Config, "policy_delay", 0),
        (DDPGConfig, "exploration_noise", -0.1),
    ],
)
def test_bad_config_value_names_the_field(cls: type, field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field):
        cls(**{field: value})


@pytest.mark.parametrize("algo", sorted(ALGOS))
def test_config_round_trips_through_json(algo: str) -> None:
    cls = config_class(algo)
    config = cls(hidden=(32, 16), batch_size=64)
    assert cls(**json.loads(json.dumps(dataclasses.asdict(config)))) == config  # list -> tuple


@pytest.mark.parametrize("algo", sorted(ALGOS))
def test_every_config_field_has_a_plain_type_and_one_docstring(algo: str) -> None:
    cls = config_class(algo)
    documented: dict[str, int] = {}
    for klass in cls.__mro__:
        if not (dataclasses.is_dataclass(klass) and issubclass(klass, AgentConfig)):
            continue
        body = ast.parse(textwrap.dedent(inspect.getsource(klass))).body[0].body  # type: ignore[attr-defined]
        for node, after in zip(body, body[1:], strict=False):
            if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
                is_doc = isinstance(after, ast.Expr) and isinstance(after.value, ast.Constant)
                documented[node.target.id] = documented.get(node.target.id, 0) + int(is_doc)
    plain = {"int", "float", "str", "bool", "tuple[int, ...]"}
    for field in dataclasses.fields(cls):
        assert documented.get(field.name) == 1, field.name
        assert field.type in plain, (field.name, field.type)


def test_paper_defaults() -> None:
    config = SACConfig()
    assert config.hidden == (512, 512) and config.gamma == 0.99 and config.autotune_alpha
    assert config.batch_size == 256 and TD3Config().policy_delay == 2


def test_device_auto_resolves_to_cpu_here() -> None:
    if torch.cuda.is_available():
        pytest.skip("a CUDA device is present")
    assert resolve_device("auto") == torch.device("cpu")
    agent = make_agent("sac", OBS_DIM, ACT_DIM, SACConfig(hidden=SMALL))
    assert agent.device == torch.device("cpu")
    assert all(p.device.type == "cpu" for p in agent.actor.parameters())  # type: ignore[attr-defined]
