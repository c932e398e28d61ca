"""Environments that misbehave on purpose, to test fault handling end to end.

They are registered ids (``aptrl/Faulty-v0``) so worker processes (forked or spawned)
can build them like any user environment.
"""

from __future__ import annotations

import os
import time
from typing import Any

import gymnasium as gym
import numpy as np

from aptrl.envs.toy import TargetEnv


class FaultyEnv(TargetEnv):
    """:class:`TargetEnv` that fails at chosen global step counts of its process.

    Args:
        raise_every: every ``raise_every``-th step raises ``RuntimeError`` (0: never),
            as a diverged solver would.
        nan_every: every ``nan_every``-th step returns a NaN observation (0: never).
        abort_every: every ``abort_every``-th step ends the episode as an aborted simulation
            does: ``truncated`` with ``info["aborted"]`` (0: never).
        crash_at: at this step the whole process exits abruptly (``os._exit``), as a
            segfaulting solver or an out-of-memory kill would — but only while the file
            ``crash_marker`` does not exist (it is created first), so a replacement
            worker runs normally (0: never).
        crash_marker: path of that file; empty: every process crashes at ``crash_at``.
        hang_at: at this step the env hangs (sleeps for an hour), as a stuck solver would —
            once per ``hang_marker`` file, created first (0: never).
        hang_marker: path of that file.
        **kwargs: passed to :class:`TargetEnv`.
    """

    # It reports one physical quantity, so tests can follow ``info`` into the replay buffer.
    metadata: dict[str, Any] = {"render_modes": [], "physics_keys": ("squared_error",)}
    _process_steps = 0  # per process: counts across env rebuilds

    def __init__(
        self,
        raise_every: int = 0,
        nan_every: int = 0,
        abort_every: int = 0,
        crash_at: int = 0,
        crash_marker: str = "",
        hang_at: int = 0,
        hang_marker: str = "",
        **kwargs: Any,
    ) -> None:
        super().__init__(**kwargs)
        self.raise_every = raise_every
        self.nan_every = nan_every
        self.abort_every = abort_every
        self.crash_at = crash_at
        self.crash_marker = crash_marker
        self.hang_at = hang_at
        self.hang_marker = hang_marker

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        FaultyEnv._process_steps += 1
        n = FaultyEnv._process_steps
        if self.crash_at and n == self.crash_at:
            if not self.crash_marker:
                os._exit(17)  # every process that gets this far: a worker that always fails
            if _claim(self.crash_marker):
                os._exit(17)
        if self.hang_at and n == self.hang_at and self.hang_marker and _claim(self.hang_marker):
            time.sleep(3600)
        if self.raise_every and n % self.raise_every == 0:
            raise RuntimeError(f"simulated solver divergence at process step {n}")
        obs, reward, terminated, truncated, info = super().step(action)
        if self.abort_every and n % self.abort_every == 0:
            return obs, 0.0, False, True, {"aborted": f"simulated abort at process step {n}"}
        if self.nan_every and n % self.nan_every == 0:
            obs = np.full_like(obs, np.nan)
        return obs, reward, terminated, truncated, {**info, "squared_error": -reward}


class ToyPropulsor(TargetEnv):
    """A one-line 'propulsor' with thrust and power, for reward and GSLF tests.

    The action ``a`` in [-1, 1] sets thrust ``F = 1 + a - a^2`` and power ``P = 2 + a``
    for the step (observation: a random context, as :class:`TargetEnv`). Thrust is
    maximal at ``a = 0.5``; efficiency ``F / P`` at ``a = sqrt(5) - 2``: two objectives
    with known, different optima. ``info`` carries the fin-ray env's physics keys.
    """

    metadata: dict[str, Any] = {
        "render_modes": [],
        "physics_keys": ("thrust", "power", "thrust_cum", "power_cum", "efficiency"),
    }

    def __init__(self, episode_length: int = 10) -> None:
        super().__init__(dim=1, episode_length=episode_length)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        self._cum = [0.0, 0.0]
        return super().reset(seed=seed, options=options)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        a = float(np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[0], -1.0, 1.0))
        f, p = 1.0 + a - a * a, 2.0 + a
        self._cum = [self._cum[0] + f, self._cum[1] + p]
        obs, _, terminated, truncated, _ = super().step(np.zeros(1, np.float32))
        info = {
            "thrust": f,
            "power": p,
            "thrust_cum": self._cum[0],
            "power_cum": self._cum[1],
            "efficiency": self._cum[0] / self._cum[1],
        }
        return obs, f, terminated, truncated, info


class NullEnv(gym.Env[np.ndarray, np.ndarray]):
    """An environment that costs nothing: constant observation, zero reward.

    It isolates the cost of the training pipeline itself (acting, transport, logging) in
    the pipeline benchmark. ``obs_dim``/``act_dim`` set the record size (default: KS's 64 and 4).
    """

    metadata: dict[str, Any] = {"render_modes": [], "physics_keys": ()}

    def __init__(self, obs_dim: int = 64, act_dim: int = 4, episode_length: int = 400) -> None:
        self.observation_space = gym.spaces.Box(-1.0, 1.0, (obs_dim,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (act_dim,), np.float32)
        self._obs = np.zeros(obs_dim, np.float32)
        self.episode_length = episode_length
        self._steps = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self._steps = 0
        return self._obs.copy(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        self._steps += 1
        return self._obs.copy(), 0.0, False, self._steps >= self.episode_length, {}


def _claim(marker: str) -> bool:
    """Create ``marker``; True only for the one process that created it. An exists-then-touch
    check let two workers that reached the same step together both crash or hang."""
    try:
        os.close(os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
    except FileExistsError:
        return False
    return True
