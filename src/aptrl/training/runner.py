"""Runners: one :class:`~aptrl.training.learner.Learner` scheduled against N workers.

- **APT** (paper Algorithm 2, section 2.3, :class:`AptRunner`): workers step continuously
  and the learner updates continuously; neither waits for the other. The learner's only
  bound is the update-to-data limiter.
- **ST** (paper Algorithm 1) and **SPT** (:class:`LockstepRunner`): each iteration every
  environment takes ``n_i`` steps, the learner waits for the slowest, then updates; no
  environment steps during updates. ST is SPT with one worker.

A runner owns what needs processes: the backend (workers, any :class:`~aptrl.training.backends.Backend`),
the evaluator, the signal handlers and the loop. It builds the learner with its hooks (weights
published to the backend, the event log, the progress bar, the pacing of the workers after
each update); the checkpointer and the telemetry are handed in. Between updates the loop
calls :meth:`Runner.housekeeping`, which runs the named periodic tasks of
:mod:`aptrl.training.periodic` that are due; the strategies differ only in :meth:`Runner.loop`.

Each evaluation's weights stay with the runner's :class:`~aptrl.training.policy_keeper.PolicyKeeper`
until its result comes back; then they are kept as ``policies/last.pt`` and, when it is the
best so far, ``policies/best.pt``.
"""

from __future__ import annotations

import dataclasses
import os
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from aptrl.envs.rewards import NEVER
from aptrl.envs.spec import EnvSpec
from aptrl.machine import boot_id, cpu_summary
from aptrl.training.backends import Backend, LocalBackend
from aptrl.training.checkpointer import Checkpointer
from aptrl.training.config import TrainConfig
from aptrl.training.evaluator import EvalRequest, EvalSetup, Evaluator
from aptrl.training.learner import Learner, learner_threads
from aptrl.training.limiter import RateLimiter
from aptrl.training.pacing import LowUTDWatch, PauseReview
from aptrl.training.periodic import (
    Checkpoints,
    EvalResults,
    EvalSchedule,
    MetricsRows,
    PeriodicTask,
    RunState,
    ThreadFitting,
    WorkerHealth,
)
from aptrl.training.policy_keeper import PolicyKeeper
from aptrl.training.rundir import RunDir
from aptrl.training.telemetry import Telemetry
from aptrl.training.worker import EnvInfo

BackendFactory = Callable[..., Backend]
"""Builds a run's backend from :class:`~aptrl.training.backends.WorkerBackend`'s keyword arguments."""


@dataclass
class TrainResult:
    """What a finished (or interrupted) run reports."""

    run_dir: Path
    interactions: int
    updates: int
    wall_time: float
    final_test_return: float
    interrupted: bool


class _Terminate(Exception):
    """SIGTERM turned into an exception in the main thread."""


def _raise_terminate(signum: int, frame: Any) -> None:
    raise _Terminate()


@dataclass(frozen=True)
class RunSpec:
    """What a run is, for its runner: the configuration, the environment and the run folder."""

    cfg: TrainConfig
    env_spec: EnvSpec
    env_info: EnvInfo
    n_workers: int
    run_dir: RunDir
    resolved_config: dict[str, Any]
    """The configuration as ``config.json`` records it (a checkpoint keeps it)."""


class Runner:
    """Backend, evaluator, signals and the loop around a learner (subclasses give the loop).

    Args:
        spec: the run (configuration, environment, run folder).
        telemetry: the run's rows, events and clock.
        checkpointer: where its states go.
        backend: builds the backend from :class:`~aptrl.training.backends.WorkerBackend`'s
            keyword arguments; ``None``: by ``cfg.backend`` (local processes or Ray actors).
    """

    def __init__(self, spec: RunSpec, telemetry: Telemetry, checkpointer: Checkpointer,
                 backend: BackendFactory | None = None) -> None:
        cfg = spec.cfg
        self.cfg = cfg
        self.env_spec, self.env_info, self.n_workers = spec.env_spec, spec.env_info, spec.n_workers
        self.run_dir, self.resolved_config = spec.run_dir, spec.resolved_config
        self.telemetry = telemetry
        self.checkpointer = checkpointer
        self.backend_factory = backend
        self.learner = Learner(cfg, spec.env_info, publish=self.publish, log=telemetry.log,
                               on_ingest=telemetry.progress, after_step=self.after_step)
        self.state = RunState()
        self.stopped_by = "interactions"
        self.backend: Backend  # built when the run starts (make_backend)
        self.evaluator: Evaluator  # likewise (make_evaluator)
        self.tasks: list[PeriodicTask] = []  # the housekeeping, built with them (make_tasks)
        self.eval_schedule = EvalSchedule(cfg.eval.every, cfg.eval.every_seconds, lambda: self.learner.interactions,
                                          telemetry.now, self.submit_eval)
        self.checkpoints = Checkpoints(cfg.checkpoint_interval, cfg.checkpoint_keep, lambda: self.learner.interactions,
                                       lambda: self.learner.updates, telemetry.now, lambda keep: self.checkpoint(keep),
                                       telemetry.log)
        self._resubmit: list[EvalRequest] = []  # in flight at the checkpoint resumed from
        self.policies = PolicyKeeper(self.run_dir.path, cfg, self.env_spec, self.env_info,
                                     self.learner.agent.actor_spec(), self.learner.rewards.names(),
                                     self.learner.rewards.constants, telemetry.log)

    # ------------------------------------------------------------------ components
    def make_backend(self) -> Backend:
        cfg = self.cfg
        agent = self.learner.agent
        common: dict[str, Any] = {
            "env_spec": self.env_spec,
            "env_info": self.env_info,
            "actor_spec": agent.actor_spec(),
            "n_workers": self.n_workers,
            "seed": cfg.seed,
            # a resumed run does not repeat the random-action phase it already had
            "random_steps": max(0, cfg.schedule.random_steps - self.learner.interactions),
            "n_params": agent.actor_flat_weights().size,
            "ring_capacity": cfg.ring_capacity,
            "lockstep": cfg.strategy in ("st", "spt"),
            "generation": self.state.generation,
            "max_restarts": cfg.max_restarts,
            "restart_window": cfg.restart_window,
            "step_timeout": cfg.step_timeout,
        }
        if self.backend_factory is not None:
            return self.backend_factory(**common)
        if cfg.backend == "ray":
            from aptrl.training.ray_backend import RayBackend

            return RayBackend(**common, address=cfg.ray_address, cpus_per_worker=cfg.cpus_per_worker or 1.0)
        return LocalBackend(**common)

    def make_evaluator(self) -> Evaluator:
        cfg, learner = self.cfg, self.learner
        return Evaluator(
            EvalSetup(
                self.env_spec,
                self.env_info,
                learner.agent.actor_spec(),
                cfg.eval.episodes,
                cfg.eval.seed,
                str(self.run_dir.episodes) if cfg.eval.save_episodes else None,
                learner.rewards.names(),
                learner.rewards.constants,
                tuple(cfg.eval.options_of(j) for j in range(cfg.eval.episodes)) if cfg.eval.reset_options else (),
            )
        )

    def write_pids(self) -> None:
        """``workers.json``: the processes of the run (for operators and the no-orphan tests)."""
        self.run_dir.write_json(
            "workers.json",
            {"learner": os.getpid(), "workers": self.backend.pids(), "evaluator": self.evaluator.proc.pid},
        )

    def make_tasks(self) -> list[PeriodicTask]:
        """The housekeeping's periodic tasks, in the order it looks at them (:mod:`.periodic`)."""
        telemetry = self.telemetry
        return [
            WorkerHealth(self.backend, self.state, telemetry.log, on_replaced=self.write_pids),
            self.eval_schedule,
            EvalResults(self.evaluator, self.state, self.record_evals, telemetry.log, on_restart=self.write_pids),
            ThreadFitting(self.fit_threads),
            MetricsRows(self.cfg.metrics_interval, lambda: telemetry.last_row_time, self.write_metrics),
            self.checkpoints,
        ]

    def publish(self, flat: Any, version: int) -> None:
        """The learner's hook: new weights go to the workers."""
        self.backend.publish(flat, version)

    def after_step(self) -> None:
        """The learner's hook after each gradient update (nothing unless the strategy paces)."""

    # ------------------------------------------------------------------ resume
    def restore(self, saved: dict[str, Any], next_eval_index: int,
                pending: list[dict[str, Any]] | None = None, weights: list[Any] | None = None) -> None:
        """Continue the runner's counters of a checkpoint (its ``meta["runner"]``); the
        evaluation index goes on from the last evaluation row kept. ``pending``: the
        evaluations that were in flight at the checkpoint (with their ``weights``), run again
        first, under the next indices."""
        self.state = RunState(**saved)
        self.state.generation += 1
        self.state.eval_index = next_eval_index
        self._resubmit = [EvalRequest(**{**fields, "weights": np.asarray(w, dtype=np.float32)})
                          for fields, w in zip(pending or [], weights or [])]
        self.eval_schedule.restore(self.state.wall_time, self.learner.interactions)
        self.checkpoints.restore(self.state.wall_time, self.learner.interactions)
        best = self.policies.best
        if best is not None and best["eval_index"] >= next_eval_index:
            self.telemetry.log(
                f"policies/best.pt is of evaluation {best['eval_index']} (test return "
                f"{best['test_return']:.6g}), made after the checkpoint and cut from eval.csv; it stays the "
                f"best until an evaluation matches it")

    # ------------------------------------------------------------------ housekeeping
    def housekeeping(self) -> None:
        """Between updates: run each periodic task that is due now (:meth:`make_tasks`)."""
        now = self.telemetry.now()
        for task in self.tasks:
            if task.due(now):
                task.run()

    def running_workers(self) -> int:
        """Workers that take a core while the learner updates (every one, unless the
        strategy knows better)."""
        return self.n_workers

    def fit_threads(self) -> None:
        """Give the learner the cores the workers and the evaluator leave it now
        (:func:`learner_threads`), or one thread where its chooser measured more to be slower
        (:class:`~aptrl.training.threads.ThreadChooser`); a no-op when the count is unchanged."""
        free = learner_threads(self.cfg.learner_threads, self.running_workers() * self.cfg.worker_cores,
                               self.evaluator.busy)
        chooser = self.learner.thread_chooser
        self.learner.agent.set_threads(free if chooser is None else chooser.choose(free))

    def write_metrics(self) -> None:
        self.telemetry.write_metrics(
            self.learner,
            self.backend.worker_stats(),
            self.state.restarts,
            self.evaluator.skipped,
            self.state.step_timeouts,
            self.state.evaluator_restarts,
        )

    def record_evals(self, done: list[tuple[EvalRequest, dict[str, float]]]) -> None:
        """Log finished evaluations and show them to the learner (a reward stage may begin
        on a plateau of the test return; a dinkelbach stage takes its test efficiency)."""
        self.telemetry.write_evals(done)
        self.policies.keep(done)
        for req, summary in done:
            efficiency = summary.get("test_efficiency_final")
            if self.learner.rewards.observe_eval(req.stage, float(summary["test_return"]), req.updates,
                                                 bool(summary.get("test_failed", 0)),
                                                 None if efficiency is None else float(efficiency)):
                self.write_reward_schedule()

    # ------------------------------------------------------------------ evaluations
    def write_reward_schedule(self) -> None:
        """``reward_schedule.json``: the stages with the starts they had in this run (a stage
        that begins on a plateau has its start only here)."""
        schedule = self.learner.rewards.schedule
        if schedule is not None:
            self.run_dir.write_json("reward_schedule.json", {"spec": schedule.spec(), "stages": [
                [name, None if start == NEVER else start] for name, start in schedule.stages]})

    def submit_eval(self) -> None:
        learner = self.learner
        if self.cfg.eval.wait:  # every due evaluation runs: finish the one running first
            # (an hour: a first fin-ray evaluation compiles kernels and makes its periodic starts)
            self.record_evals(self.evaluator.drain(timeout=3600.0))
        weights = learner.agent.actor_flat_weights()
        self.policies.hold(self.state.eval_index, weights)  # kept as a policy once its result is in
        self.evaluator.submit(
            EvalRequest(
                index=self.state.eval_index,
                interactions=learner.interactions,
                updates=learner.updates,
                wall_time=self.telemetry.now(),
                version=learner.updates,
                weights=weights,
                stage=learner.eval_stage(),
            )
        )
        self.state.eval_index += 1
        self.state.last_eval_interactions = learner.interactions

    def checkpoint(self, keep: bool = False) -> Path:
        """Learner state, runner counters, log row counts and the transitions new since the
        last checkpoint (:class:`Checkpointer`); never a copy of the whole buffer. ``keep``:
        never pruned (``checkpoint_keep``)."""
        from aptrl import __version__

        learner = self.learner
        self.state.wall_time = self.telemetry.now()
        counts = self.telemetry.counts()
        meta = {
            "aptrl_version": __version__,
            "config": self.resolved_config,
            "interactions": learner.interactions,
            "updates": learner.updates,
            "wall_time": self.state.wall_time,
            "runner": dict(vars(self.state)),
            "telemetry": counts,
        }
        state = learner.state_dict()
        # evaluations in flight: their weights are not the learner's any more, so they are kept
        evaluator = getattr(self, "evaluator", None)  # none before the run starts
        pending = evaluator.pending() if evaluator is not None else []
        meta["pending_evals"] = [
            {f.name: getattr(r, f.name) for f in dataclasses.fields(r) if f.name != "weights"} for r in pending]
        state["pending_eval_weights"] = [torch.from_numpy(np.array(r.weights, dtype=np.float32)) for r in pending]
        new = learner.take_unflushed()
        try:
            path = self.checkpointer.save(state, meta, new, keep=keep)
        except BaseException:
            learner.unflushed.insert(0, new)  # not written: the next checkpoint writes them
            raise
        self.telemetry.checkpointed(counts)
        return path

    def budget_left(self) -> bool:
        """Interactions still to collect and wall time (``time_limit``) still left."""
        limit = self.cfg.time_limit
        if limit and self.telemetry.now() >= limit:
            self.stopped_by = "time_limit"
            return False
        return self.learner.interactions < self.cfg.interactions

    # ------------------------------------------------------------------ the run
    def loop(self) -> None:
        raise NotImplementedError

    def run(self) -> TrainResult:
        """Run the strategy to the interaction budget, or until interrupted."""
        cfg, learner, telemetry = self.cfg, self.learner, self.telemetry
        telemetry.open_progress(learner.interactions)
        self.backend = self.make_backend()
        self.evaluator = self.make_evaluator()
        self.tasks = self.make_tasks()
        for req in self._resubmit:  # in flight when the run was stopped
            self.policies.hold(self.state.eval_index, req.weights)
            self.evaluator.submit(dataclasses.replace(req, index=self.state.eval_index))
            self.state.eval_index += 1
        self._resubmit = []
        interrupted = failed = False
        old_term, old_int = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
        telemetry.start_clock(self.state.wall_time, learner.interactions, learner.updates)
        # who runs it and to what end, for `aptrl status` (a SIGKILL leaves "running" here; the
        # pid on this boot tells a dead run from a live one)
        self.run_dir.status("running", pid=os.getpid(), boot_id=boot_id(), budget=cfg.interactions,
                            time_limit=cfg.time_limit or None)
        self.write_reward_schedule()  # as of the checkpoint, on a resume
        try:
            signal.signal(signal.SIGTERM, _raise_terminate)
            # explicitly: a process started in the background by a shell inherits SIGINT ignored,
            # and kill -INT must still stop the run cleanly
            signal.signal(signal.SIGINT, signal.default_int_handler)
            learner.publish()  # version 0: workers act with the initial policy after the random phase
            self.backend.start()
            self.write_pids()
            telemetry.log(
                f"training {cfg.env} with {cfg.strategy.upper()} x{self.n_workers} ({cfg.algo}), "
                f"{cfg.interactions} interactions -> {self.run_dir.path}, on {cpu_summary()}"
            )  # each leg of a resumed run names its own machine here
            if cfg.agent.init_actor and learner.updates == 0:
                warm = cfg.agent.actor_warmup_updates
                telemetry.log(f"actor started from {cfg.agent.init_actor} (agent.init_actor)"
                              + (f"; it waits while the critics make their first {warm} updates" if warm else ""))
            self.loop()
            if self.stopped_by == "time_limit":
                telemetry.log(f"time limit of {cfg.time_limit:g} s reached at {learner.interactions} interactions")
            self.backend.close()
            if self.state.eval_index == 0 or self.state.last_eval_interactions != learner.interactions:
                self.submit_eval()  # the final policy is always evaluated
            self.record_evals(self.evaluator.drain())
        except (KeyboardInterrupt, _Terminate):
            interrupted = True
            telemetry.log("interrupted: stopping workers and writing a final checkpoint")
        except BaseException as exc:
            failed = True
            self.run_dir.status("failed", error=repr(exc))
            raise
        finally:
            signal.signal(signal.SIGTERM, old_term)
            signal.signal(signal.SIGINT, old_int)
            self.backend.close()
            self.evaluator.close()
            learner.close()  # the prefetcher's thread; a checkpoint below starts none
            self.write_metrics()
            self.checkpoint()
            telemetry.close("failed" if failed else "interrupted" if interrupted else "finished")
        wall = telemetry.now()
        self.run_dir.status(
            "interrupted" if interrupted else "finished",
            interactions=learner.interactions,
            updates=learner.updates,
            wall_time=wall,
            final_test_return=telemetry.latest_test_return,
            **({} if interrupted else {"stopped_by": self.stopped_by}),
        )
        return TrainResult(
            self.run_dir.path, learner.interactions, learner.updates, wall, telemetry.latest_test_return, interrupted
        )


class AptRunner(Runner):
    """APT, paper Algorithm 2: the workers free-running (started once, never waited for).

    With a two-sided limiter (``schedule.min_utd``) the workers on the learner's machine
    pause between steps while the learner is behind the band, and the learner takes the
    cores they leave (``agent.set_threads``). Under ``auto`` only those whose pause is
    measured to free the learner's cores pause (:class:`~aptrl.training.pacing.PauseReview`);
    a number pauses every worker on the learner's machine; workers elsewhere never pause.
    Whatever pauses, :class:`~aptrl.training.pacing.LowUTDWatch` warns when the learner stays
    far below its target with no worker paused."""

    _paused: frozenset[int] = frozenset()  # asked to pause now (:meth:`set_paused`)
    _pausable: frozenset[int] = frozenset()  # those the limiter pauses when the learner is behind
    _colocated: list[bool] | None = None  # per worker: on the learner's machine
    _review: PauseReview | None = None  # min_utd auto: the measured decision
    _pacing = False  # the two-sided limiter pauses workers of this backend
    PACING_LOOK = 1.0
    """Seconds between two looks at the workers' places and the low-UTD watch."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._low_utd = LowUTDWatch()
        self._next_look = 0.0

    def loop(self) -> None:
        """Algorithm 2 of the paper. The workers (``interact_with_env`` there) were started
        with the backend and step on their own, each storing its transitions and resetting
        its env at an episode's end; this loop is the other branch of "do in parallel":
        update the networks on data sampled from the replay buffer, with the UTD limiter as
        its only bound, until the budget is spent ("while not converge"). The caller then
        sends the workers their terminate signal (:meth:`Runner.run` closes the backend)."""
        learner, backend = self.learner, self.backend
        chunk = self.cfg.schedule.update_chunk
        self.start_pacing()
        try:
            while self.budget_left():  # "while not converge": the interaction budget or the time limit
                learner.ingest(backend.drain())  # the transitions the workers stored since the last look
                if self._pacing:
                    self.pace()
                n = min(learner.allowed_updates(), chunk)  # the UTD limiter bounds the learner
                if n > 0:
                    learner.update(n)  # "update theta on data sampled from D"; publishes every publish_every
                else:
                    time.sleep(0.0005)  # the limiter holds the learner; workers keep stepping
                self.housekeeping()
                self.review_pacing()
        finally:
            self._pacing = False
            if self._paused:
                self.set_paused(frozenset())

    def start_pacing(self) -> None:
        """Set up the two-sided limiter's pauses, where the limiter and the backend have them."""
        learner, backend = self.learner, self.backend
        self._pacing = pacing = learner.paces_workers and backend.supports_pause
        self._colocated = backend.colocated()
        if not pacing:
            return
        assert isinstance(learner.limiter, RateLimiter)
        sched = self.cfg.schedule
        band = (f"workers pause below min_utd {sched.min_utd} ({learner.limiter.lower.pieces}), the learner "
                f"waits above max_utd {sched.max_utd}")
        if sched.min_utd == "auto":
            self._review = PauseReview(self.n_workers, learner.agent.device.type == "cpu", self.telemetry.log)
            self.telemetry.log(f"two-sided rate limiter: {band}; which workers pause is measured: those on the "
                               f"learner's machine whose CPU share frees it cores (aptrl.training.pacing)")
        else:
            self._pausable = self._here()
            self.telemetry.log(f"two-sided rate limiter: {band}; workers on other machines never pause")

    def after_step(self) -> None:
        """Looked at after every update, not every chunk: a free env's workers write hundreds
        of transitions during one chunk of a slow learner."""
        if self._pacing:
            self.pace()

    def _here(self) -> frozenset[int]:
        colocated = self._colocated if self._colocated is not None else [True] * self.n_workers
        return frozenset(k for k, here in enumerate(colocated) if here)

    def review_pacing(self) -> None:
        """``auto``'s review when due; once per :attr:`PACING_LOOK` where the workers are (a
        Ray replacement may land elsewhere) and the low-UTD watch."""
        now = self.telemetry.now()
        learner, backend, review = self.learner, self.backend, self._review
        reviewing = review is not None and review.due(now)  # often while measuring, then every 30 s
        if now < self._next_look and not reviewing:
            return
        self._colocated = backend.colocated()
        if review is not None:
            if reviewing:
                review.review(now, backend.worker_stats(), self._colocated)
            self._pausable = review.decision.workers & self._here()
        elif self._pacing:
            self._pausable = self._here()
        if self._pacing:
            self.pace()
        if now < self._next_look:
            return
        self._next_look = now + self.PACING_LOOK
        warning = self._low_utd.observe(now, learner.interactions, learner.updates,
                                        learner.limiter.budget(learner.interactions), bool(self._paused),
                                        self.why_not_paused())
        if warning:
            self.telemetry.log(warning)

    def why_not_paused(self) -> str:
        """Why no worker is paused, for the low-UTD warning."""
        sched = self.cfg.schedule
        if self._review is not None:
            return self._review.decision.reason
        if self._pacing:
            if not self._pausable:
                return "no worker runs on the learner's machine"
            return f"min_utd {sched.min_utd} was not reached"
        if sched.min_utd == "off":
            return "schedule.min_utd is off"
        if self.learner.agent.device.type != "cpu":
            return "min_utd auto never pauses for a GPU learner"
        return "the workers are never paused in this configuration"

    def pace(self) -> None:
        """Pause or resume the workers by the two-sided limiter."""
        behind = not self.learner.workers_may_run(self.backend.in_flight())
        target = self._pausable if behind else frozenset()
        if target != self._paused:
            self.set_paused(target)

    def running_workers(self) -> int:
        """Workers stepping on the learner's machine (a paused one, or one elsewhere, leaves it its core)."""
        return len(self._here() - self._paused)

    def set_paused(self, workers: frozenset[int]) -> None:
        # threads = the cores the stepping workers leave; more than free cores slows every update
        before = self.running_workers()
        self._paused = frozenset(workers)
        resuming = self.running_workers() > before
        if resuming:
            self.fit_threads()  # fewer threads before the workers take the cores
        self.backend.pause_workers(self._paused)
        if not resuming:
            self.fit_threads()


class LockstepRunner(Runner):
    """ST (paper Algorithm 1) and its synchronous parallel version SPT."""

    def running_workers(self) -> int:
        # the learner updates only once every released step is in: the workers wait for
        # their next permit meanwhile, so the learner may take their cores
        return 0

    def loop(self) -> None:
        learner, backend = self.learner, self.backend
        n_i = self.cfg.schedule.collect_steps
        while self.budget_left():
            per_worker = -(-learner.budget_left() // self.n_workers)
            backend.release_steps(max(1, min(n_i, per_worker)))
            while backend.pending() > 0:  # wait for the slowest environment
                learner.ingest(backend.drain())
                if backend.pending() > 0:
                    time.sleep(0.0002)
                    self.housekeeping()
            learner.update(learner.allowed_updates())
            learner.publish()
            self.housekeeping()


RUNNERS: dict[str, type[Runner]] = {"st": LockstepRunner, "spt": LockstepRunner, "apt": AptRunner}
