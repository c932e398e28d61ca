"""A learner's actor started from a policy file or a run folder (``agent.init_actor``): the
weights arrive on every actor of the agent, a policy of another architecture is refused with
the difference named, and a run that starts there acts as the policy it was given."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from aptrl.agents import SACConfig, TD3Config, make_agent
from aptrl.policy import load_policy, read_policy_file, write_policy

sys.path.insert(0, str(Path(__file__).parent))
from test_training import TINY, config  # noqa: E402


def _policy_file(tmp_path: Path, algo: str = "sac", hidden=(16, 16), obs_dim: int = 2, seed: int = 7) -> Path:
    cfg = (SACConfig if algo == "sac" else TD3Config)(hidden=hidden)
    donor = make_agent(algo, obs_dim, 2, cfg, seed=seed)
    return write_policy(tmp_path / f"{algo}-{seed}.pt", donor.actor_spec(), donor.actor_flat_weights(),
                        [-1, -1], [1, 1], env="aptrl/Target-v0", env_kwargs={}, interactions=0, updates=0)


@pytest.mark.parametrize("algo", ["sac", "td3"])
def test_the_actor_and_its_target_start_from_the_file(tmp_path, algo):
    path = _policy_file(tmp_path, algo)
    cls = SACConfig if algo == "sac" else TD3Config
    fresh = make_agent(algo, 2, 2, cls(hidden=(16, 16)), seed=0)
    started = make_agent(algo, 2, 2, cls(hidden=(16, 16), init_actor=str(path)), seed=0)
    weights = read_policy_file(path)["weights"].numpy()
    assert np.array_equal(started.actor_flat_weights(), weights)
    assert not np.array_equal(fresh.actor_flat_weights(), weights)
    if algo == "td3":
        target = torch.nn.utils.parameters_to_vector(started.actor_target.parameters()).detach().numpy()
        assert np.array_equal(target, weights)
    # the critics start as a fresh agent's of the same seed: only the actor is carried over
    assert all(torch.equal(a, b) for a, b in zip(fresh.critic.parameters(), started.critic.parameters()))


def test_a_policy_of_another_architecture_is_refused_with_the_difference(tmp_path):
    wide = _policy_file(tmp_path, hidden=(32, 32))
    with pytest.raises(ValueError, match=r"hidden \(32, 32\) \(the learner's: \(16, 16\)\)"):
        make_agent("sac", 2, 2, SACConfig(hidden=(16, 16), init_actor=str(wide)))
    td3 = _policy_file(tmp_path, algo="td3")
    with pytest.raises(ValueError, match="algorithm 'deterministic'"):
        make_agent("sac", 2, 2, SACConfig(hidden=(16, 16), init_actor=str(td3)))
    other_obs = _policy_file(tmp_path, obs_dim=3)
    with pytest.raises(ValueError, match="obs_dim 3"):
        make_agent("sac", 2, 2, SACConfig(hidden=(16, 16), init_actor=str(other_obs)))
    with pytest.raises(FileNotFoundError, match="agent.init_actor: .*does not exist"):
        make_agent("sac", 2, 2, SACConfig(hidden=(16, 16), init_actor=str(tmp_path / "nowhere.pt")))


def test_a_run_started_from_a_policy_acts_as_that_policy_before_its_first_update(tmp_path):
    from aptrl.training.trainer import Trainer

    path = _policy_file(tmp_path, hidden=TINY["hidden"], seed=11)
    cfg = config(tmp_path, strategy="st", workers=1, interactions=200, agent={**TINY, "init_actor": str(path)},
                 schedule={"learning_starts": 10_000, "random_steps": 0}, eval={"every": 0, "episodes": 1})
    result = Trainer(cfg).run()
    assert result.interactions == 200
    last = load_policy(result.run_dir, which="last")  # evaluated at the end, no update made
    given = load_policy(path)
    obs = np.random.default_rng(0).uniform(-1, 1, size=(16, 2))
    assert np.array_equal(last.act_batch(obs), given.act_batch(obs))
    assert f"actor started from {path} (agent.init_actor)" in (result.run_dir / "events.log").read_text()


@pytest.mark.parametrize("algo", ["sac", "td3"])
def test_an_actor_warm_up_trains_the_critics_alone_first(tmp_path, algo):
    """``actor_warmup_updates``: for that many updates the critics (and their targets) learn
    while the actor, its target and SAC's temperature keep their values; then the actor learns
    as usual. With 0 the update is the paper's, bit for bit."""
    path = _policy_file(tmp_path, algo)
    cls = SACConfig if algo == "sac" else TD3Config
    warm = make_agent(algo, 2, 2, cls(hidden=(16, 16), init_actor=str(path), actor_warmup_updates=6), seed=0)
    plain = make_agent(algo, 2, 2, cls(hidden=(16, 16), init_actor=str(path)), seed=0)
    same = make_agent(algo, 2, 2, cls(hidden=(16, 16), init_actor=str(path), actor_warmup_updates=0), seed=0)
    start = warm.actor_flat_weights()
    critic0 = torch.nn.utils.parameters_to_vector(warm.critic.parameters()).detach().clone()
    target0 = torch.nn.utils.parameters_to_vector(warm.critic_target.parameters()).detach().clone()
    rng = np.random.default_rng(3)

    def batch():
        from aptrl.agents.base import Batch

        obs, nxt = (torch.as_tensor(rng.uniform(-1, 1, (32, 2)), dtype=torch.float32) for _ in range(2))
        return Batch(obs=obs, action=torch.as_tensor(rng.uniform(-1, 1, (32, 2)), dtype=torch.float32),
                     reward=torch.as_tensor(rng.normal(size=32), dtype=torch.float32), next_obs=nxt,
                     done=torch.zeros(32))

    batches = [batch() for _ in range(10)]
    alpha0 = warm.alpha if algo == "sac" else None
    for b in batches[:6]:
        warm.update(b)
        plain.update(b)
        same.update(b)
    assert np.array_equal(warm.actor_flat_weights(), start)  # the actor waited
    assert not np.array_equal(plain.actor_flat_weights(), start)
    assert np.array_equal(same.actor_flat_weights(), plain.actor_flat_weights())  # 0 is the usual update
    critic = torch.nn.utils.parameters_to_vector(warm.critic.parameters()).detach()
    assert not torch.equal(critic, critic0)
    assert not torch.equal(torch.nn.utils.parameters_to_vector(warm.critic_target.parameters()).detach(), target0)
    if algo == "sac":
        assert warm.alpha == alpha0 and plain.alpha != alpha0
    else:
        target = torch.nn.utils.parameters_to_vector(warm.actor_target.parameters()).detach().numpy()
        assert np.array_equal(target, start)
    for b in batches[6:]:
        warm.update(b)
    assert not np.array_equal(warm.actor_flat_weights(), start)  # then it learns
    with pytest.raises(ValueError, match="actor_warmup_updates must be an integer >= 0"):
        cls(actor_warmup_updates=-1)
