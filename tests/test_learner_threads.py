"""The learner's torch threads follow the cores the other processes leave it: stepping
workers and a running evaluation take one each; paused APT workers and ST/SPT workers
waiting for their next step take none. More than one thread is kept only while measured
faster than one (another job may share the cores)."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch

from aptrl.agents.sac import SAC
from aptrl.config import from_dict
from aptrl.training.config import TrainConfig
from aptrl.training.learner import learner_threads
from aptrl.training.runner import AptRunner, LockstepRunner
from aptrl.training.threads import ThreadChooser
from aptrl.training.trainer import train


def test_threads_are_the_cores_left_after_stepping_workers_and_the_evaluator(monkeypatch):
    monkeypatch.setattr("aptrl.machine.usable_cores", lambda: 2)
    assert learner_threads(0, 2) == 1  # two workers on two cores: one thread still
    assert learner_threads(0, 0, evaluating=True) == 1
    assert learner_threads(0, 0, evaluating=False) == 2
    assert learner_threads(3, 2) == 3  # as requested, whatever the cores
    monkeypatch.setattr("aptrl.machine.usable_cores", lambda: 16)
    assert learner_threads(0, 4, evaluating=True) == 11


def _runner(cls, evaluating: bool, requested: int = 0, chooser: ThreadChooser | None = None, **attrs):
    """A runner without processes: only what ``fit_threads`` reads."""
    seen: list[int] = []
    runner = cls.__new__(cls)
    runner.cfg = SimpleNamespace(learner_threads=requested, worker_cores=1)
    runner.n_workers = 2
    runner.learner = SimpleNamespace(agent=SimpleNamespace(set_threads=seen.append), thread_chooser=chooser)
    runner.evaluator = SimpleNamespace(busy=evaluating)
    runner.__dict__.update(attrs)
    runner.fit_threads()
    return seen[-1]


def test_fit_threads_by_strategy_pause_and_evaluation(monkeypatch):
    monkeypatch.setattr("aptrl.machine.usable_cores", lambda: 4)
    assert _runner(AptRunner, evaluating=False) == 2  # two stepping workers
    assert _runner(AptRunner, evaluating=True) == 1
    assert _runner(AptRunner, evaluating=False, _paused=frozenset({0, 1})) == 4  # the limiter paused them
    assert _runner(AptRunner, evaluating=True, _paused=frozenset({0, 1})) == 3
    assert _runner(LockstepRunner, evaluating=False) == 4  # ST/SPT workers wait while it updates
    assert _runner(LockstepRunner, evaluating=True) == 3
    assert _runner(LockstepRunner, evaluating=False, requested=1) == 1  # --learner-threads 1
    slower = ThreadChooser()
    slower._choices[4] = (1, slower.clock(), slower.hold)  # measured: 4 threads no faster than 1
    assert _runner(LockstepRunner, evaluating=False, chooser=slower) == 1
    assert _runner(AptRunner, evaluating=False, chooser=slower) == 1  # 2 free, not measured: 1 is timed first


def _st_update_threads(out, monkeypatch, cores: int, interactions: int, evaluation: dict) -> list[int]:  # noqa: ANN001
    """Train a small ST run on ``cores`` usable cores (as the learner sees them) into ``out``;
    the torch thread count of each of its updates."""
    monkeypatch.setattr("aptrl.machine.usable_cores", lambda: cores)
    threads: list[int] = []
    step = SAC.step

    def counting_step(self, batch):
        threads.append(torch.get_num_threads())
        return step(self, batch)

    monkeypatch.setattr(SAC, "step", counting_step)
    before = torch.get_num_threads()
    try:
        train(from_dict(TrainConfig, {
            "env": "target", "strategy": "st", "interactions": interactions, "progress": False, "out": str(out),
            "agent": {"hidden": (32, 32), "batch_size": 32},
            "schedule": {"learning_starts": 100, "random_steps": 100}, "eval": evaluation,
        }))
    finally:
        torch.set_num_threads(before)
    return threads


def test_st_learner_takes_the_idle_worker_core_and_gives_it_back_to_the_evaluator(tmp_path, monkeypatch):
    """A real ST run on 3 usable cores (as the learner sees them): its updates run on 3 threads
    while no evaluation runs and on 2 while one does, never more."""
    # the cores it is given, unmeasured: 3 threads on this 2-core machine are slower than 1
    monkeypatch.setattr(ThreadChooser, "choose", lambda self, free: free)
    threads = _st_update_threads(tmp_path / "st", monkeypatch, cores=3, interactions=600,
                                 evaluation={"every": 100, "episodes": 2})
    assert len(threads) >= 400
    assert set(threads) <= {2, 3}, sorted(set(threads))
    assert threads.count(3) > len(threads) // 2  # evaluations are short: most updates have every core


class _Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def _time(chooser: ThreadChooser, free: int, ms_per_update: dict[int, float], chunks: int = 4) -> int:
    """``chunks`` runs of 8 updates at the given speed per thread count; the count chosen after."""
    for _ in range(chunks):
        threads = chooser.choose(free)
        chooser.record(chooser.epoch, 8, 8 * ms_per_update[threads] / 1e3)
    return chooser.choose(free)


def test_chooser_keeps_one_thread_where_more_collapse_and_measures_again_later():
    clock, said = _Clock(), []
    chooser = ThreadChooser(trial_updates=16, hold=300.0, first_hold=300.0, clock=clock, log=said.append)
    collapse = {1: 14.0, 2: 318.0}  # measured beside a training run on a 2-core EPYC
    assert chooser.choose(2) == 1  # one thread timed first
    assert _time(chooser, 2, collapse, chunks=3) == 2  # the first run is warm-up: 16 timed, then 2
    assert _time(chooser, 2, collapse, chunks=3) == 1
    assert said and "14.0 ms per update on 1 thread, 318.0 ms on 2: 1" in said[-1]
    clock.t = 299.0
    assert _time(chooser, 2, {1: 14.0, 2: 7.0}) == 1  # the choice stands for its hold time
    clock.t = 301.0  # then both are timed again: the other job has gone, 2 threads win
    assert _time(chooser, 2, {1: 14.0, 2: 7.0}, chunks=3) == 2
    assert _time(chooser, 2, {1: 14.0, 2: 7.0}, chunks=3) == 2
    assert "7.0 ms on 2: 2," in said[-1]


def test_the_first_choice_is_timed_again_soon_and_later_ones_stand_longer():
    """The first choice is made beside the run's start-up: it stands for first_hold, and the
    choices after it for hold."""
    clock, said = _Clock(), []
    chooser = ThreadChooser(trial_updates=16, hold=300.0, first_hold=30.0, clock=clock, log=said.append)
    startup = {1: 40.0, 2: 37.0}  # two threads slowed by start-up work: one chosen
    _time(chooser, 2, startup, chunks=3)
    assert _time(chooser, 2, startup, chunks=3) == 1 and said[-1].endswith("for 30 s")
    clock.t = 29.0
    assert _time(chooser, 2, {1: 36.0, 2: 23.0}) == 1  # stands for its 30 s
    clock.t = 31.0  # timed again, now that the start-up is over: 2 threads, for 300 s
    _time(chooser, 2, {1: 36.0, 2: 23.0}, chunks=3)
    assert _time(chooser, 2, {1: 36.0, 2: 23.0}, chunks=3) == 2 and said[-1].endswith("for 300 s")
    clock.t = 31.0 + 299.0
    assert _time(chooser, 2, {1: 36.0, 2: 40.0}) == 2
    with pytest.raises(ValueError, match="first_hold"):
        ThreadChooser(first_hold=0)


def test_one_slow_run_of_updates_does_not_decide_the_choice():
    """A trial is judged by the median of its runs of updates: one run slowed by another
    process (here 2 threads once at 400 ms an update among runs at 23 ms) leaves 2 threads
    chosen, where its total time would have chosen 1."""
    chooser = ThreadChooser(trial_updates=24, clock=_Clock())
    assert chooser.choose(2) == 1
    chooser.record(chooser.epoch, 8, 0.3)  # the warm-up run
    for _ in range(3):
        chooser.record(chooser.epoch, 8, 8 * 0.036)
    assert chooser.choose(2) == 2
    chooser.record(chooser.epoch, 8, 1.0)  # warm-up
    for seconds in (8 * 0.023, 8 * 0.400, 8 * 0.023):
        chooser.record(chooser.epoch, 8, seconds)
    assert chooser.choose(2) == 2  # the total, 3.5 s for 24 updates, would say 1


@pytest.mark.parametrize(("many", "chosen"), [(11.0, 2), (19.0, 1)])
def test_chooser_wants_more_threads_to_be_faster_by_its_margin(many, chosen):
    chooser = ThreadChooser(trial_updates=16, margin=1.1, clock=_Clock())
    _time(chooser, 2, {1: 20.0, 2: many}, chunks=3)
    assert _time(chooser, 2, {1: 20.0, 2: many}, chunks=3) == chosen


def test_chooser_counts_no_updates_that_straddle_a_change():
    chooser = ThreadChooser(trial_updates=8, clock=_Clock())
    assert chooser.choose(1) == 1  # one free core: nothing to measure
    chooser.record(chooser.epoch, 8, 0.1)
    assert not chooser._trials
    chooser.choose(2)
    epoch = chooser.epoch
    chooser.record(epoch, 8, 0.1)  # warm-up, not counted
    chooser.choose(1)  # the workers resumed during the next run of updates
    chooser.record(epoch, 8, 5.0)
    assert chooser._trials[2] == {}
    chooser.choose(2)
    chooser.record(chooser.epoch, 8, 0.1)  # warm-up again after the change
    chooser.record(chooser.epoch, 8, 0.1)
    assert chooser._trials[2] == {1: [(0.1 / 8, 8)]}


def test_chooser_refuses_bad_settings_by_name():
    for kwargs, name in [({"trial_updates": 0}, "trial_updates"), ({"margin": 0.9}, "margin"), ({"hold": 0}, "hold")]:
        with pytest.raises(ValueError, match=name):
            ThreadChooser(**kwargs)


def test_a_cpu_learner_times_its_thread_counts_and_logs_the_choice(tmp_path, monkeypatch):
    """A real ST run given 2 free cores: the learner times 1 and 2 threads from its own updates
    and says what it chose in events.log; its updates ran on those two counts only."""
    threads = _st_update_threads(tmp_path / "st", monkeypatch, cores=2, interactions=400,
                                 evaluation={"every": 1000, "episodes": 1})
    events = (tmp_path / "st" / "events.log").read_text()
    assert "learner threads with 2 free cores: " in events, events
    assert set(threads) == {1, 2}, sorted(set(threads))
