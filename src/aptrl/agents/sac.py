"""Soft Actor-Critic, the paper's learner.

Haarnoja et al., "Soft Actor-Critic Algorithms and Applications" (2018, arXiv:1812.05905):
twin Q networks with Polyak-averaged targets, a tanh-squashed Gaussian policy and
automatic tuning of the entropy temperature alpha. Section names in the comments refer
to that paper; the twin-Q minimum is TD3's clipped double Q-learning, as in SAC's code.
"""

from __future__ import annotations

import copy
import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from aptrl.agents.base import ActorCriticAgent, Batch, seeded_init
from aptrl.agents.config import SACConfig
from aptrl.agents.networks import (
    QEnsemble,
    SquashedGaussianActor,
    frozen,
    gradient_step,
    polyak_update,
    standard_normal,
)


class SAC(ActorCriticAgent):
    """Soft Actor-Critic with twin Q networks and (by default) learned temperature.

    Args:
        obs_dim: Length of the observation vector.
        act_dim: Length of the action vector; actions live in [-1, 1]^act_dim.
        config: Hyper-parameters; :class:`~aptrl.agents.config.SACConfig` defaults if None.
        seed: Seeds the initial weights and all noise of this agent.

    :meth:`metrics` gives ``critic_loss``, ``actor_loss``, ``alpha`` (the value used in
    this update), ``alpha_loss`` (0 with a fixed alpha), ``q_mean`` (mean Q_1 of the
    batch) and ``entropy`` (``-log pi`` averaged over the batch's sampled actions); with a
    decaying target entropy (``SACConfig.target_entropy_decay_updates``) also
    ``target_entropy``, the target of this update.
    """

    algo = "sac"
    actor: SquashedGaussianActor

    def __init__(self, obs_dim: int, act_dim: int, config: SACConfig | None = None, seed: int = 0) -> None:
        config = config or SACConfig()
        super().__init__(obs_dim, act_dim, config, seed)
        self.config: SACConfig = config
        with seeded_init(seed):
            self.actor = SquashedGaussianActor(obs_dim, act_dim, config.hidden).to(self.device)
            self.critic = QEnsemble(obs_dim, act_dim, config.hidden, n=2).to(self.device)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.actor.seed(seed)
        self.actor_optimizer = self._adam(self.actor.parameters(), config.lr_actor)
        self.critic_optimizer = self._adam(self.critic.parameters(), config.lr_critic)

        # Temperature as log(alpha), so it stays positive under gradient steps.
        self.log_alpha = torch.tensor(math.log(config.alpha), device=self.device, requires_grad=config.autotune_alpha)
        self.target_entropy = config.target_entropy(0, act_dim)
        self.alpha_optimizer: torch.optim.Optimizer | None = None
        if config.autotune_alpha:
            self.alpha_optimizer = self._adam([self.log_alpha], config.lr_alpha)
        self._critic_loss = self._maybe_compile(self._critic_loss_eager)
        self._actor_loss = self._maybe_compile(self._actor_loss_eager)

    @property
    def alpha(self) -> float:
        """Current entropy temperature (a host synchronisation on a GPU)."""
        return self.log_alpha.exp().item()

    def _step(self, batch: Batch) -> dict[str, Tensor]:
        # The reparameterisation noise of both policy samples, drawn here in the order the
        # losses use it, from the agent's own generator (see ActorCriticAgent).
        shape = (batch.obs.shape[0], self.act_dim)
        eps_next = standard_normal(shape, self.generator)
        eps = standard_normal(shape, self.generator)
        alpha = self.log_alpha.detach().exp()

        critic_loss, q_mean = self._critic_loss(batch, alpha, eps_next)
        gradient_step(self.critic_optimizer, critic_loss)
        # a Python counter, not a device value: deciding costs no synchronisation
        learn_actor = self.updates >= self.config.actor_warmup_updates
        with frozen(self.critic):
            actor_loss, log_prob = self._actor_loss(batch.obs, alpha, eps)
            if learn_actor:
                gradient_step(self.actor_optimizer, actor_loss)
        log_prob = log_prob.detach()
        self.target_entropy = self.config.target_entropy(self.updates, self.act_dim)
        alpha_loss = self._update_alpha(log_prob) if learn_actor else torch.zeros((), device=self.device)
        polyak_update(self.critic_target, self.critic, self.config.tau)
        metrics = {
            "critic_loss": critic_loss,
            "actor_loss": actor_loss,
            "alpha": alpha,
            "alpha_loss": alpha_loss,
            "q_mean": q_mean,
            "entropy": -log_prob.mean(),
        }
        if self.config.target_entropy_decay_updates > 0:
            metrics["target_entropy"] = torch.tensor(self.target_entropy, device=self.device)
        return metrics

    def _critic_loss_eager(self, batch: Batch, alpha: Tensor, eps_next: Tensor) -> tuple[Tensor, Tensor]:
        """Soft Bellman residual J_Q (sec. 4.2), with the clipped double-Q target; and mean Q_1.

        y = r + gamma (1 - done) [min_i Q'_i(s', a') - alpha log pi(a'|s')],  a' ~ pi(.|s')
        J_Q = 1/2 sum_i E[(Q_i(s, a) - y)^2]
        """
        with self._autocast():
            with torch.no_grad():
                next_action, next_log_prob = self.actor.sample_with_noise(batch.next_obs, eps_next)
                next_q = self.critic_target(batch.next_obs, next_action).min(dim=0).values
                soft_value = next_q - alpha * next_log_prob  # soft state value V(s') (sec. 4.1)
                target = batch.reward + self.config.gamma * (1.0 - batch.done) * soft_value
            q = self.critic(batch.obs, batch.action)  # (2, B), float32
        loss = 0.5 * F.mse_loss(q, target.expand_as(q), reduction="none").mean(dim=1).sum()
        return loss, q[0].detach().mean()

    def _actor_loss_eager(self, obs: Tensor, alpha: Tensor, eps: Tensor) -> tuple[Tensor, Tensor]:
        """Policy loss J_pi with the reparameterisation a = f(eps; s) (sec. 4.2), and log pi(a|s):

        J_pi = E_s E_eps[alpha log pi(f(eps; s)|s) - min_i Q_i(s, f(eps; s))]
        """
        with self._autocast():
            action, log_prob = self.actor.sample_with_noise(obs, eps)
            q = self.critic(obs, action).min(dim=0).values
        return (alpha * log_prob - q).mean(), log_prob

    def _update_alpha(self, log_prob: Tensor) -> Tensor:
        """Temperature loss (sec. 5, "Automating entropy adjustment"):

        J(alpha) = E_{a ~ pi}[-alpha (log pi(a|s) + H_target)],  H_target = -act_dim by default
        (``SACConfig.target_entropy``: optionally decaying with the update count).

        Written in log(alpha) as in the authors' code; the gradient sign is the same.
        The loss is linear in log(alpha), so its gradient is set in closed form,
        ``-E[log pi(a|s) + H_target]``, rather than by an autograd pass for one scalar
        (about 0.3 ms of CPU time an update on an AMD EPYC family 25 model 1; part of the
        1.05x of ``benchmarks/learner_ab.py`` in docs/numerics/learner-speed.md).
        """
        if self.alpha_optimizer is None:
            return torch.zeros((), device=self.device)
        with torch.no_grad():
            residual = (log_prob + self.target_entropy).mean()
            loss = -self.log_alpha * residual
            self.log_alpha.grad = -residual
        self.alpha_optimizer.step()
        return loss

    def _checkpointed(self) -> dict[str, nn.Module | torch.optim.Optimizer | Tensor]:
        parts: dict[str, nn.Module | torch.optim.Optimizer | Tensor] = {
            "actor": self.actor,
            "critic": self.critic,
            "critic_target": self.critic_target,
            "actor_optimizer": self.actor_optimizer,
            "critic_optimizer": self.critic_optimizer,
            "log_alpha": self.log_alpha,
        }
        if self.alpha_optimizer is not None:
            parts["alpha_optimizer"] = self.alpha_optimizer
        return parts
