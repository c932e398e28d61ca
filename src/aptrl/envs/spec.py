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


def recorded_kwargs(env_id: str, kwargs: dict[str, Any], revisions: dict[str, Any] | None) -> dict[str, Any]:
    """The arguments that rebuild a recorded run's environment with the numerics it had.

    ``revisions`` is the run's ``solver_revisions`` (its ``config.json``; None for a run
    recorded before they were). A FinRay-v0 run of an FSI solver revision before 4 split its
    sub-steps whole (``FinRayConfig.substep_split``), so it goes on, or is replayed, so; an
    explicit ``solver`` argument wins. Other environments' arguments are returned as given.
    """
    out = dict(kwargs)
    if env_id.split("/")[-1] == "FinRay-v0" and int((revisions or {}).get("fsi", 3)) < 4:
        solver = dict(out.get("solver") or {})
        solver.setdefault("substep_split", "whole")
        out["solver"] = solver
    return out
