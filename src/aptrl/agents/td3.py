"""TD3, and the deterministic actor-critic that TD3 and DDPG share.

Fujimoto, van Hoof and Meger, "Addressing Function Approximation Error in
Actor-Critic Methods" (ICML 2018). TD3 is DDPG plus three changes, each a parameter
of :class:`DeterministicActorCritic`:

- clipped double Q-learning (sec. 4.2): ``n_critics=2``, the target takes the minimum;
- delayed policy updates (sec. 5.2): actor and targets every ``policy_delay`` updates;
- target policy smoothing (sec. 5.3): clipped noise on the target action.

With ``n_critics=1, policy_delay=1, target_noise=0`` the same code is DDPG
(:class:`~aptrl.agents.ddpg.DDPG`).
"""

from __future__ import annotations

import copy

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from aptrl.agents.base import ActorCriticAgent, ActorSpec, Batch, seeded_init
from aptrl.agents.config import DDPGConfig, TD3Config
from aptrl.agents.networks import (
    DeterministicActor,
    QEnsemble,
    frozen,
    gradient_step,
    polyak_update,
    standard_normal,
)


class DeterministicActorCritic(ActorCriticAgent):
    """Deterministic policy gradient with target networks (the common core of TD3 and DDPG).

    Args:
        obs_dim: Length of the observation vector.
        act_dim: Length of the action vector; actions live in [-1, 1]^act_dim.
        config: Shared hyper-parameters and ``exploration_noise``.
        seed: Seeds the initial weights and all noise of this agent.
        n_critics: Number of Q networks; the target is their minimum.
        policy_delay: Critic updates per actor and target-network update.
        target_noise: Std of the target policy smoothing noise (0 disables it).
        target_noise_clip: Clip of the smoothing noise.

    :meth:`metrics` gives ``critic_loss``, ``actor_loss`` (of the latest actor update;
    NaN before the first), ``actor_updated`` (1.0 when this call stepped the actor,
    else 0.0) and ``q_mean`` (mean Q_1 of the batch).
    """

    actor: DeterministicActor

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        config: DDPGConfig,
        seed: int,
        *,
        n_critics: int,
        policy_delay: int,
        target_noise: float,
        target_noise_clip: float,
    ) -> None:
        super().__init__(obs_dim, act_dim, config, seed)
        self.config: DDPGConfig = config
        self.policy_delay = policy_delay
        self.target_noise = target_noise
        self.target_noise_clip = target_noise_clip
        with seeded_init(seed):
            self.actor = DeterministicActor(obs_dim, act_dim, config.hidden, config.exploration_noise).to(self.device)
            self.critic = QEnsemble(obs_dim, act_dim, config.hidden, n=n_critics).to(self.device)
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.actor.seed(seed)
        self.actor_optimizer = self._adam(self.actor.parameters(), config.lr_actor)
        self.critic_optimizer = self._adam(self.critic.parameters(), config.lr_critic)
        # Loss of the latest actor update, reported by every update (NaN before the first).
        self._latest_actor_loss = torch.tensor(float("nan"), device=self.device)
        self._critic_loss = self._maybe_compile(self._critic_loss_eager)
        self._actor_loss = self._maybe_compile(self._actor_loss_eager)

    def _step(self, batch: Batch) -> dict[str, Tensor]:
        noise = None
        if self.target_noise > 0:  # drawn here, outside what torch.compile traces
            noise = standard_normal((batch.obs.shape[0], self.act_dim), self.generator)
        critic_loss, q_mean = self._critic_loss(batch, noise)
        gradient_step(self.critic_optimizer, critic_loss)
        # a Python counter, not a device value: deciding costs no synchronisation
        delayed = (self.updates + 1) % self.policy_delay == 0
        actor_updated = delayed and self.updates >= self.config.actor_warmup_updates
        if actor_updated:
            with frozen(self.critic):
                actor_loss = self._actor_loss(batch.obs)
                gradient_step(self.actor_optimizer, actor_loss)
            self._latest_actor_loss = actor_loss.detach()
            polyak_update(self.actor_target, self.actor, self.config.tau)
        if delayed:  # TD3 Algorithm 1: the targets move at the actor's cadence (the critics' in a warm-up too)
            polyak_update(self.critic_target, self.critic, self.config.tau)
        return {
            "critic_loss": critic_loss,
            "actor_loss": self._latest_actor_loss,
            "actor_updated": torch.tensor(float(actor_updated), device=self.device),
            "q_mean": q_mean,
        }

    def _critic_loss_eager(self, batch: Batch, noise: Tensor | None) -> tuple[Tensor, Tensor]:
        """Regression onto the clipped double-Q target with target policy smoothing; and mean Q_1:

        a' = clip(pi'(s') + clip(eps, -c, c), -1, 1),  eps ~ N(0, target_noise^2)
        y  = r + gamma (1 - done) min_i Q'_i(s', a')
        J_Q = sum_i E[(Q_i(s, a) - y)^2]

        ``noise`` is the standard normal draw behind eps (None without smoothing).
        """
        with self._autocast():
            with torch.no_grad():
                next_action = self.actor_target(batch.next_obs)
                if noise is not None:
                    eps = (self.target_noise * noise).clamp(-self.target_noise_clip, self.target_noise_clip)
                    next_action = (next_action + eps).clamp(-1.0, 1.0)
                next_q = self.critic_target(batch.next_obs, next_action).min(dim=0).values
                target = batch.reward + self.config.gamma * (1.0 - batch.done) * next_q
            q = self.critic(batch.obs, batch.action)  # (n_critics, B), float32
        loss = F.mse_loss(q, target.expand_as(q), reduction="none").mean(dim=1).sum()
        return loss, q[0].detach().mean()

    def _actor_loss_eager(self, obs: Tensor) -> Tensor:
        """Deterministic policy gradient (Silver et al. 2014) through Q_1: J = -E[Q_1(s, pi(s))]."""
        with self._autocast():
            return -self.critic.member(0, obs, self.actor(obs)).mean()

    def actor_spec(self) -> ActorSpec:
        return ActorSpec(self.algo, self.obs_dim, self.act_dim, self.config.hidden, self.config.exploration_noise)

    def _checkpointed(self) -> dict[str, nn.Module | torch.optim.Optimizer | Tensor]:
        return {
            "actor": self.actor,
            "critic": self.critic,
            "actor_target": self.actor_target,
            "critic_target": self.critic_target,
            "actor_optimizer": self.actor_optimizer,
            "critic_optimizer": self.critic_optimizer,
            "actor_loss": self._latest_actor_loss,
        }


class TD3(DeterministicActorCritic):
    """Twin Delayed DDPG: twin critics, delayed actor updates, target policy smoothing.

    Args:
        obs_dim: Length of the observation vector.
        act_dim: Length of the action vector; actions live in [-1, 1]^act_dim.
        config: Hyper-parameters; :class:`~aptrl.agents.config.TD3Config` defaults if None.
        seed: Seeds the initial weights and all noise of this agent.
    """

    algo = "td3"

    def __init__(self, obs_dim: int, act_dim: int, config: TD3Config | None = None, seed: int = 0) -> None:
        config = config or TD3Config()
        super().__init__(
            obs_dim,
            act_dim,
            config,
            seed,
            n_critics=2,
            policy_delay=config.policy_delay,
            target_noise=config.target_noise,
            target_noise_clip=config.target_noise_clip,
        )
