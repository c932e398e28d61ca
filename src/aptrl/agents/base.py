"""The one interface every learner (SAC, TD3, DDPG) offers to the training strategies.

An agent is a pure learner: it owns networks and optimisers, nothing else. It never
steps an environment and never starts a process. Environment workers act with an
:class:`Actor`, a CPU copy of the policy network built from an :class:`ActorSpec`
and refreshed from a flat weight vector that the learner publishes.
"""

from __future__ import annotations

import copy
import dataclasses
import warnings
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterable, Iterator
from contextlib import AbstractContextManager, contextmanager
from dataclasses import dataclass
from typing import Any, ClassVar, NamedTuple, TypeVar

import numpy as np
import torch
from torch import nn

from aptrl.agents import execution
from aptrl.agents.config import AgentConfig
from aptrl.agents.execution import set_threads

F = TypeVar("F", bound=Callable[..., Any])


class Batch(NamedTuple):
    """A sampled mini-batch, as tensors on the learner's device.

    ``done`` is 1 only for a real end of the episode (``terminated``); transitions
    cut by a time limit or an aborted simulation (``truncated``) keep ``done = 0``
    and are bootstrapped from ``next_obs``.
    """

    obs: torch.Tensor  # (B, obs_dim) float32
    action: torch.Tensor  # (B, act_dim) float32, in [-1, 1]
    reward: torch.Tensor  # (B,) float32
    next_obs: torch.Tensor  # (B, obs_dim) float32
    done: torch.Tensor  # (B,) float32, 1.0 where terminated


def resolve_device(device: str) -> torch.device:
    """``"auto"`` picks CUDA when present, else CPU; anything else is passed to torch."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        return torch.device(device)
    except RuntimeError as exc:
        raise ValueError(f"unknown device {device!r}: use 'auto', 'cpu', 'cuda' or 'cuda:N'") from exc


class Actor(nn.Module, ABC):
    """Policy network as used by an environment worker (CPU, no gradients).

    The learner's own policy is an actor of the same class (on the learner's device),
    so a worker's copy loaded with :meth:`load_flat_weights` acts exactly like it.
    """

    generator: torch.Generator
    """CPU generator of the exploration noise, seeded with :meth:`seed` (0 until then)."""

    def __init__(self) -> None:
        super().__init__()
        self.generator = torch.Generator().manual_seed(0)

    @abstractmethod
    def act(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray:
        """Actions in [-1, 1] for a batch of observations ``(B, obs_dim)`` -> ``(B, act_dim)``.

        ``deterministic=False`` adds the algorithm's exploration (SAC: sample from the
        squashed Gaussian; TD3/DDPG: Gaussian action noise, clipped to [-1, 1]).
        """

    def _obs_tensor(self, obs: np.ndarray) -> torch.Tensor:
        """``(B, obs_dim)`` observations as float32 on this network's device."""
        x = np.asarray(obs, dtype=np.float32)
        if x.ndim != 2:
            raise ValueError(f"act() takes a batch (B, obs_dim) of observations, got {x.shape}")
        return torch.as_tensor(x, device=next(self.parameters()).device)

    @staticmethod
    def _to_numpy(action: torch.Tensor) -> np.ndarray:
        return action.detach().cpu().numpy().astype(np.float32, copy=False)

    def seed(self, seed: int) -> None:
        """Seed this actor's exploration noise generator."""
        self.generator = torch.Generator().manual_seed(int(seed))

    def flat_weights(self) -> np.ndarray:
        """All parameters as one float32 vector (the unit of weight publishing)."""
        flat = nn.utils.parameters_to_vector(self.parameters()).detach().cpu()
        return flat.numpy().astype(np.float32)

    def load_flat_weights(self, flat: np.ndarray | torch.Tensor) -> None:
        """Load a vector produced by :meth:`flat_weights` of an actor of the same spec.

        The values are copied into the existing parameters, so each stays on its device (a
        CUDA learner's actor stays on the GPU) and shares no memory with ``flat``, which the
        caller may reuse; ``nn.utils.vector_to_parameters`` would make every parameter a view
        of ``flat`` on its device instead."""
        vec = torch.as_tensor(flat).reshape(-1)
        params = list(self.parameters())
        n = sum(p.numel() for p in params)
        if vec.numel() != n:
            raise ValueError(f"weight vector has {vec.numel()} values, actor needs {n}")
        with torch.no_grad():
            offset = 0
            for p in params:
                p.copy_(vec[offset:offset + p.numel()].view_as(p))  # copy_ casts dtype and device
                offset += p.numel()


@dataclass(frozen=True)
class ActorSpec:
    """Everything a worker process needs to rebuild the actor (picklable, small)."""

    algo: str
    """``"sac"`` (squashed Gaussian actor) or ``"td3"``/``"ddpg"`` (deterministic actor)."""
    obs_dim: int
    act_dim: int
    hidden: tuple[int, ...]
    """Hidden layer widths, as in the agent's config."""
    exploration_noise: float = 0.1
    """Gaussian action-noise std of a deterministic actor; unused by SAC (it samples its policy)."""

    def build(self) -> Actor:
        from aptrl.agents import build_actor

        return build_actor(self)


class Agent(ABC):
    """Off-policy learner. Subclasses: :class:`~aptrl.agents.sac.SAC`, TD3, DDPG."""

    obs_dim: int
    act_dim: int
    device: torch.device
    updates: int
    """Number of gradient updates done so far (the learner's version counter counts these)."""

    @abstractmethod
    def act(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray:
        """Actions in [-1, 1] for ``(B, obs_dim)`` observations, from the learner's own networks."""

    @abstractmethod
    def step(self, batch: Batch) -> None:
        """One gradient update on ``batch``, without waiting for the device.

        Increments :attr:`updates`. Nothing is copied back to the host, so a GPU learner
        can queue updates back to back; read the metrics with :meth:`metrics` when
        they are to be written, not after every update.
        """

    @abstractmethod
    def metrics(self) -> dict[str, float]:
        """Scalar metrics (losses, alpha, ...) of the latest :meth:`step`; ``{}`` before the first.

        The metric names are the same after every update. On a GPU this waits for the
        update to finish (one device-to-host copy).
        """

    def update(self, batch: Batch) -> dict[str, float]:
        """:meth:`step`, then its :meth:`metrics` (one host synchronisation per call)."""
        self.step(batch)
        return self.metrics()

    def set_threads(self, n: int) -> None:
        """Use ``n`` torch intra-op threads for the updates from now on (process-wide).

        Meant to be called while training runs, when the cores left to the learner change
        (workers paused or resumed). A learner compiled on the CPU (``compile``) keeps the
        thread count of its compilation in its fused element-wise kernels; its matmuls
        follow ``n``.

        Raises:
            ValueError: ``n`` < 1.
        """
        set_threads(n)

    @property
    def threads(self) -> int:
        """The torch intra-op threads the updates use now."""
        return torch.get_num_threads()

    @abstractmethod
    def actor_spec(self) -> ActorSpec:
        """The spec of the worker-side actor matching this agent's policy."""

    @abstractmethod
    def actor_flat_weights(self) -> np.ndarray:
        """Current policy weights as the flat float32 vector an :class:`Actor` loads."""

    @abstractmethod
    def state_dict(self) -> dict[str, Any]:
        """Networks, target networks, optimisers, entropy temperature, update count, RNG state."""

    @abstractmethod
    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore everything :meth:`state_dict` saved, so training resumes exactly."""


@contextmanager
def seeded_init(seed: int) -> Iterator[None]:
    """Seed torch's CPU RNG for network initialisation without leaking into the caller's RNG.

    Networks are initialised on the CPU inside this block and moved afterwards, so the
    initial weights depend on ``seed`` only, not on the device or on global RNG state.
    """
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        yield


class ActorCriticAgent(Agent):
    """The plumbing SAC, TD3 and DDPG share: device, precision, seeding, acting, weights,
    metrics, checkpoints.

    A subclass sets ``algo``, builds ``self.actor`` (an :class:`Actor` on ``self.device``)
    and its critics and optimisers (with :meth:`_adam`), implements :meth:`_step`, and
    lists everything a checkpoint must hold in :meth:`_checkpointed`.

    Speed options of the config (:mod:`aptrl.agents.execution`): ``precision`` is
    resolved once, here (:attr:`precision`); a subclass runs its forward passes inside
    :meth:`_autocast` and passes the loss functions it wants compiled through
    :meth:`_maybe_compile`.

    Randomness: network initialisation uses torch's CPU RNG seeded with ``seed``
    (:func:`seeded_init`); the noise inside updates (SAC's reparameterised samples,
    TD3's target smoothing) comes from ``self.generator`` on the learner's device,
    seeded with ``seed + 1``; exploration in :meth:`act` comes from the actor's own CPU
    generator, seeded with ``seed``. Nothing touches torch's global RNG.
    """

    algo: ClassVar[str]
    """Registry name of the algorithm (``"sac"``, ``"td3"``, ``"ddpg"``)."""

    actor: Actor

    def __init__(self, obs_dim: int, act_dim: int, config: AgentConfig, seed: int) -> None:
        if obs_dim < 1 or act_dim < 1:
            raise ValueError(f"obs_dim and act_dim must be >= 1, got {obs_dim} and {act_dim}")
        self.obs_dim = int(obs_dim)
        self.act_dim = int(act_dim)
        self.config = config
        self._seed = int(seed)
        self.device = resolve_device(config.device)
        self.amp_dtype = execution.resolve_precision(config.precision, self.device)
        self.precision = "fp32" if self.amp_dtype is None else "bf16"
        """The precision in force (``config.precision`` with ``auto`` resolved)."""
        if config.compile:
            problem = execution.compile_problem(self.device)
            if problem is not None:
                raise ValueError(f"compile: {problem}; set compile to false")
        self.updates = 0
        self.generator = torch.Generator(device=self.device).manual_seed(self._seed + 1)
        # The latest update's metrics as one device tensor, and its names; read on demand.
        self._metric_names: tuple[str, ...] = ()
        self._metric_values: torch.Tensor | None = None
        self._metric_cache: dict[str, float] | None = None

    @abstractmethod
    def _checkpointed(self) -> dict[str, nn.Module | torch.optim.Optimizer | torch.Tensor]:
        """Everything with state to save, by name (networks, targets, optimisers, log_alpha)."""

    @abstractmethod
    def _step(self, batch: Batch) -> dict[str, torch.Tensor]:
        """The gradient update on ``batch`` (on the device); its metrics as 0-d tensors."""

    def step(self, batch: Batch) -> None:
        if self.config.compile:
            execution.cudagraph_step_begin(self.device)
        metrics = self._step(self._on_device(batch))
        self.updates += 1
        # One stacked tensor: an asynchronous kernel, and a copy that a later CUDA-graph
        # replay cannot overwrite.
        self._metric_names = tuple(metrics)
        self._metric_values = torch.stack([v.detach().float().reshape(()) for v in metrics.values()])
        self._metric_cache = None

    def metrics(self) -> dict[str, float]:
        if self._metric_values is None:
            return {}
        if self._metric_cache is None:
            values = self._metric_values.tolist()  # the one device-to-host copy
            self._metric_cache = dict(zip(self._metric_names, values, strict=True))
        return dict(self._metric_cache)

    def _autocast(self) -> AbstractContextManager[Any]:
        """The precision context of forward passes (bf16 autocast, or nothing for fp32)."""
        return execution.autocast(self.device, self.amp_dtype)

    def _adam(self, params: Iterable[torch.Tensor], lr: float) -> torch.optim.Adam:
        """Adam with the config's kernel (``adam``)."""
        return execution.adam(params, lr, self.config.adam, self.device)

    def _maybe_compile(self, fn: F) -> F:
        """``fn`` compiled when ``config.compile`` is set, else ``fn`` itself."""
        return execution.compiled(fn, self.device) if self.config.compile else fn

    def act(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray:
        return self.actor.act(obs, deterministic)

    def _on_device(self, batch: Batch) -> Batch:
        """``batch`` on the learner's device (a no-op when the replay buffer put it there)."""
        return Batch(*(x.to(self.device, non_blocking=True) for x in batch))

    def actor_spec(self) -> ActorSpec:
        return ActorSpec(self.algo, self.obs_dim, self.act_dim, self.config.hidden)

    def actor_flat_weights(self) -> np.ndarray:
        return self.actor.flat_weights()

    def state_dict(self) -> dict[str, Any]:
        # Deep copy: the module and optimiser state dicts alias live tensors, and a
        # checkpoint must not change when training goes on.
        state: dict[str, Any] = {
            name: obj.detach() if isinstance(obj, torch.Tensor) else obj.state_dict()
            for name, obj in self._checkpointed().items()
        }
        state.update(
            algo=self.algo,
            obs_dim=self.obs_dim,
            act_dim=self.act_dim,
            config=dataclasses.asdict(self.config),
            updates=self.updates,
            generator=self.generator.get_state(),
            generator_device=self.device.type,
            actor_generator=self.actor.generator.get_state(),
        )
        return copy.deepcopy(state)

    def load_state_dict(self, state: dict[str, Any]) -> None:
        saved = (state["algo"], state["obs_dim"], state["act_dim"])
        if saved != (self.algo, self.obs_dim, self.act_dim):
            raise ValueError(
                f"checkpoint of (algo, obs_dim, act_dim) = {saved} does not fit "
                f"{(self.algo, self.obs_dim, self.act_dim)}"
            )
        for name, obj in self._checkpointed().items():
            if isinstance(obj, torch.Tensor):
                with torch.no_grad():
                    obj.copy_(state[name])
            elif isinstance(obj, torch.optim.Optimizer):
                obj.load_state_dict(_keep_kernel(state[name], obj))
            else:
                obj.load_state_dict(state[name])
        self.updates = int(state["updates"])
        self.actor.generator.set_state(state["actor_generator"])
        # CPU and CUDA generators have different state formats: a checkpoint moved
        # between device types resumes with freshly seeded update noise.
        if state["generator_device"] == self.device.type:
            self.generator.set_state(state["generator"])
        else:
            warnings.warn(
                f"checkpoint update-noise RNG is from a {state['generator_device']} learner; "
                f"reseeding it for {self.device.type}",
                stacklevel=2,
            )
            self.generator.manual_seed(self._seed + 1 + self.updates)


def _keep_kernel(saved: dict[str, Any], optimizer: torch.optim.Optimizer) -> dict[str, Any]:
    """``saved`` optimiser state with ``optimizer``'s kernel flags (fused, foreach).

    An optimiser's state dict carries its kernel flags in every parameter group, and
    loading it would switch this agent to the kernel of the run that saved it (an old
    checkpoint: the slow per-tensor loop). The kernel is a property of this learner's
    config, not of the training state.
    """
    flags = {k: optimizer.param_groups[0][k] for k in ("fused", "foreach") if k in optimizer.param_groups[0]}
    return {**saved, "param_groups": [{**group, **flags} for group in saved["param_groups"]]}
