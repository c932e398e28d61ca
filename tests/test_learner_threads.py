"""The learner's torch threads follow the cores the other processes leave it: stepping
workers and a running evaluation take one each; paused APT workers and ST/SPT workers
waiting for their next step take none."""

from __future__ import annotations

from types import SimpleNamespace

import torch

from aptrl.agents.sac import SAC
from aptrl.config import from_dict
from aptrl.training.config import TrainConfig
from aptrl.training.learner import learner_threads
from aptrl.training.runner import AptRunner, LockstepRunner
from aptrl.training.trainer import train


def test_threads_are_the_cores_left_after_stepping_workers_and_the_evaluator(monkeypatch):
    monkeypatch.setattr("aptrl.machine.usable_cores", lambda: 2)
    assert learner_threads(0, 2) == 1  # two workers on two cores: one thread still
    assert learner_threads(0, 0, evaluating=True) == 1
    assert learner_threads(0, 0, evaluating=False) == 2
    assert learner_threads(3, 2) == 3  # as requested, whatever the cores
    monkeypatch.setattr("aptrl.machine.usable_cores", lambda: 16)
    assert learner_threads(0, 4, evaluating=True) == 11


def _runner(cls, evaluating: bool, requested: int = 0, **attrs):
    """A runner without processes: only what ``fit_threads`` reads."""
    seen: list[int] = []
    runner = cls.__new__(cls)
    runner.cfg = SimpleNamespace(learner_threads=requested)
    runner.n_workers = 2
    runner.learner = SimpleNamespace(agent=SimpleNamespace(set_threads=seen.append))
    runner.evaluator = SimpleNamespace(busy=evaluating)
    runner.__dict__.update(attrs)
    runner.fit_threads()
    return seen[-1]


def test_fit_threads_by_strategy_pause_and_evaluation(monkeypatch):
    monkeypatch.setattr("aptrl.machine.usable_cores", lambda: 4)
    assert _runner(AptRunner, evaluating=False) == 2  # two stepping workers
    assert _runner(AptRunner, evaluating=True) == 1
    assert _runner(AptRunner, evaluating=False, _workers_paused=True) == 4  # the limiter paused them
    assert _runner(AptRunner, evaluating=True, _workers_paused=True) == 3
    assert _runner(LockstepRunner, evaluating=False) == 4  # ST/SPT workers wait while it updates
    assert _runner(LockstepRunner, evaluating=True) == 3
    assert _runner(LockstepRunner, evaluating=False, requested=1) == 1  # --learner-threads 1


def test_st_learner_takes_the_idle_worker_core_and_gives_it_back_to_the_evaluator(tmp_path, monkeypatch):
    """A real ST run on 3 usable cores (as the learner sees them): its updates run on 3 threads
    while no evaluation runs and on 2 while one does, never more."""
    monkeypatch.setattr("aptrl.machine.usable_cores", lambda: 3)
    threads: list[int] = []
    step = SAC.step

    def counting_step(self, batch):
        threads.append(torch.get_num_threads())
        return step(self, batch)

    monkeypatch.setattr(SAC, "step", counting_step)
    before = torch.get_num_threads()
    try:
        cfg = from_dict(TrainConfig, {
            "env": "target", "strategy": "st", "interactions": 600, "progress": False, "out": str(tmp_path / "st"),
            "agent": {"hidden": (32, 32), "batch_size": 32},
            "schedule": {"learning_starts": 100, "random_steps": 100},
            "eval": {"every": 100, "episodes": 2},
        })
        train(cfg)
    finally:
        torch.set_num_threads(before)
    assert len(threads) >= 400
    assert set(threads) <= {2, 3}, sorted(set(threads))
    assert threads.count(3) > len(threads) // 2  # evaluations are short: most updates have every core
