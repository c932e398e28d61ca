"""In-memory replay buffer with per-transition metadata and physical quantities.

Every transition keeps, next to ``(obs, action, reward, next_obs)``:

- ``terminated`` and ``truncated`` separately: only ``terminated`` stops bootstrapping,
  so a time limit or an aborted simulation never teaches the critic a false zero value;
- who produced it and when: ``worker_id``, ``policy_version`` (learner updates at the
  time the acting weights were published), ``wall_time``, ``step_duration``;
- the raw physical quantities the environment reported in ``info`` (its
  ``metadata["physics_keys"]``, e.g. thrust and power of the control step), so the
  reward can be recomputed later: a GSLF stage switch relabels the whole buffer.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from aptrl.agents.base import Batch


def transition_dtype(obs_dim: int, act_dim: int, n_physics: int) -> np.dtype:
    """The record layout shared by the transport rings and the buffer."""
    return np.dtype(
        [
            ("obs", np.float32, (obs_dim,)),
            ("action", np.float32, (act_dim,)),
            ("reward", np.float32),
            ("next_obs", np.float32, (obs_dim,)),
            ("terminated", np.bool_),
            ("truncated", np.bool_),
            ("worker_id", np.int32),
            ("policy_version", np.int64),
            ("wall_time", np.float64),
            ("step_duration", np.float64),
            ("episode_step", np.int32),
            ("physics", np.float64, (n_physics,)),
        ]
    )


class ReplayBuffer:
    """Ring-buffer storage of transitions; uniform sampling into torch tensors.

    Args:
        capacity: maximum number of transitions; the oldest are overwritten.
        obs_dim, act_dim: flat observation and action sizes.
        physics_keys: names of the physical quantities stored per transition.
        seed: seed of the sampling generator (sampling is reproducible).

    Thread safety: :meth:`add`, :meth:`sample`, :meth:`sample_packed`, :meth:`relabel`
    and :meth:`load` hold one lock, so a background sampler
    (:class:`~aptrl.replay.prefetch.BatchPrefetcher`) never reads a half-written
    transition. :attr:`generation` counts the changes that invalidate batches sampled
    earlier (a relabel, a load).
    """

    def __init__(
        self,
        capacity: int,
        obs_dim: int,
        act_dim: int,
        physics_keys: tuple[str, ...] = (),
        seed: int = 0,
    ) -> None:
        if capacity <= 0:
            raise ValueError(f"replay capacity must be positive, got {capacity}")
        self.capacity = int(capacity)
        self.obs_dim = int(obs_dim)
        self.act_dim = int(act_dim)
        self.physics_keys = tuple(physics_keys)
        self.dtype = transition_dtype(self.obs_dim, self.act_dim, len(self.physics_keys))
        self.data = np.zeros(self.capacity, dtype=self.dtype)
        self.size = 0
        self.total_inserted = 0
        self._next = 0
        self.rng = np.random.default_rng(seed)
        self.generation = 0
        self._lock = threading.Lock()

    def add(self, records: np.ndarray) -> None:
        """Append records of :func:`transition_dtype` (any number, oldest overwritten first)."""
        if records.dtype != self.dtype:
            raise ValueError(f"records have dtype {records.dtype}, buffer stores {self.dtype}")
        with self._lock:
            self._add(records)

    def _add(self, records: np.ndarray) -> None:
        n = len(records)
        if n == 0:
            return
        if n > self.capacity:  # only the newest fit
            records = records[-self.capacity :]
            self.total_inserted += n - self.capacity
            n = self.capacity
        idx = (self._next + np.arange(n)) % self.capacity
        self.data[idx] = records
        self._next = int((self._next + n) % self.capacity)
        self.size = min(self.size + n, self.capacity)
        self.total_inserted += n

    def sample(self, batch_size: int, device: torch.device | str = "cpu") -> Batch:
        """A uniform mini-batch (with replacement) on ``device``."""
        packed, _ = self.sample_packed(batch_size)
        return self.unpack(torch.from_numpy(packed).to(torch.device(device)), batch_size)

    def sample_packed(self, batch_size: int) -> tuple[np.ndarray, int]:
        """The rows of a uniform mini-batch as one float32 array, and the :attr:`generation`.

        The array holds ``obs, action, reward, next_obs, done`` one after another
        (:meth:`unpack` makes the :class:`Batch` of views), so moving a batch to a GPU is
        one copy. :meth:`sample` draws the same batches from the same generator state.
        """
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        n_obs, n_act = batch_size * self.obs_dim, batch_size * self.act_dim
        packed = np.empty(2 * n_obs + n_act + 2 * batch_size, dtype=np.float32)
        with self._lock:
            if self.size == 0:
                raise RuntimeError("cannot sample from an empty replay buffer")
            idx = self.rng.integers(0, self.size, size=batch_size)
            rows = self.data[idx]
            generation = self.generation
        fields = (rows["obs"], rows["action"], rows["reward"], rows["next_obs"], rows["terminated"])
        start = 0
        for x in fields:
            packed[start : start + x.size] = x.reshape(-1)
            start += x.size
        return packed, generation

    def unpack(self, packed: torch.Tensor, batch_size: int) -> Batch:
        """The :class:`Batch` of views into a :meth:`sample_packed` array (as a tensor, any device)."""
        n_obs, n_act = batch_size * self.obs_dim, batch_size * self.act_dim
        obs, action, reward, next_obs, done = packed.split([n_obs, n_act, batch_size, n_obs, batch_size])
        return Batch(
            obs=obs.view(batch_size, self.obs_dim),
            action=action.view(batch_size, self.act_dim),
            reward=reward,
            next_obs=next_obs.view(batch_size, self.obs_dim),
            done=done,
        )

    def stored(self) -> np.ndarray:
        """The stored records in insertion order (a copy)."""
        with self._lock:
            return self._stored()

    def _stored(self) -> np.ndarray:
        if self.size < self.capacity:
            return self.data[: self.size].copy()
        return np.roll(self.data, -self._next).copy()

    def physics(self) -> dict[str, np.ndarray]:
        """Stored physical quantities by name (views into the buffer, insertion order not kept)."""
        cols = self.data["physics"][: self.size]
        return {k: cols[:, i] for i, k in enumerate(self.physics_keys)}

    def relabel(self, reward_fn: Callable[[dict[str, np.ndarray]], np.ndarray]) -> None:
        """Recompute every stored reward from the stored physical quantities.

        ``reward_fn`` receives a mapping name -> array over the stored transitions and
        returns the new rewards (same length). Used at a GSLF stage switch.
        """
        with self._lock:
            rewards = np.asarray(reward_fn(self.physics()), dtype=np.float32)
            if rewards.shape != (self.size,):
                raise ValueError(f"reward_fn returned shape {rewards.shape}, expected ({self.size},)")
            if not np.all(np.isfinite(rewards)):
                raise ValueError("reward_fn returned non-finite rewards")
            self.data["reward"][: self.size] = rewards
            self.generation += 1  # batches sampled before carry the old rewards

    # ------------------------------------------------------------------ persistence
    def save(self, path: str | Path) -> None:
        """Write the stored transitions and the sampler state to ``path`` (.npz, atomic)."""
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp.npz")
        with self._lock:  # records and sampler state of one moment
            records, total, rng = self._stored(), self.total_inserted, repr(self.rng.bit_generator.state)
        np.savez(
            tmp,
            records=records,
            total_inserted=total,
            capacity=self.capacity,
            physics_keys=np.array(self.physics_keys, dtype=str),
            rng=np.frombuffer(rng.encode(), dtype=np.uint8),
        )
        tmp.replace(path)

    def load(self, path: str | Path) -> None:
        """Restore what :meth:`save` wrote (the layouts must match)."""
        with np.load(path, allow_pickle=False) as f:
            records = f["records"]
            keys = tuple(str(k) for k in f["physics_keys"])
            if keys != self.physics_keys or records.dtype != self.dtype:
                raise ValueError(f"buffer file {path} has another layout ({keys}, {records.dtype})")
            import ast

            rng_state = ast.literal_eval(bytes(f["rng"]).decode())
            with self._lock:
                self.data[:] = np.zeros(1, dtype=self.dtype)
                self.size = 0
                self._next = 0
                self.total_inserted = 0
                self._add(records)
                self.total_inserted = int(f["total_inserted"])
                self.rng.bit_generator.state = rng_state
                self.generation += 1
