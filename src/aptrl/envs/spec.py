"""How to build an environment in any process: a Gymnasium id, its arguments, and an optional
simulated step cost. Training workers, the evaluator and the analysis replay all make their
envs from this one picklable description."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class EnvSpec:
    """How to build the environment in any process (picklable)."""

    env_id: str
    kwargs: dict[str, Any] = field(default_factory=dict)
    step_cost: float = 0.0
    step_cost_sigma: float = 0.0

    def make(self, cost_seed: int | None = None, with_cost: bool = True) -> Any:
        import gymnasium as gym

        import aptrl  # noqa: F401  (registers the package's ids in this process)

        try:
            env = gym.make(self.env_id, **self.kwargs)
        except gym.error.Error as exc:
            raise ValueError(f"cannot make environment {self.env_id!r}: {exc}") from exc
        if with_cost and self.step_cost > 0:
            from aptrl.envs.wrappers import SimulatedCost

            env = SimulatedCost(env, self.step_cost, self.step_cost_sigma, seed=cost_seed)
        return env
