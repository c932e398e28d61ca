"""Where environment workers run: the seam between the training schedule and placement.

A backend starts N workers, moves their transitions to the learner, publishes weights
to them, hands out lock-step permits (SPT), reports per-worker telemetry and faults, and
replaces a worker that died. :class:`LocalBackend` runs workers as processes on this
machine with shared-memory transport (the default);
:class:`aptrl.training.ray_backend.RayBackend` runs them as Ray actors on a cluster with
the same methods and its own transport. The strategies in :mod:`aptrl.training.trainer`
do not change.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue
import time
from typing import Any

import numpy as np

from aptrl.processes import single_threaded_children
from aptrl.replay.buffer import transition_dtype
from aptrl.replay.transport import TransitionRing, WeightBoard
from aptrl.training.worker import N_STATS, EnvInfo, EnvSpec, WorkerChannels, WorkerSetup, worker_main


def worker_seed(seed: int, worker_id: int, restart: int = 0) -> int:
    """Distinct, reproducible seeds per worker and per restart of a worker."""
    return int(seed) + 1000 * (worker_id + 1) + 100_003 * restart


class WorkerBackend:
    """What every backend shares: who its workers are, and the lock-step counters.

    Subclasses place and feed the workers (:class:`LocalBackend`,
    :class:`aptrl.training.ray_backend.RayBackend`).
    """

    def __init__(
        self,
        env_spec: EnvSpec,
        env_info: EnvInfo,
        actor_spec: Any,
        n_workers: int,
        seed: int,
        random_steps: int,
        n_params: int,
        ring_capacity: int = 4096,
        lockstep: bool = False,
    ) -> None:
        self.env_spec = env_spec
        self.env_info = env_info
        self.actor_spec = actor_spec
        self.n_workers = int(n_workers)
        self.seed = int(seed)
        self.random_steps_per_worker = -(-int(random_steps) // self.n_workers)
        self.n_params = int(n_params)
        self.ring_capacity = int(ring_capacity)
        self.lockstep = lockstep
        self.dtype = transition_dtype(env_info.obs_dim, env_info.act_dim, len(env_info.physics_keys))
        self.restarts = [0] * self.n_workers
        self.released = np.zeros(self.n_workers, dtype=np.int64)  # lock-step permits handed out
        self.received = np.zeros(self.n_workers, dtype=np.int64)  # transitions drained per worker
        self._closed = False

    def _setup(self, k: int) -> WorkerSetup:
        """Worker ``k``'s identity; a replacement keeps the random-action phase it had left."""
        return WorkerSetup(
            k,
            self.env_spec,
            self.env_info,
            self.actor_spec,
            worker_seed(self.seed, k, self.restarts[k]),
            max(0, self.random_steps_per_worker - int(self.received[k])),
        )

    def pending(self) -> int:
        """Lock-step mode: transitions released but not yet drained."""
        return int(self.released.sum() - self.received.sum())


class LocalBackend(WorkerBackend):
    """Worker processes on this machine (``spawn``), shared-memory rings and weight board."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.ctx = mp.get_context("spawn")
        self.rings = [TransitionRing(self.ctx, self.dtype, self.ring_capacity) for _ in range(self.n_workers)]
        self.weights = WeightBoard(self.ctx, self.n_params)
        self.stop_event = self.ctx.Event()
        self.stats_raw = self.ctx.RawArray("d", self.n_workers * N_STATS)
        self.stats = np.frombuffer(self.stats_raw, dtype=np.float64).reshape(self.n_workers, N_STATS)
        self.fault_queue = self.ctx.Queue(maxsize=10_000)
        self.permits: list[Any] = [None] * self.n_workers
        self.procs: list[Any] = [None] * self.n_workers

    # ------------------------------------------------------------------ life cycle
    def _spawn(self, k: int, outstanding: int = 0) -> None:
        if self.lockstep:
            self.permits[k] = self.ctx.Semaphore(outstanding)
        channels = WorkerChannels(
            ring=self.rings[k],
            weights=self.weights,
            stop=self.stop_event,
            stats=self.stats_raw,
            faults=self.fault_queue,
            permits=self.permits[k],
        )
        args = (self._setup(k), channels, os.getpid())
        proc = self.ctx.Process(target=worker_main, args=args, name=f"aptrl-worker-{k}", daemon=True)
        with single_threaded_children():
            proc.start()
        self.procs[k] = proc

    def start(self) -> None:
        for k in range(self.n_workers):
            self._spawn(k)

    def check_health(self) -> list[int]:
        """Replace workers that died; returns their ids. Training never hangs on a dead worker."""
        replaced: list[int] = []
        if self.stop_event.is_set():
            return replaced
        for k, proc in enumerate(self.procs):
            if proc is not None and proc.exitcode is not None:
                self.restarts[k] += 1
                replaced.append(k)
                outstanding = int(self.released[k] - self.received[k] - self.rings[k].head() + self.rings[k].tail())
                self._spawn(k, outstanding=max(0, outstanding))
        return replaced

    def close(self, timeout: float = 10.0) -> None:
        """Stop all workers: ask, wait, then terminate what is left; no orphans. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self.stop_event.set()
        deadline = time.monotonic() + timeout
        for proc in self.procs:
            if proc is not None:
                proc.join(max(0.0, deadline - time.monotonic()))
        for proc in self.procs:
            if proc is not None and proc.is_alive():
                proc.terminate()
                proc.join(2.0)
            if proc is not None and proc.is_alive():
                proc.kill()
                proc.join(2.0)
        # drain the fault queue so its feeder thread can exit
        self.faults()
        self.fault_queue.close()
        self.fault_queue.join_thread()

    # ------------------------------------------------------------------ data path
    def drain(self) -> np.ndarray:
        """All transitions written since the last drain, from every worker."""
        parts = [ring.drain() for ring in self.rings]
        for k, part in enumerate(parts):
            self.received[k] += len(part)
        return np.concatenate(parts) if parts else np.empty(0)

    def publish(self, flat: np.ndarray, version: int) -> None:
        self.weights.publish(flat, version)

    def release_steps(self, steps: int) -> None:
        """Lock-step mode: allow every worker ``steps`` more transitions."""
        for k in range(self.n_workers):
            for _ in range(steps):
                self.permits[k].release()
            self.released[k] += steps

    def faults(self) -> list[tuple[int, str]]:
        out = []
        while True:
            try:
                out.append(self.fault_queue.get_nowait())
            except (queue.Empty, OSError, ValueError):
                return out

    def worker_stats(self) -> np.ndarray:
        return self.stats.copy()

    def pids(self) -> list[int]:
        return [p.pid for p in self.procs if p is not None]
