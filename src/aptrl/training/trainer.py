"""Training runs: the components of one run built from a :class:`TrainConfig`.

The three strategies of the paper (ST, SPT, APT) are one :class:`~aptrl.training.learner.Learner`
(agent, replay buffer, UTD limiter, reward stages), one
:class:`~aptrl.training.checkpointer.Checkpointer`, one
:class:`~aptrl.training.telemetry.Telemetry` and the same workers, transport and evaluator,
scheduled by a different :class:`~aptrl.training.runner.Runner`; a comparison differs only
in scheduling. :class:`Trainer` builds them; :func:`train` and :func:`resume` are the
library entry points of ``aptrl train`` and ``aptrl resume``.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import torch

from aptrl.config import from_dict, to_dict
from aptrl.envs.rewards import RewardSchedule
from aptrl.envs.spec import EnvSpec
from aptrl.training.checkpointer import Checkpointer
from aptrl.training.config import TrainConfig
from aptrl.training.learner import Learner, learner_threads
from aptrl.training.rundir import RunDir
from aptrl.training.runner import RUNNERS, Runner, TrainResult
from aptrl.training.telemetry import EVAL_COLUMNS, METRIC_COLUMNS, Telemetry
from aptrl.training.worker import probe_env

__all__ = ["EVAL_COLUMNS", "METRIC_COLUMNS", "TrainResult", "Trainer", "learner_threads", "resume", "train"]


class Trainer:
    """Builds every component of a run from a :class:`TrainConfig`; :meth:`run` runs its strategy."""

    def __init__(self, cfg: TrainConfig, resume: bool = False) -> None:
        """Build the run; with ``resume``, continue the run in ``cfg.out`` from its checkpoint
        (agent, optimisers, replay buffer, counters; environments start fresh episodes)."""
        cfg.validate()
        self.cfg = cfg
        self.n_workers = 1 if cfg.strategy == "st" else cfg.workers
        torch.set_num_threads(learner_threads(cfg.learner_threads, self.n_workers))
        self.env_spec = EnvSpec(cfg.env, dict(cfg.env_kwargs), cfg.step_cost, cfg.step_cost_sigma)
        self.env_info = info = probe_env(self.env_spec)
        self.learner = Learner(cfg, info)
        stamp = time.strftime("%Y%m%d-%H%M%S")
        out = cfg.out or f"runs/{cfg.env.split('/')[-1]}-{cfg.strategy}{self.n_workers}-{cfg.algo}-{stamp}"
        resolved = to_dict(cfg)
        resolved["out"] = out
        resolved["agent"] = to_dict(self.learner.agent_cfg)
        resolved["env_info"] = {
            "obs_dim": info.obs_dim,
            "act_dim": info.act_dim,
            "physics_keys": list(info.physics_keys),
        }
        self.resolved_config = resolved
        self.run_dir = RunDir(out, resolved, resume=resume)
        self.telemetry = Telemetry(cfg, self.run_dir)
        self.checkpointer = Checkpointer(self.run_dir.checkpoints)
        self.runner: Runner = RUNNERS[cfg.strategy](
            cfg, self.learner, self.telemetry, self.checkpointer, self.run_dir, self.env_spec, info,
            self.n_workers, resolved,
        )
        if resume:
            self._restore()

    def _restore(self) -> None:
        """Load ``checkpoints/`` of this run folder and continue its counters and logs."""
        if not self.checkpointer.exists():
            raise FileNotFoundError(f"{self.run_dir.path} has no checkpoint to resume from")
        state = self.checkpointer.load(self.learner.buffer)
        self.learner.agent.load_state_dict(state["agent"])
        if self.learner.reward_schedule is not None:
            self.learner.stage = self.learner.reward_schedule.stage(self.learner.interactions)
        self.runner.restore(state["runner"])

    # the components, for tests and callers of the library
    @property
    def agent(self) -> Any:
        return self.learner.agent

    @property
    def buffer(self) -> Any:
        return self.learner.buffer

    @property
    def backend(self) -> Any:
        return self.runner.backend

    def checkpoint(self) -> Path:
        return self.runner.checkpoint()

    def run(self) -> TrainResult:
        """Run the configured strategy to the interaction budget, or until interrupted."""
        return self.runner.run()


def train(cfg: TrainConfig) -> TrainResult:
    """Train with the strategy ``cfg.strategy``; the library entry point of ``aptrl train``."""
    return Trainer(cfg).run()


def resume(run_dir: str | Path, interactions: int | None = None, time_limit: float | None = None) -> TrainResult:
    """Continue an interrupted (or finished) run from its checkpoint, optionally to a larger
    interaction budget or wall-clock limit (total, earlier time included); the run folder's
    logs are appended to."""
    import json

    meta = json.loads((Path(run_dir) / "config.json").read_text())
    values = dict(meta["config"])
    values.pop("env_info", None)
    values["out"] = str(run_dir)
    if interactions is not None:
        if str(values.get("reward", "")).strip() == "gslf":
            # gslf switches at half the budget: keep the switch of the run as it was planned
            # (the buffer was relabelled there), not half of the new budget
            values["reward"] = RewardSchedule.parse("gslf", int(values["interactions"])).spec()
        values["interactions"] = interactions
    if time_limit is not None:
        values["time_limit"] = time_limit
    cfg = from_dict(TrainConfig, values)
    return Trainer(cfg, resume=True).run()
