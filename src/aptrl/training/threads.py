"""The learner's torch thread count, measured: more than one thread only while more is faster.

:func:`aptrl.training.learner.learner_threads` gives a CPU learner the cores that the run's
own processes leave it (paused workers, an idle evaluator). It cannot see other jobs on the
machine. Where another process takes one of those cores, threads that wait for each other
at every parallel region of an update collapse: on a 2-core AMD EPYC (Zen 2) beside a job that
keeps one core busy, the paper's SAC learner ran 166 ms per update on 2 threads against 69 ms
on one, where alone 2 threads took 41 ms against 59 (benchmarks/learner_threads_shared.py).
:class:`ThreadChooser` therefore times the updates on one thread and on all the free cores
and keeps the faster, for a while, then measures again (the other job may have ended).
"""

from __future__ import annotations

import time
from collections.abc import Callable


class ThreadChooser:
    """Chooses between 1 thread and ``free`` threads by the measured time per update.

    The runner calls :meth:`choose` with the free cores whenever they may have changed; the
    learner calls :meth:`record` after each run of updates with the :attr:`epoch` it read
    before them. Every change of the free cores or of the chosen count starts a new epoch;
    updates that straddle a change are not counted, nor the first run of updates after one
    (the thread pool warming up).

    Args:
        trial_updates: updates timed for each of the two counts before choosing.
        margin: ``free`` threads are kept only if at least this much faster than one.
        hold: seconds a choice stands before both counts are timed again.
        first_hold: seconds the first choice for a number of free cores stands: it is made
            in the run's first seconds, beside start-up work (Ray's actors and daemons
            starting), and one such choice of 1 thread held for ``hold`` cost a 120-s KS run
            a third of its updates.
        clock: seconds, monotonic (a test passes its own).
        log: called with a message when a choice is made.
    """

    def __init__(self, trial_updates: int = 24, margin: float = 1.1, hold: float = 300.0, first_hold: float = 30.0,
                 clock: Callable[[], float] = time.monotonic, log: Callable[[str], None] | None = None) -> None:
        if trial_updates < 1:
            raise ValueError(f"trial_updates must be >= 1, got {trial_updates}")
        if not margin >= 1.0:
            raise ValueError(f"margin must be >= 1, got {margin}")
        if not hold > 0:
            raise ValueError(f"hold must be > 0 seconds, got {hold}")
        if not first_hold > 0:
            raise ValueError(f"first_hold must be > 0 seconds, got {first_hold}")
        self.trial_updates = int(trial_updates)
        self.margin = float(margin)
        self.hold = float(hold)
        self.first_hold = float(first_hold)
        self.clock = clock
        self.log = log or (lambda msg: None)
        self.free = 0
        self.threads = 0
        self.epoch = 0
        self._warm_epoch = -1
        self._choices: dict[int, tuple[int, float, float]] = {}  # free cores -> (threads, when chosen, held for)
        # free -> threads -> the trial's runs of updates: (seconds per update, updates)
        self._trials: dict[int, dict[int, list[tuple[float, int]]]] = {}

    def _chosen(self, free: int) -> int | None:
        choice = self._choices.get(free)
        if choice is not None and self.clock() - choice[1] < choice[2]:
            return choice[0]
        return None

    def choose(self, free: int) -> int:
        """The thread count to use now, with ``free`` cores left to the learner."""
        free = max(1, int(free))
        if free != self.free:
            self.free = free
            self.epoch += 1
        threads = 1 if free == 1 else self._chosen(free)
        if threads is None:
            trial = self._trials.setdefault(free, {})
            pending = [n for n in (1, free) if sum(u for _, u in trial.get(n, [])) < self.trial_updates]
            threads = pending[0] if pending else self._decide(free, trial)
        if threads != self.threads:
            self.threads = threads
            self.epoch += 1
        return threads

    @staticmethod
    def _per_update(runs: list[tuple[float, int]]) -> float:
        """Seconds per update of a trial: the median over its runs of updates, weighted by
        their updates, so that one run slowed by another process (a worker let go for a
        moment, a daemon waking) does not decide alone."""
        half, seen = sum(u for _, u in runs) / 2.0, 0
        for per_update, updates in sorted(runs):
            seen += updates
            if seen >= half:
                return per_update
        raise ValueError("a trial with no runs of updates")

    def _decide(self, free: int, trial: dict[int, list[tuple[float, int]]]) -> int:
        one = self._per_update(trial[1])
        many = self._per_update(trial[free])
        threads = free if many * self.margin < one else 1
        hold = self.hold if free in self._choices else self.first_hold
        self._choices[free] = (threads, self.clock(), hold)
        del self._trials[free]
        why = "" if threads == free else f" (not {self.margin:g}x faster: another process may share the cores)"
        self.log(f"learner threads with {free} free cores: {one * 1e3:.1f} ms per update on 1 thread, "
                 f"{many * 1e3:.1f} ms on {free}: {threads}{why}, for {hold:.0f} s")
        return threads

    def record(self, epoch: int, updates: int, seconds: float) -> None:
        """``updates`` gradient steps took ``seconds``, all of them in ``epoch``."""
        if epoch != self.epoch or updates <= 0 or self.free <= 1 or self._chosen(self.free) is not None:
            return
        if self._warm_epoch != epoch:  # the first run after a change warms the thread pool
            self._warm_epoch = epoch
            return
        self._trials.setdefault(self.free, {}).setdefault(self.threads, []).append((seconds / updates, updates))
