"""Environment workers as Ray actors: the same backend interface, placed by a Ray cluster.

When one machine's cores are not enough for the simulations, ``--backend ray`` runs each
environment worker as a Ray actor wherever the cluster has room, while
the learner, the replay buffer and the evaluator stay in the driver process; an actor reserves
``cpus_per_worker`` CPUs (1 unless stated), so that an MPI case gets its cores. The
strategies (:mod:`aptrl.training.trainer`) do not change: this class has the methods of
:class:`aptrl.training.backends.LocalBackend`.

Inside an actor the worker loop is the local one (:class:`aptrl.training.worker.EnvWorker`)
running in a thread, with in-process stand-ins for the shared-memory channels: a bounded
row buffer instead of the ring, a weight slot instead of the board, a thread event for
stop, a semaphore for the lock-step permits. Other actor threads (a threaded actor,
``max_concurrency``) serve the learner's calls:

* transitions: the learner keeps one ``take`` call outstanding per worker and collects
  the ones that have finished (``ray.wait(timeout=0)``), so it never waits for a worker.
  A ``take`` returns once rows are buffered or after ``take_wait`` seconds, with the
  worker's telemetry and fault messages; a full buffer makes the worker wait (counted
  as wait time), as a full ring does;
* weights: published once per version into the object store (``ray.put``) and handed to
  every actor that is not paused, which swaps them in between two steps; a paused actor gets
  the newest with the call that lets it go on;
* lock-step permits (ST/SPT): ``release`` calls add permits to the actor's semaphore;
* the rate limiter's pause (APT): ``set_paused`` calls, numbered so that a late call never
  undoes a newer one; only actors on the learner's node are ever paused (pausing one
  elsewhere frees none of the learner's cores). Each actor reports its node id and host
  name, compared with the driver's (:meth:`RayBackend.colocated`).

Faults: env faults are handled in the worker as locally. An actor whose worker loop ends
(its process killed, its node lost, a crash outside ``env.step``) is seen by the finished
``run`` call and replaced by a new actor that starts with the current weights and keeps
the random-action phase and the lock-step permits the old one had left. Transitions it
had buffered but not yet handed over are lost (at most two buffers: the one in the actor
and a finished ``take`` not yet collected); in ST/SPT their permits are re-issued, so the
budget is still collected in full.

Where Ray runs: ``address=""`` starts a private local Ray instance for the run (shut
down at the end; token authentication, no dashboard, nothing of it outlives the run); ``"auto"`` or
``"ray://host:10001"`` joins a running cluster (a warning when its authentication is off), whose
nodes must have aptrl installed (the same version); start its nodes with
``RAY_worker_niceness=0`` where the simulations share cores with other work (Ray's default
niceness 15 starves them). Workers use one thread each (the thread variables are set
through the actors' runtime environment).
"""

from __future__ import annotations

import logging
import math
import os
import queue
import re
import signal
import socket
import subprocess
import threading
import time
import warnings
from collections.abc import Callable, Collection
from typing import Any

import numpy as np

from aptrl.processes import SINGLE_THREAD_ENV
from aptrl.replay.transport import RowLayout
from aptrl.training.backends import WorkerBackend
from aptrl.training.worker import N_STATS, STAT_EPISODES, STAT_FAULTS, STAT_STEP_START, WorkerChannels, WorkerSetup

try:  # optional dependency: pip install 'aptrl[ray]'
    import ray
except ImportError:  # pragma: no cover - exercised only without ray
    ray = None  # type: ignore[assignment]


_CUMULATIVE = [STAT_EPISODES, STAT_FAULTS]  # worker counters that survive a replacement


def ray_available() -> bool:
    return ray is not None


def token_auth_enabled() -> bool:
    """Whether this Ray client uses token authentication (Ray < 2.52 has none)."""
    try:
        from ray._private.authentication.authentication_utils import is_token_auth_enabled
    except ImportError:
        return False
    return bool(is_token_auth_enabled())


def _reason(exc: BaseException) -> str:
    """A dead actor's cause in one line: the task error's last line (Ray's header first lines
    name the call and the pid, not the cause), without terminal colour codes."""
    cause = getattr(exc, "cause", None)
    text = repr(cause) if cause is not None else str(exc)
    lines = [line for line in re.sub(r"\x1b\[[0-9;]*m", "", text).strip().splitlines() if line.strip()]
    return f"{type(exc).__name__}: {lines[-1].strip() if lines else ''}"


# -- in-actor channels ---------------------------------------------------------------------------
class RowBuffer:
    """Bounded FIFO of transition rows between the worker thread and ``take`` calls.

    ``clock``: seconds, monotonic, that :meth:`push_row`'s wait is measured on (a test
    passes its own)."""

    def __init__(self, layout: RowLayout, capacity: int, clock: Callable[[], float] = time.perf_counter) -> None:
        self.layout = layout
        self.capacity = int(capacity)
        self.clock = clock
        self._rows = np.empty((self.capacity, layout.width))
        self._n = 0
        self._ready = threading.Condition()

    def try_push_row(self, row: np.ndarray) -> bool:
        """Append one row if there is room (no wait); False when the buffer is full."""
        with self._ready:
            if self._n >= self.capacity:
                return False
            self._rows[self._n] = row
            self._n += 1
            self._ready.notify_all()
        return True

    def push_row(self, row: np.ndarray, should_stop: Any = None) -> float:
        """Append one row, waiting while the buffer is full; returns the seconds waited."""
        waited = 0.0
        with self._ready:
            while self._n >= self.capacity:
                if should_stop is not None and should_stop():
                    return waited
                t0 = self.clock()
                self._ready.wait(0.001)
                waited += self.clock() - t0
            self._rows[self._n] = row
            self._n += 1
            self._ready.notify_all()
        return waited

    def take(self, timeout: float) -> np.ndarray:
        """All buffered rows (possibly none after ``timeout`` seconds)."""
        with self._ready:
            if self._n == 0:
                self._ready.wait(timeout)
            out = self._rows[: self._n].copy()
            self._n = 0
            self._ready.notify_all()
        return out


class WeightSlot:
    """The latest published actor weights and their version (the board's interface)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._flat: np.ndarray | None = None
        self._version = -1

    def publish(self, flat: np.ndarray, version: int) -> None:
        """Keep ``flat`` if it is newer than what the slot holds (calls may arrive out of order)."""
        with self._lock:
            if int(version) > self._version:
                self._flat, self._version = flat, int(version)

    def version(self) -> int:
        return self._version

    def read(self) -> tuple[np.ndarray, int]:
        with self._lock:
            assert self._flat is not None, "read before the first publish"
            return self._flat, self._version


class FaultBox:
    """Fault messages of the worker thread until the next ``take`` (the queue's interface)."""

    def __init__(self, maxsize: int = 1000) -> None:
        self._q: queue.Queue = queue.Queue(maxsize=maxsize)

    def put_nowait(self, item: tuple[int, str]) -> None:
        self._q.put_nowait(item)

    def drain(self) -> list[tuple[int, str]]:
        out = []
        while True:
            try:
                out.append(self._q.get_nowait())
            except queue.Empty:
                return out


class PauseSignal:
    """The rate limiter's pause request inside an actor (the local pause flag's ``is_set``).

    Set by ``set_paused`` calls, which a threaded actor runs in no fixed order: each carries a
    sequence number, and a call older than the newest one applied changes nothing.
    """

    WAIT = 0.1
    """Longest :meth:`wait_cleared` wait: the worker looks at its stop flag and writes its
    heartbeat at least this often while paused."""

    def __init__(self, paused: bool = False) -> None:
        self._cleared = threading.Condition(threading.Lock())
        self._paused = bool(paused)
        self._seq = -1

    def apply(self, paused: bool, seq: int) -> None:
        with self._cleared:
            if int(seq) > self._seq:
                self._seq, self._paused = int(seq), bool(paused)
                if not self._paused:
                    self._cleared.notify_all()

    def is_set(self) -> bool:
        return self._paused

    def wait_cleared(self, poll: float) -> None:
        """Return when the pause is lifted, or after :attr:`WAIT` seconds. A paused actor's
        worker thread sleeps here instead of waking every ``poll`` seconds (a shared-memory
        flag's only way): on a 2-core machine those wake-ups took 7 % of a core per paused
        actor, from the learner beside it."""
        with self._cleared:
            if self._paused:
                self._cleared.wait(self.WAIT)


class RayEnvWorker:
    """Body of the worker actor (wrapped by ``ray.remote`` in :class:`RayBackend`)."""

    def __init__(self, setup: WorkerSetup, dtype: np.dtype, capacity: int, permits: int | None,
                 flat: np.ndarray | None = None, version: int = -1, paused: bool = False) -> None:
        self.setup = setup
        self.k = setup.worker_id
        self.buffer = RowBuffer(RowLayout(dtype), capacity)
        self.weights = WeightSlot()
        self.stop_event = threading.Event()
        self.pause = PauseSignal(paused)
        self.stats_raw = bytearray((self.k + 1) * N_STATS * 8)  # the worker writes row k
        self.faults = FaultBox()
        self.permits = None if permits is None else threading.Semaphore(permits)
        if flat is not None:  # the weights in force when the actor was made, before any step
            self.set_weights(flat, version)

    def run(self) -> None:
        """The worker loop; returns when stopped, raises when the worker crashed."""
        import torch

        from aptrl.training.worker import EnvWorker

        torch.set_num_threads(1)
        channels = WorkerChannels(self.buffer, self.weights, self.stop_event, self.stats_raw, self.faults,
                                  self.permits, None if self.permits is not None else self.pause)
        try:
            EnvWorker(self.setup, channels).run(parent_pid=None)
        except Exception as exc:
            self.faults.put_nowait((self.k, f"worker {self.k} crashed: {exc!r}"))
            raise

    def take(self, timeout: float) -> tuple[np.ndarray, np.ndarray, list[tuple[int, str]]]:
        rows = self.buffer.take(timeout)
        stats = np.frombuffer(self.stats_raw, dtype=np.float64).reshape(-1, N_STATS)[self.k].copy()
        return rows, stats, self.faults.drain()

    def set_weights(self, flat: np.ndarray, version: int) -> None:
        if int(version) > self.weights.version():  # an older version arriving late is not copied
            self.weights.publish(np.array(flat, dtype=np.float32), version)  # the store's copy is read-only

    def release(self, steps: int, flat: np.ndarray | None = None, version: int = -1) -> None:
        """Lock-step permits, after the weights they must act with (one call: the calls of a
        threaded actor run in no fixed order)."""
        assert self.permits is not None, "release on a worker that is not in lock-step mode"
        if flat is not None:
            self.set_weights(flat, version)
        for _ in range(int(steps)):
            self.permits.release()

    def set_paused(self, paused: bool, seq: int, flat: np.ndarray | None = None, version: int = -1) -> None:
        """The rate limiter's request to pause between steps (or to go on); ``seq`` orders the
        calls. A request to go on brings the weights published while the actor was paused."""
        if flat is not None:
            self.set_weights(flat, version)
        self.pause.apply(paused, seq)

    def stop(self) -> None:
        self.stop_event.set()

    def where(self) -> tuple[str, int, str, float]:
        """Host name, process id, Ray node id and the CPUs Ray reserved for this actor."""
        cpus = ray.get_runtime_context().get_assigned_resources().get("CPU", 0)
        return socket.gethostname(), os.getpid(), ray.get_runtime_context().get_node_id(), float(cpus)


# -- the backend -----------------------------------------------------------------------------------
class RayBackend(WorkerBackend):
    """Workers as Ray actors; the interface of :class:`~aptrl.training.backends.LocalBackend`.

    Args (beyond :class:`~aptrl.training.backends.WorkerBackend`'s):
        address: the cluster to join; empty starts a private local instance.
        take_wait: seconds a ``take`` call waits in the actor for a first row.
        start_timeout: seconds to wait for Ray to place the actors before giving up.
        cpus_per_worker: CPUs Ray reserves for each actor (an MPI case's ranks); a private
            instance is sized for the workers' total.
    """

    def __init__(self, *args: Any, address: str = "", take_wait: float = 0.25, start_timeout: float = 300.0,
                 cpus_per_worker: float = 1.0, **kwargs: Any) -> None:
        if ray is None:
            raise RuntimeError("the ray backend needs Ray: pip install 'aptrl[ray]'")
        super().__init__(*args, **kwargs)
        self.address = address
        self.take_wait = float(take_wait)
        self.start_timeout = float(start_timeout)
        if not cpus_per_worker > 0:
            raise ValueError(f"cpus_per_worker must be > 0, got {cpus_per_worker}")
        self.cpus_per_worker = float(cpus_per_worker)
        self.layout = RowLayout(self.dtype)
        self.actors: list[Any] = [None] * self.n_workers
        self.runs: list[Any] = [None] * self.n_workers
        self.takes: list[Any] = [None] * self.n_workers
        self.locations: list[tuple[str, int, str, float]] = [("", 0, "", 0.0)] * self.n_workers
        self._where: list[Any] = [None] * self.n_workers  # a replacement's where() call, until it returns
        self._here: tuple[str, str] = ("", "")  # the learner's host name and Ray node id
        self._paused: frozenset[int] = frozenset()  # the workers the rate limiter asks to pause
        self._pause_sent = [False] * self.n_workers  # what each actor was last told
        self._pause_seq = 0
        self.stats = np.zeros((self.n_workers, N_STATS))
        self._carry = np.zeros((self.n_workers, N_STATS))  # counters of replaced actors
        self._faults: list[tuple[int, str]] = []
        self._weights: tuple[Any, int] | None = None  # (object ref, version) last put in the store
        self._latest: tuple[np.ndarray, int] | None = None  # the weights last published, and their version
        self._sent_version = [-1] * self.n_workers  # the weights' version each actor was sent last
        self._owns_ray = False
        self._reaper: Any = None
        self._actor_class: Any = None

    # ------------------------------------------------------------------ life cycle
    def _connect(self) -> None:
        if ray.is_initialized():
            return
        # ray.init gives the driver a SIGTERM handler that calls sys.exit: a run stopped by
        # SIGTERM (Slurm's preemption or requeue) would then fail without its final checkpoint,
        # so the run's own handler is put back once Ray is up
        on_term = signal.getsignal(signal.SIGTERM)
        try:
            self._init_ray()
        finally:
            if threading.current_thread() is threading.main_thread() and on_term is not None:
                signal.signal(signal.SIGTERM, on_term)

    def _init_ray(self) -> None:
        if self.address:
            ray.init(address=self.address, log_to_driver=True)
            if not token_auth_enabled():
                message = (
                    f"joined the Ray cluster at {self.address!r} with authentication off: anyone who can reach "
                    f"its ports can run code on every node. Start every node (and this run) with "
                    f"RAY_AUTH_MODE=token"
                )
                logging.getLogger(__name__).warning(message)
                warnings.warn(message, RuntimeWarning, stacklevel=2)
        else:  # a private instance for this run, sized for its workers
            # Ray runs workers at niceness 15 by default: on a machine whose cores are also
            # busy (the learner, other jobs) they starve - measured: importing torch took
            # 52 s instead of 2.7 s next to two busy processes on 2 cores.
            os.environ.setdefault("RAY_worker_niceness", "0")
            # Security: a Ray port accepts code to run. The private instance asks for a token
            # (Ray >= 2.52; the default from 2.59 on for local instances) and has no dashboard.
            # It is given 127.0.0.1 as its node address, but Ray 2.61 still listens on every
            # interface (GCS, raylet, workers) or the machine's address (agents): measured
            # with ss -ltnp; the token is what guards those ports.
            os.environ.setdefault("RAY_AUTH_MODE", "token")
            # Ray's agents outlive a SIGKILLed driver (re-parented to init): a small watcher
            # process kills whatever of the instance is left when this process dies
            from aptrl.processes import start_reaper

            self._reaper = start_reaper()
            ray.init(address="local", num_cpus=math.ceil(self.n_workers * self.cpus_per_worker),
                     include_dashboard=False, log_to_driver=True, _node_ip_address="127.0.0.1")
            self._owns_ray = True

    def _spawn(self, k: int, permits: int | None) -> None:
        """Actor ``k`` with the current weights and ``permits`` lock-step permits (None: APT)."""
        weights = self._stored() or (None, -1)
        actor = self._actor_class.options(max_concurrency=4, num_cpus=self.cpus_per_worker, max_restarts=0,
                                          runtime_env={"env_vars": dict(SINGLE_THREAD_ENV)}
                                          ).remote(self._setup(k), self.dtype, self.ring_capacity, permits, *weights,
                                                   paused=k in self._paused)
        self._sent_version[k] = weights[1]
        self._pause_sent[k] = k in self._paused
        self.actors[k] = actor
        self.runs[k] = actor.run.remote()
        self.takes[k] = actor.take.remote(self.take_wait)

    def start(self) -> None:
        self._connect()
        self._actor_class = ray.remote(RayEnvWorker)
        for k in range(self.n_workers):
            self._spawn(k, 0 if self.lockstep else None)
        try:
            node = ray.get_runtime_context().get_node_id()
        except Exception:  # a Ray client's driver is no node: host names are compared
            node = ""
        self._here = (socket.gethostname(), node or "")
        try:
            self.locations = [tuple(w) for w in ray.get([a.where.remote() for a in self.actors],
                                                        timeout=self.start_timeout)]
        except ray.exceptions.GetTimeoutError:
            raise RuntimeError(
                f"Ray did not place {self.n_workers} worker actors ({self.cpus_per_worker:g} CPU each) within "
                f"{self.start_timeout:g} s; "
                f"available: {ray.available_resources()}") from None

    def colocated(self) -> list[bool]:
        """Per actor: whether it runs on the learner's node. Through a Ray client
        (``ray://``) the driver is no node of the cluster, so host names are compared; else
        node ids. A replacement counts as where its predecessor was until it says where it is."""
        self._locate()
        host, node = self._here
        client = self.address.startswith("ray://")
        return [(h == host) if client or not node else (n == node) for h, _, n, _ in self.locations]

    def _locate(self) -> None:
        """Take in the answers of replacements' ``where`` calls that have come back (no wait)."""
        pending = [r for r in self._where if r is not None]
        if not pending:
            return
        done, _ = ray.wait(pending, num_returns=len(pending), timeout=0)
        done_ids = {ref.hex() for ref in done}
        for k, ref in enumerate(self._where):
            if ref is not None and ref.hex() in done_ids:
                self._where[k] = None
                try:
                    self.locations[k] = tuple(ray.get(ref))
                except Exception:  # it died already: check_health replaces it again
                    pass

    supports_pause = True

    def pause_workers(self, workers: Collection[int]) -> None:
        """Ask the actors ``workers`` to pause between steps and the others to go on: a
        ``set_paused`` call to each actor whose request changes (numbered; no wait)."""
        self._paused = frozenset(workers)
        for k, actor in enumerate(self.actors):
            want = k in self._paused
            if actor is not None and want != self._pause_sent[k]:
                self._pause_seq += 1
                weights = None if want else self._stored()
                if weights is not None and self._sent_version[k] != weights[1]:
                    actor.set_paused.remote(False, self._pause_seq, *weights)  # what it missed
                    self._sent_version[k] = weights[1]
                else:
                    actor.set_paused.remote(want, self._pause_seq)
                self._pause_sent[k] = want

    def check_health(self) -> list[int]:
        """Replace actors whose worker loop ended (crash, killed process, lost node)."""
        replaced: list[int] = []
        if self._closed:
            return replaced
        if self.step_timeout > 0:  # the actor's stats come with each take (another actor thread)
            wall = time.time()  # node clocks are assumed to agree to well under step_timeout
            for k, started in enumerate(self.stats[:, STAT_STEP_START]):
                if started > 0 and wall - started > self.step_timeout and self.actors[k] is not None:
                    self.timeouts[k] += 1
                    self._faults.append((k, f"worker {k}: env step running for {wall - started:.1f} s, past "
                                            f"step_timeout {self.step_timeout:g} s; killed"))
                    self.stats[k, STAT_STEP_START] = 0.0
                    ray.kill(self.actors[k])
        ended, _ = ray.wait([r for r in self.runs if r is not None], num_returns=len(self.runs), timeout=0)
        ended_ids = {ref.hex() for ref in ended}
        for k, run in enumerate(self.runs):
            if run is None or run.hex() not in ended_ids:
                if self.takes[k] is None and self.actors[k] is not None:  # a take failed, the loop runs
                    self.takes[k] = self.actors[k].take.remote(self.take_wait)
                continue
            try:
                ray.get(run)
                message = "worker loop returned"
            except Exception as exc:  # RayActorError, RayTaskError: the reason for the log
                message = _reason(exc)
            self._faults.append((k, f"worker {k} ended ({message})"))
            self.supervisor.died(k, message)  # WorkerFailure past the restart cap
            try:
                ray.kill(self.actors[k])
            except Exception:  # already gone
                pass
            # cumulative counters go on across the replacement, as in the local shared row
            self._carry[k, _CUMULATIVE] = self.stats[k, _CUMULATIVE]
            self.restarts[k] += 1
            replaced.append(k)
            # every permit released and not received is still owed (buffered rows died with it)
            self._spawn(k, max(0, int(self.released[k] - self.received[k])) if self.lockstep else None)
            self._where[k] = self.actors[k].where.remote()
        self._locate()
        return replaced

    def close(self, timeout: float = 10.0) -> None:
        """Stop the actors (ask, wait, kill), then a private Ray instance. Idempotent."""
        if self._closed:
            return
        self._closed = True
        live = [a for a in self.actors if a is not None]
        for actor in live:
            try:
                actor.stop.remote()
            except Exception:
                pass
        try:
            runs = [r for r in self.runs if r is not None]
            if runs:
                ray.wait(runs, num_returns=len(runs), timeout=timeout)
        except Exception:  # the cluster is gone or failing: kill what can be killed
            pass
        finally:
            for actor in live:
                try:
                    ray.kill(actor)
                except Exception:
                    pass
            self.actors = [None] * self.n_workers
            if self._owns_ray:
                ray.shutdown()
            if self._reaper is not None:  # an orderly shutdown: the watcher ends without killing
                try:
                    self._reaper.stdin.write(b"q")
                    self._reaper.stdin.close()
                    self._reaper.wait(30)
                except (OSError, ValueError, subprocess.TimeoutExpired):
                    self._reaper.kill()

    # ------------------------------------------------------------------ data path
    def drain(self) -> np.ndarray:
        """Transitions of every finished ``take``; re-issues it. Never waits."""
        pending = [t for t in self.takes if t is not None]
        if not pending:
            return np.empty(0, dtype=self.dtype)
        done, _ = ray.wait(pending, num_returns=len(pending), timeout=0)
        done_ids = {ref.hex() for ref in done}
        parts = []
        for k, ref in enumerate(self.takes):
            if ref is None or ref.hex() not in done_ids:
                continue
            try:
                rows, stats, faults = ray.get(ref)
            except Exception:  # the actor died: check_health replaces it and re-issues
                self.takes[k] = None
                continue
            self.stats[k] = stats
            self.stats[k, _CUMULATIVE] += self._carry[k, _CUMULATIVE]
            self._faults.extend(faults)
            if len(rows):
                self.received[k] += len(rows)
                parts.append(self.layout.to_records(rows))
            self.takes[k] = self.actors[k].take.remote(self.take_wait)
        return np.concatenate(parts) if parts else np.empty(0, dtype=self.dtype)

    def publish(self, flat: np.ndarray, version: int) -> None:
        """APT: to every actor at once. Lock-step: with the next permits (:meth:`release_steps`)."""
        self._connect()  # the trainer publishes version 0 before it starts the workers
        self._latest = (np.array(flat, dtype=np.float32), int(version))  # a copy: the caller may reuse its array
        if self.lockstep:
            return
        for k, actor in enumerate(self.actors):
            # a paused actor acts on nothing: it gets the newest weights when it goes on
            # (pause_workers), and while every actor is paused nothing goes into the store
            if actor is not None and not self._pause_sent[k]:
                weights = self._stored()
                assert weights is not None
                actor.set_weights.remote(*weights)
                self._sent_version[k] = weights[1]

    def _stored(self) -> tuple[Any, int] | None:
        """The latest published weights as an object in Ray's store (put there once per
        version, when an actor first needs them); None before the first publish."""
        if self._latest is not None and (self._weights is None or self._weights[1] != self._latest[1]):
            self._weights = (ray.put(self._latest[0]), self._latest[1])
        return self._weights

    def release_steps(self, steps: int) -> None:
        """Lock-step mode: allow every worker ``steps`` more transitions, acted with the
        weights published last (sent along when that actor does not have them yet)."""
        for k, actor in enumerate(self.actors):
            weights = self._stored()
            if weights is not None and self._sent_version[k] != weights[1]:
                actor.release.remote(steps, *weights)
                self._sent_version[k] = weights[1]
            else:
                actor.release.remote(steps)
            self.released[k] += steps

    def faults(self) -> list[tuple[int, str]]:
        out, self._faults = self._faults, []
        return out

    def worker_stats(self) -> np.ndarray:
        return self.stats.copy()

    def pids(self) -> list[int]:
        self._locate()
        return [pid for _, pid, _, _ in self.locations]
