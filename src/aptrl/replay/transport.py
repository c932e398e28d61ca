"""Shared-memory transport between environment workers and the learner (one machine).

Nothing here takes a lock, so nothing can be left locked: a worker SIGKILLed at any
instruction leaves every object usable by the learner and by its replacement.

- :class:`TransitionRing`: a single-producer / single-consumer ring of fixed-size
  transition rows in shared memory. The worker writes a row into its slot and then
  advances ``head`` (one aligned 8-byte store); the learner copies ``[tail, head)`` out
  in one slice and advances ``tail``. A producer killed between the two leaves a row that
  was never published: the replacement overwrites it, nothing is duplicated. No
  per-transition pickling.
- :class:`WeightBoard`: the latest actor weights as one float32 vector plus a version
  counter (the learner's update count when they were published), guarded by a sequence
  counter (a seqlock): the learner makes it odd, copies, makes it even; a reader copies
  and retries if the counter was odd or changed meanwhile. Readers write nothing shared,
  so a reader killed halfway through a copy affects no one.
- :class:`StopFlag`, :class:`PauseFlag` and :class:`MessageRing`: the stop request, the
  rate limiter's pause request and the workers' fault messages, in the same lock-free
  style (a ``multiprocessing`` Event or Queue holds a lock while it is used).

Ordering: each side's stores become visible in program order on x86-64 (TSO), and the
interpreter's own atomic operations between two Python statements act as barriers on
other CPUs; the counter is always written after (producer) and read before (consumer)
the data it guards.

All are built from ``multiprocessing`` raw shared ctypes, handed to worker processes when
they start (a replaced worker gets the same objects, so nothing buffered is lost).
"""

from __future__ import annotations

import os
import signal
import time
from typing import Any

import numpy as np

from aptrl.processes import fault_point

# ``APTRL_TEST_PAUSE=point:N:marker`` stops this process (SIGSTOP) the N-th time it passes
# ``point`` (``push``: a row written, its head not yet published; ``weights``: a weight copy
# taken, not yet validated), so that a test can SIGKILL a worker from outside at exactly that
# point (aptrl.processes.fault_point). Read once per process, at import and again by
# read_test_pause() at a worker's start (a fork server imported this module with its own
# environment): the hot paths test a constant.
_PAUSE = os.environ.get("APTRL_TEST_PAUSE") or None


def read_test_pause() -> None:
    """Read ``APTRL_TEST_PAUSE`` from this process's environment again."""
    global _PAUSE
    _PAUSE = os.environ.get("APTRL_TEST_PAUSE") or None


class RowLayout:
    """Where each field of a transition record lies in a flat float64 row.

    Workers fill one preallocated row through per-field views (slice assignments are
    the cheapest writes numpy offers) and push it with a single copy; the learner turns
    the drained rows back into records of the structured dtype, vectorised per field.
    Integers up to 2**53 and wall-clock times survive the float64 round trip exactly.
    """

    def __init__(self, dtype: np.dtype) -> None:
        self.dtype = np.dtype(dtype)
        self.slices: dict[str, slice] = {}
        self.shapes: dict[str, tuple[int, ...]] = {}
        col = 0
        for name in self.dtype.names or ():
            shape = self.dtype.fields[name][0].shape  # type: ignore[index]
            n = int(np.prod(shape)) if shape else 1
            self.slices[name] = slice(col, col + n)
            self.shapes[name] = shape
            col += n
        self.width = col

    def views(self, row: np.ndarray) -> dict[str, np.ndarray]:
        """Writable views of ``row`` per field (length-1 views for scalars)."""
        return {name: row[sl] for name, sl in self.slices.items()}

    def to_row(self, record: np.ndarray | np.void) -> np.ndarray:
        row = np.empty(self.width)
        for name, sl in self.slices.items():
            row[sl] = np.asarray(record[name], dtype=np.float64).ravel()
        return row

    def to_records(self, rows: np.ndarray) -> np.ndarray:
        out = np.empty(len(rows), dtype=self.dtype)
        for name, sl in self.slices.items():
            out[name] = rows[:, sl].reshape((len(rows), *self.shapes[name]))
        return out


class TransitionRing:
    """SPSC ring of transition records (stored as flat float64 rows) in shared memory.

    Only the producer writes ``head`` and only the consumer writes ``tail``, each one
    aligned 8-byte store after (producer) the row it publishes; each side keeps its own
    counter locally, so a push costs one copy and one store.
    """

    def __init__(self, ctx: Any, dtype: np.dtype, capacity: int) -> None:
        if capacity < 2:
            raise ValueError(f"ring capacity must be at least 2, got {capacity}")
        self.layout = RowLayout(dtype)
        self.dtype = self.layout.dtype
        self.capacity = int(capacity)
        self._raw = ctx.RawArray("d", self.capacity * self.layout.width)
        self._head = ctx.RawValue("q", 0)  # rows written (monotonic), one aligned 8-byte store
        self._tail = ctx.RawValue("q", 0)  # rows consumed (monotonic), one aligned 8-byte store
        self._view: np.ndarray | None = None
        self._head_local: int | None = None

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_view"] = None
        state["_head_local"] = None  # a new producer process reads the shared counter
        return state

    @property
    def slots(self) -> np.ndarray:
        if self._view is None:
            self._view = np.frombuffer(self._raw, dtype=np.float64).reshape(self.capacity, self.layout.width)
        return self._view

    def head(self) -> int:
        return int(self._head.value)

    def tail(self) -> int:
        return int(self._tail.value)

    def free(self) -> int:
        return self.capacity - (self.head() - self.tail())

    # ------------------------------------------------------------------ producer side
    def try_push_row(self, row: np.ndarray) -> bool:
        """Write one row; ``False`` (nothing written) when the ring is full."""
        head = self._head_local
        if head is None:
            head = self._head_local = self.head()
        if head - self._tail.value >= self.capacity:  # a stale tail only errs on the safe side
            return False
        self.slots[head % self.capacity] = row
        if _PAUSE is not None:
            fault_point(_PAUSE, "push", signal.SIGSTOP)
        self._head.value = head + 1  # publishes the row
        self._head_local = head + 1
        return True

    def try_push(self, record: np.ndarray | np.void) -> bool:
        """Write one structured record (convenience; workers push rows)."""
        return self.try_push_row(self.layout.to_row(record))

    def push_row(self, row: np.ndarray, should_stop: Any = None) -> float:
        """Write one row, waiting while the ring is full; returns the seconds waited.

        A full ring means the learner has not drained for ``capacity`` steps; waiting
        here (counted in telemetry) loses nothing, dropping would lose data.
        """
        waited = 0.0
        while not self.try_push_row(row):
            if should_stop is not None and should_stop():
                return waited
            t0 = time.perf_counter()
            time.sleep(0.0005)
            waited += time.perf_counter() - t0
        return waited

    # ------------------------------------------------------------------ consumer side
    def drain(self, limit: int | None = None) -> np.ndarray:
        """Copy out all (or up to ``limit``) records written since the last drain."""
        head = self.head()
        tail = self.tail()
        n = head - tail if limit is None else min(head - tail, limit)
        if n <= 0:
            return np.empty(0, dtype=self.dtype)
        idx = (tail + np.arange(n)) % self.capacity
        out = self.layout.to_records(self.slots[idx])
        self._tail.value = tail + n
        return out


class WeightBoard:
    """Latest published actor weights (float32 vector) and their version, under a seqlock."""

    def __init__(self, ctx: Any, n_params: int) -> None:
        self.n_params = int(n_params)
        self._raw = ctx.RawArray("f", self.n_params)
        self._seq = ctx.RawValue("q", 0)  # odd while the learner writes
        self._version = ctx.RawValue("q", -1)  # -1: nothing published yet
        self._view: np.ndarray | None = None

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_view"] = None
        return state

    @property
    def _weights(self) -> np.ndarray:
        if self._view is None:
            self._view = np.frombuffer(self._raw, dtype=np.float32, count=self.n_params)
        return self._view

    def version(self) -> int:
        """The version last published (a hint: :meth:`read` returns a consistent pair)."""
        return int(self._version.value)

    def publish(self, flat: np.ndarray, version: int) -> None:
        """Learner side (the only writer): replace the weights and set the version."""
        if flat.shape != (self.n_params,):
            raise ValueError(f"weights have shape {flat.shape}, board holds ({self.n_params},)")
        seq = int(self._seq.value)
        self._seq.value = seq + 1  # odd: readers retry
        self._weights[:] = flat
        self._version.value = int(version)
        self._seq.value = seq + 2

    def read(self) -> tuple[np.ndarray, int]:
        """Worker side: a consistent copy of the weights and their version (retries while
        the learner is writing; it writes one memcpy at a time, so this ends)."""
        while True:
            before = int(self._seq.value)
            if before & 1:
                time.sleep(0)
                continue
            flat = self._weights.copy()
            version = int(self._version.value)
            if _PAUSE is not None:
                fault_point(_PAUSE, "weights", signal.SIGSTOP)
            if int(self._seq.value) == before:
                return flat, version


class StopFlag:
    """A stop request in shared memory (the ``is_set``/``set`` of an Event, without its lock)."""

    def __init__(self, ctx: Any) -> None:
        self._flag = ctx.RawValue("b", 0)

    def set(self) -> None:
        self._flag.value = 1

    def is_set(self) -> bool:
        return bool(self._flag.value)


class PauseFlag(StopFlag):
    """The learner's request that APT workers pause between steps (the two-sided rate limiter).

    One byte in shared memory: only the learner writes it, workers only read it (each
    polls it between two steps), so a worker SIGKILLed while paused holds nothing and its
    replacement simply reads the flag as it stands.
    """

    def clear(self) -> None:
        self._flag.value = 0

    def wait_cleared(self, poll: float) -> None:
        """Sleep ``poll`` seconds: a byte in shared memory cannot be waited on, so a paused
        worker looks again after each sleep."""
        time.sleep(poll)


class MessageRing:
    """SPSC ring of short text messages (a worker's faults) in shared memory.

    ``put_nowait`` drops a message when the ring is full (the fault counters in the
    workers' statistics stay exact); a message is cut to ``width`` bytes.
    """

    def __init__(self, ctx: Any, capacity: int = 64, width: int = 2048) -> None:
        self.capacity, self.width = int(capacity), int(width)
        self._raw = ctx.RawArray("B", self.capacity * self.width)
        self._len = ctx.RawArray("i", self.capacity)
        self._head = ctx.RawValue("q", 0)
        self._tail = ctx.RawValue("q", 0)

    def put_nowait(self, item: tuple[int, str]) -> None:
        worker, text = item
        head = int(self._head.value)
        if head - int(self._tail.value) >= self.capacity:
            return
        data = f"{int(worker)}\x00{text}".encode("utf-8", "replace")[: self.width]
        slot = head % self.capacity
        buf = np.frombuffer(self._raw, dtype=np.uint8)
        buf[slot * self.width : slot * self.width + len(data)] = np.frombuffer(data, dtype=np.uint8)
        self._len[slot] = len(data)
        self._head.value = head + 1

    def drain(self) -> list[tuple[int, str]]:
        head, tail = int(self._head.value), int(self._tail.value)
        buf = np.frombuffer(self._raw, dtype=np.uint8)
        out = []
        for i in range(tail, head):
            slot = i % self.capacity
            data = bytes(buf[slot * self.width : slot * self.width + self._len[slot]]).decode("utf-8", "replace")
            worker, _, text = data.partition("\x00")
            out.append((int(worker), text))
        self._tail.value = head
        return out
