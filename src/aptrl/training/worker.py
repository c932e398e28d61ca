"""Environment workers: one environment, one CPU copy of the actor, a loop that never waits
for the learner.

A worker knows its environment only through ``gymnasium.make(id, **kwargs)``. Each step
it (1) picks up newer actor weights if the learner published any (a version compare, no
blocking), (2) acts, (3) steps the env, (4) writes the transition into its shared-memory
ring, and (5) resets independently at the end of an episode. In lock-step mode (SPT) it
additionally takes one permit per step from the scheduler — that wait is the
synchronisation cost SPT pays and APT does not.

Faults stay inside the worker: an env that raises or returns non-finite values is
reported, the step is dropped (the episode simply ends there, so the last stored
transition is bootstrapped like a truncation), the env is rebuilt and the worker goes on.
An env that ends an episode on its own failure sets ``info["aborted"]`` (a message):
that step is dropped too and the env is reset, not rebuilt.
"""

from __future__ import annotations

import math
import os
import signal
import time
import traceback
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from aptrl.actions import is_unit_box
from aptrl.actions import scale_action as to_env_units
from aptrl.envs.spec import EnvSpec
from aptrl.training.cputime import StepClock

# Stats slots per worker in the shared stats array (float64, single writer: the worker).
(
    STAT_ACTIVE,
    STAT_WAIT,
    STAT_STEPS,
    STAT_EPISODES,
    STAT_FAULTS,
    STAT_LAST_RETURN,
    STAT_HEARTBEAT,
    STAT_STEP_START,
    STAT_PAUSED,
    STAT_CPU,
    STAT_STEP_WALL,
    STAT_RUNQ_WAIT,
) = range(12)
N_STATS = 12
"""``STAT_STEP_START``: wall-clock time (``time.time``) the running ``env.step`` began, 0 between
steps; the backend's ``step_timeout`` watches it. ``STAT_PAUSED``: seconds paused by the rate
limiter (APT workers sharing cores with the learner). ``STAT_CPU``, ``STAT_STEP_WALL`` and
``STAT_RUNQ_WAIT``: CPU seconds, wall seconds and seconds spent waiting for a core (the run
queue) of the worker's stepping (acting, ``env.step``, writing the transition; not a wait for
room in a full ring, a pause or a permit), summed over the steps of this process
(:class:`~aptrl.training.cputime.StepClock`): ``cpu / (wall - wait)`` over recent steps is
the worker's CPU share, the cores that pausing it would free (:mod:`aptrl.training.pacing`).
The CPU time is the worker process's (every thread of it, so an env's own solver threads
count), plus what the env reports in ``info[SOLVER_CPU_KEY]`` for work done in another
process. Like ``STAT_STEPS`` they start again from 0 in a replacement process."""
SOLVER_CPU_KEY = "solver_cpu_s"
"""``info`` key of an env whose step waits on a solver in another process (an external
solver): the CPU seconds that process spent on this step, added to the worker's CPU time.
Without it such a worker measures almost no CPU and the rate limiter's ``auto`` never pauses
it, which is right when the solver runs on other cores or machines and wrong when it shares
the learner's cores: an external solver on the learner's machine should report it. A value
that is not a finite number >= 0 is ignored."""
PAUSE_POLL = 0.002
"""Seconds between two looks at the pause flag while paused: a shorter sleep costs a paused
worker several percent of a core in wake-ups (0.5 ms: ~13 % measured), taken from the learner."""
CHECK_INTERVAL = 0.001  # seconds between two looks at the stop flag, parent and heartbeat


class EpisodeAborted(RuntimeError):
    """The env reported ``info["aborted"]``: its episode ended on a failure, no valid transition."""


@dataclass(frozen=True)
class EnvInfo:
    """What the learner needs to know about an environment, probed once."""

    obs_dim: int
    act_dim: int
    action_low: np.ndarray
    action_high: np.ndarray
    physics_keys: tuple[str, ...]
    unit_actions: bool
    """The env's action box is already [-1, 1]: actions pass through unscaled."""


def probe_env(spec: EnvSpec, reset_options: Sequence[dict[str, Any]] = ()) -> EnvInfo:
    """Build the env once to read its spaces; reject what off-policy continuous RL cannot train,
    and reset options (the evaluation's test starts) that its reset refuses, before any
    worker or evaluator starts."""
    import gymnasium as gym

    env = spec.make(with_cost=False)
    try:
        for i, opts in enumerate(reset_options):
            try:
                env.reset(seed=0, options=dict(opts))
            except Exception as exc:
                raise ValueError(f"{spec.env_id}: eval.reset_options[{i}] = {opts!r} is refused by its reset: "
                                 f"{exc}") from exc
        if not isinstance(env.action_space, gym.spaces.Box):
            raise ValueError(f"{spec.env_id}: action space must be continuous (Box), got {env.action_space}")
        if not isinstance(env.observation_space, gym.spaces.Box):
            raise ValueError(f"{spec.env_id}: observation space must be a Box, got {env.observation_space}")
        low = np.asarray(env.action_space.low, dtype=np.float64).ravel()
        high = np.asarray(env.action_space.high, dtype=np.float64).ravel()
        if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
            raise ValueError(f"{spec.env_id}: action space must be bounded, got {env.action_space}")
        keys = tuple(env.metadata.get("physics_keys", ()))
        return EnvInfo(
            obs_dim=int(np.prod(env.observation_space.shape)),
            act_dim=int(low.size),
            action_low=low,
            action_high=high,
            physics_keys=keys,
            unit_actions=is_unit_box(low, high),
        )
    finally:
        env.close()


def scale_action(a: np.ndarray, info: EnvInfo) -> np.ndarray:
    """Map the agent's action in [-1, 1] linearly onto the env's Box bounds
    (:func:`aptrl.actions.scale_action`, the formula a loaded policy uses too)."""
    return to_env_units(a, info.action_low, info.action_high, info.unit_actions)


@dataclass
class WorkerChannels:
    """Shared objects a worker talks through (handed over at process start)."""

    ring: Any  # TransitionRing
    weights: Any  # WeightBoard
    stop: Any  # StopFlag (is_set)
    stats: Any  # RawArray('d', n_workers * N_STATS)
    faults: Any  # MessageRing of (worker_id, message) (put_nowait)
    permits: Any = None  # Semaphore in lock-step mode (SPT), None for APT
    pause: Any = None  # this worker's pause flag (is_set) of the two-sided rate limiter, None where it never pauses


@dataclass(frozen=True)
class WorkerSetup:
    """Who a worker is and what it runs (picklable)."""

    worker_id: int
    env_spec: EnvSpec
    env_info: EnvInfo
    actor_spec: Any
    seed: int
    random_steps: int
    """Steps this worker acts uniformly at random before using the policy."""


class EnvWorker:
    """The loop of one environment worker (runs in a worker process, or inline in tests)."""

    def __init__(self, setup: WorkerSetup, channels: WorkerChannels) -> None:
        worker_id, env_info, seed = setup.worker_id, setup.env_info, setup.seed
        self.worker_id = worker_id
        self.env_spec = setup.env_spec
        self.info = env_info
        self.ch = channels
        self.seed = seed
        self.random_steps = setup.random_steps
        self.rng = np.random.default_rng(seed)
        self.actor = setup.actor_spec.build()
        self.actor.seed(seed)
        self.version = -1
        self.row = np.zeros(channels.ring.layout.width)
        v = channels.ring.layout.views(self.row)
        # one view per field, bound once: filling a row is a few slice assignments
        self._obs, self._action, self._reward, self._next_obs = v["obs"], v["action"], v["reward"], v["next_obs"]
        self._terminated, self._truncated, self._version = v["terminated"], v["truncated"], v["policy_version"]
        self._wall, self._duration, self._episode_step, self._physics = (
            v["wall_time"],
            v["step_duration"],
            v["episode_step"],
            v["physics"],
        )
        v["worker_id"][0] = worker_id
        self.stats = np.frombuffer(channels.stats, dtype=np.float64).reshape(-1, N_STATS)[worker_id]
        self.steps = 0
        self.clock = StepClock()  # STAT_CPU, STAT_STEP_WALL, STAT_RUNQ_WAIT
        self._solver_cpu = 0.0  # what the current step's env reported (SOLVER_CPU_KEY)
        self.rebuilds = 0
        self.env: Any = None
        os.environ["APTRL_WORKER_ID"] = str(worker_id)  # names an external env's case folders (aptrl.envs.external)
        self._build_env()

    # ------------------------------------------------------------------ phases
    def _build_env(self) -> None:
        if self.env is not None:
            try:
                self.env.close()
            except Exception:  # a broken env may fail to close too; it is discarded anyway
                pass
        self.env = self.env_spec.make(cost_seed=self.seed + 7 * self.rebuilds)
        obs, _ = self.env.reset(seed=self.seed + 7919 * self.rebuilds)
        self.obs = np.asarray(obs, dtype=np.float32).ravel()
        self.episode_step = 0
        self.episode_return = 0.0
        self.rebuilds += 1

    def _refresh_weights(self) -> None:
        """Load newer published weights, if any; never blocks beyond one memcpy."""
        if self.ch.weights.version() != self.version:
            flat, version = self.ch.weights.read()
            self.actor.load_flat_weights(flat)
            self.version = version

    def _act(self) -> tuple[np.ndarray, int]:
        if self.steps < self.random_steps:
            return self.rng.uniform(-1.0, 1.0, self.info.act_dim).astype(np.float32), -1
        self._refresh_weights()
        return self.actor.act(self.obs[None, :], deterministic=False)[0], self.version

    def _report_fault(self, exc: BaseException) -> None:
        self.stats[STAT_FAULTS] += 1
        tb = "".join(traceback.format_exception_only(type(exc), exc)).strip()
        msg = f"worker {self.worker_id}, episode step {self.episode_step}: {tb}; env rebuilt, episode truncated"
        try:
            self.ch.faults.put_nowait((self.worker_id, msg))
        except Exception:  # a full fault queue must not stop the simulation
            pass

    def step(self) -> float | None:
        """One interaction; returns the seconds spent waiting (ring full), or ``None`` when
        the env failed and no transition was produced. Its seconds (up to a wait for room in
        the ring) go into :attr:`clock` (``STAT_CPU``, ``STAT_STEP_WALL``,
        ``STAT_RUNQ_WAIT``), a failed step's too."""
        clock = self.clock
        clock.begin()
        self._solver_cpu = 0.0
        waited = self._step()
        clock.end(self._solver_cpu)
        self._publish_clock()
        return waited

    def _publish_clock(self) -> None:
        clock, stats = self.clock, self.stats
        stats[STAT_CPU], stats[STAT_STEP_WALL], stats[STAT_RUNQ_WAIT] = clock.cpu_s, clock.wall_s, clock.wait_s

    def _step(self) -> float | None:
        action, version = self._act()
        env_action = scale_action(action, self.info)
        t0 = time.perf_counter()
        self.stats[STAT_STEP_START] = time.time()
        try:
            next_obs, reward, terminated, truncated, info = self.env.step(env_action)
            next_obs = np.asarray(next_obs, dtype=np.float32).ravel()
            if not (math.isfinite(reward) and math.isfinite(float(next_obs.sum()))):
                raise FloatingPointError("environment returned a non-finite observation or reward")
            if info.get("aborted"):  # the env ended the episode itself (e.g. a diverged solver)
                raise EpisodeAborted(str(info["aborted"]))
            physics = [float(info[k]) for k in self.info.physics_keys]
            self._solver_cpu = solver_cpu(info)
        except EpisodeAborted as exc:
            self._report_fault(exc)
            self._reset_episode()
            return None
        except Exception as exc:
            self._report_fault(exc)
            self._build_env()
            return None
        finally:
            self.stats[STAT_STEP_START] = 0.0
        duration = time.perf_counter() - t0
        self._obs[:] = self.obs
        self._action[:] = action
        self._reward[0] = reward
        self._next_obs[:] = next_obs
        self._terminated[0] = bool(terminated)
        self._truncated[0] = bool(truncated)
        self._version[0] = version
        self._wall[0] = time.time()
        self._duration[0] = duration
        self._episode_step[0] = self.episode_step
        self._physics[:] = physics
        ring = self.ch.ring
        waited = 0.0
        if not ring.try_push_row(self.row):  # full: the wait for room is not stepping
            self.clock.stop()
            waited = ring.push_row(self.row, should_stop=self.ch.stop.is_set)
        self.steps += 1
        self.stats[STAT_STEPS] = self.steps
        self.episode_step += 1
        self.episode_return += float(reward)
        self.obs = next_obs
        if terminated or truncated:
            self.stats[STAT_EPISODES] += 1
            self.stats[STAT_LAST_RETURN] = self.episode_return
            self._reset_episode()
        return waited

    def _reset_episode(self) -> None:
        obs, _ = self.env.reset()
        self.obs = np.asarray(obs, dtype=np.float32).ravel()
        self.episode_step = 0
        self.episode_return = 0.0

    def run(self, parent_pid: int | None = None) -> None:
        """Step until told to stop, or until ``parent_pid`` (the process that forked this
        one: the learner's, or the fork server that ends with it) is no longer our parent.

        The stop flag, the parent check and the telemetry heartbeat cost microseconds;
        they run at most once per millisecond, not once per step of a cheap env.
        """
        start = time.perf_counter()
        wait = 0.0
        paused = 0.0
        next_check = start
        while True:
            now = time.perf_counter()
            if now >= next_check:
                self._heartbeat(now - start, wait)
                if self.ch.stop.is_set():
                    break
                if parent_pid is not None and os.getppid() != parent_pid:
                    return  # orphaned: the learner died, nobody will read our data
                next_check = now + CHECK_INTERVAL
            if self.ch.pause is not None and self.ch.pause.is_set():
                # the learner is behind: leave it the core until it is back in the band
                self.clock.stop()
                self._publish_clock()
                self.ch.pause.wait_cleared(PAUSE_POLL)
                paused += time.perf_counter() - now
                self.stats[STAT_PAUSED] = paused
                continue
            if self.ch.permits is not None:
                self.clock.stop()  # the wait for a permit is not stepping
                self._publish_clock()
                got = self.ch.permits.acquire(timeout=0.05)
                wait += time.perf_counter() - now
                self.stats[STAT_WAIT] = wait  # published at once: the learner's busy share relies on it
                if not got:
                    next_check = 0.0  # waited long: look at the stop flag now
                    continue
            # One permit buys one transition: after a fault the env is rebuilt and the
            # step retried, so the lock-step scheduler always receives what it released.
            waited = self.step()
            while waited is None and not self.ch.stop.is_set():
                waited = self.step()
            if waited:
                wait += waited
                self.stats[STAT_WAIT] = wait
        self._heartbeat(time.perf_counter() - start, wait)
        self.stats[STAT_PAUSED] = paused
        self.clock.close()
        self._publish_clock()
        self.env.close()

    def _heartbeat(self, active: float, wait: float) -> None:
        self.stats[STAT_ACTIVE] = active
        self.stats[STAT_WAIT] = wait
        self.stats[STAT_HEARTBEAT] = time.time()


def solver_cpu(info: dict[str, Any]) -> float:
    """CPU seconds another process spent on this step, as the env reports them in
    ``info[SOLVER_CPU_KEY]``; 0 when it reports none or a value that is not a finite number >= 0."""
    value = info.get(SOLVER_CPU_KEY)
    try:
        seconds = float(value) if value is not None else 0.0
    except (TypeError, ValueError):
        return 0.0
    return seconds if math.isfinite(seconds) and seconds >= 0 else 0.0


def worker_main(setup: WorkerSetup, channels: WorkerChannels) -> None:
    """Process entry point of a worker."""
    # Ctrl-C reaches the whole process group; only the learner handles it, then stops us
    # through the stop event, so no worker dies halfway through writing a record.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # started by aptrl.processes.child_main: it dies with the learner, however the learner dies
    import torch

    from aptrl.replay.transport import read_test_pause

    read_test_pause()  # this process's environment, not the fork server's
    torch.set_num_threads(1)
    try:
        # the process that forked us: the learner's, or the fork server that dies with it
        EnvWorker(setup, channels).run(os.getppid())
    except Exception:  # a crash outside env.step (e.g. env construction): report, then die
        try:
            tb = traceback.format_exc(limit=8)
            channels.faults.put_nowait((setup.worker_id, f"worker {setup.worker_id} crashed: {tb.strip()}"))
        finally:
            raise
