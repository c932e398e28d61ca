"""Mini-batches for the learner, sampled ahead in a background thread.

While the learner runs update ``k``, a thread samples batch ``k + 1`` from the replay
buffer, packs it into one float32 array, pins it and copies it to the GPU on a side
stream (on a CPU learner: sampling only). The learner's loop then takes a ready batch
instead of sampling between updates:

>>> with batch_source(buffer, batch_size=256, device=agent.device, prefetch=2) as batches:
...     for _ in range(n):
...         agent.step(batches.next())

Batches are the buffer's own uniform samples, drawn in order from its generator: for
the same seed and the same stored transitions they equal :meth:`ReplayBuffer.sample`'s,
batch for batch. A batch can be up to ``depth`` batches older than the newest
transitions; batches sampled before a relabel (a GSLF reward-stage switch) or a
buffer load are discarded, never trained on.
"""

from __future__ import annotations

import queue
import threading
from types import TracebackType
from typing import NamedTuple, Protocol

import torch

from aptrl.agents.base import Batch
from aptrl.replay.buffer import ReplayBuffer


class BatchSource(Protocol):
    """What the learner's loop takes batches from."""

    def next(self) -> Batch:
        """The next mini-batch, on the learner's device."""
        ...

    def close(self) -> None:
        """Release what the source holds (a thread); idempotent."""
        ...


class DirectSampler:
    """Samples in the caller's thread, at each :meth:`next` (``prefetch = 0``)."""

    def __init__(self, buffer: ReplayBuffer, batch_size: int, device: torch.device | str) -> None:
        self.buffer, self.batch_size, self.device = buffer, int(batch_size), torch.device(device)

    def next(self) -> Batch:
        return self.buffer.sample(self.batch_size, self.device)

    def close(self) -> None:
        pass

    def __enter__(self) -> DirectSampler:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class _Ready(NamedTuple):
    generation: int
    packed: torch.Tensor  # on the device
    copied: torch.cuda.Event | None  # recorded after the host-to-device copy (CUDA only)


class _Failed(NamedTuple):
    error: BaseException


class BatchPrefetcher:
    """Keeps up to ``depth`` batches ready, sampled by a background thread.

    The thread starts at the first :meth:`next` (a buffer is usually empty when the
    learner is built). An exception in the thread (an empty buffer, a device error)
    is raised by the :meth:`next` that would have returned its batch, and by every
    later one. :meth:`close` stops and joins the thread; it is idempotent, and the
    context manager calls it.

    Args:
        buffer: the replay buffer to sample from.
        batch_size: transitions per batch.
        device: the learner's device; on CUDA batches are pinned and copied on a side
            stream, and :meth:`next` makes the caller's stream wait for the copy.
        depth: batches kept ready (>= 1).
    """

    _POLL_S = 0.05  # how often a blocked thread looks at the stop flag

    def __init__(self, buffer: ReplayBuffer, batch_size: int, device: torch.device | str, depth: int = 2) -> None:
        if depth < 1:
            raise ValueError(f"prefetch depth must be >= 1, got {depth}")
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.buffer, self.batch_size, self.device = buffer, int(batch_size), torch.device(device)
        self.depth = int(depth)
        self._ready: queue.Queue[_Ready | _Failed] = queue.Queue(maxsize=self.depth)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._failure: BaseException | None = None
        self._closed = False
        self._cuda = self.device.type == "cuda"
        self._stream = torch.cuda.Stream(self.device) if self._cuda else None
        self.discarded = 0
        """Batches dropped because the buffer was relabelled or reloaded after they were sampled."""

    # ------------------------------------------------------------------ consumer side
    def next(self) -> Batch:
        """The next batch (blocks until the thread has one)."""
        if self._closed:
            raise RuntimeError("the batch prefetcher is closed")
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="aptrl-batch-prefetch", daemon=True)
            self._thread.start()
        while True:
            if self._failure is not None:
                raise self._failure
            item = self._take()
            if isinstance(item, _Failed):
                self._failure = item.error
                continue
            if item.generation != self.buffer.generation:
                self.discarded += 1
                continue
            packed = item.packed
            if item.copied is not None:
                stream = torch.cuda.current_stream(self.device)
                stream.wait_event(item.copied)
                # allocated on the side stream, used on this one: the caching allocator
                # must not reuse it before this stream is done with it
                packed.record_stream(stream)
            return self.buffer.unpack(packed, self.batch_size)

    def _take(self) -> _Ready | _Failed:
        while True:
            try:
                return self._ready.get(timeout=self._POLL_S)
            except queue.Empty:
                assert self._thread is not None
                if not self._thread.is_alive() and self._ready.empty():
                    # the thread always queues its failure before ending; this is a guard
                    # against waiting forever on one that was killed from outside
                    raise RuntimeError("the batch prefetcher thread ended without a batch") from None

    def close(self) -> None:
        """Stop the thread and wait for it (at most a sampling call plus a poll interval)."""
        self._closed = True
        self._stop.set()
        thread, self._thread = self._thread, None
        if thread is not None:
            while thread.is_alive():
                self._drain()  # unblock a put on a full queue
                thread.join(timeout=self._POLL_S)
        self._drain()

    def _drain(self) -> None:
        try:
            while True:
                self._ready.get_nowait()
        except queue.Empty:
            pass

    def __enter__(self) -> BatchPrefetcher:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    # ------------------------------------------------------------------ thread side
    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                if not self._put(self._prepare()):
                    return
        except BaseException as exc:  # handed to the consumer, who re-raises it
            self._put(_Failed(exc))

    def _prepare(self) -> _Ready:
        host, generation = self.buffer.sample_packed(self.batch_size)
        packed = torch.from_numpy(host)
        if not self._cuda:
            return _Ready(generation, packed.to(self.device), None)
        assert self._stream is not None
        pinned = packed.pin_memory()
        with torch.cuda.stream(self._stream):
            on_device = pinned.to(self.device, non_blocking=True)
            copied = torch.cuda.Event()
            copied.record(self._stream)
        return _Ready(generation, on_device, copied)

    def _put(self, item: _Ready | _Failed) -> bool:
        """Queue ``item``, waiting for room; False when stopped meanwhile."""
        while not self._stop.is_set():
            try:
                self._ready.put(item, timeout=self._POLL_S)
                return True
            except queue.Full:
                continue
        return False


def batch_source(
    buffer: ReplayBuffer, batch_size: int, device: torch.device | str, prefetch: int
) -> BatchPrefetcher | DirectSampler:
    """A :class:`BatchPrefetcher` of depth ``prefetch``, or a :class:`DirectSampler` for 0
    (the agent config's ``prefetch`` field)."""
    if prefetch < 0:
        raise ValueError(f"prefetch must be >= 0, got {prefetch}")
    if prefetch == 0:
        return DirectSampler(buffer, batch_size, device)
    return BatchPrefetcher(buffer, batch_size, device, depth=prefetch)
