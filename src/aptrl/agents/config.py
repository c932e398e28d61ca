"""Typed hyper-parameters of the learners, one frozen dataclass per algorithm.

Every field has a plain type (``int``, ``float``, ``str``, ``bool``, ``tuple[int, ...]``)
so a config serialises to JSON/YAML and parses from the command line, and every
field has exactly one attribute docstring (the string literal right under it), which
:func:`aptrl.config.field_docs` turns into the CLI help. Values are checked on
construction; a bad value raises :class:`ValueError` naming the field.

Defaults follow the paper (two hidden layers of 512 ReLU units, gamma = 0.99, SAC
with automatic entropy tuning) and, where the paper is silent, the original
algorithm papers (Haarnoja et al. 2018, Fujimoto et al. 2018).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

_DEVICE = re.compile(r"auto|cpu|cuda(:\d+)?")

PRECISIONS = ("fp32", "bf16", "auto")
"""Values of ``precision`` (see :mod:`aptrl.agents.execution`)."""

ADAM_KERNELS = ("auto", "fused", "foreach", "loop")
"""Values of ``adam`` (see :mod:`aptrl.agents.execution`)."""


@dataclass(frozen=True, kw_only=True)
class AgentConfig:
    """Hyper-parameters shared by every learner."""

    hidden: tuple[int, ...] = (512, 512)
    """Hidden layer widths of the policy and Q networks (ReLU); the paper uses two layers of 512."""

    lr_actor: float = 3e-4
    """Adam learning rate of the policy network."""

    lr_critic: float = 3e-4
    """Adam learning rate of the Q network(s)."""

    gamma: float = 0.99
    """Discount factor; truncated transitions are bootstrapped, terminated ones are not."""

    tau: float = 0.005
    """Polyak coefficient in (0, 1] of the targets: target <- tau online + (1 - tau) target."""

    batch_size: int = 256
    """Transitions per gradient update (the authors' demo code used 128)."""

    device: str = "auto"
    """Learner device: 'auto' (CUDA when present, else CPU), 'cpu', 'cuda' or 'cuda:N'."""

    precision: str = "auto"
    """Matmul precision of the updates: 'fp32'; 'bf16' (bfloat16 autocast with float32 weights and
    Adam state; needs a CPU with AMX-BF16/AVX512-BF16 or a GPU with bf16); 'auto' (fp32 for now:
    bf16 is not yet shown to learn as well as fp32)."""

    adam: str = "auto"
    """Adam kernel: 'fused' (one pass over an optimiser's parameters), 'foreach' (multi-tensor),
    'loop' (tensor by tensor, torch's CPU default), 'auto' (fused on CPU and CUDA)."""

    compile: bool = False
    """torch.compile the losses and their gradients (CUDA graphs on a GPU); the first updates take
    seconds to compile. On a CPU it measured slower than eager (benchmarks/learner.py) and warns."""

    prefetch: int = 2
    """Batches a background thread samples from the replay buffer (and moves to the device) ahead of
    the updates; 0 samples in the update loop."""

    init_actor: str = ""
    """A policy file or a run folder (its policies/best.pt) whose actor weights the actor starts from,
    to fine-tune a known controller (a behaviour clone written by aptrl.policy.write_policy, an earlier
    run's policy); the critics start fresh. Not the paper's protocol: report such runs apart. '' starts
    from random weights. A resumed run starts from its checkpoint; the file must still be there."""

    actor_warmup_updates: int = 0
    """Updates at the start in which only the critics learn: the actor (and SAC's temperature) keep
    their initial values, so that an actor started from a policy (init_actor) is not moved by the
    gradients of critics that have not yet learned its values. 0: the actor learns from the first
    update, as in the paper."""

    def __post_init__(self) -> None:
        # YAML/JSON give lists; the dataclass promises a tuple of ints.
        try:
            hidden = tuple(int(h) for h in self.hidden)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"hidden must be a sequence of ints, got {self.hidden!r}") from exc
        object.__setattr__(self, "hidden", hidden)
        self._check("hidden", len(hidden) > 0 and all(h > 0 for h in hidden), "positive widths")
        self._check("lr_actor", self.lr_actor > 0, "> 0")
        self._check("lr_critic", self.lr_critic > 0, "> 0")
        self._check("gamma", 0.0 <= self.gamma <= 1.0, "in [0, 1]")
        self._check("tau", 0.0 < self.tau <= 1.0, "in (0, 1]")
        self._check("batch_size", self.batch_size >= 1, ">= 1")
        device_ok = _DEVICE.fullmatch(self.device) is not None
        self._check("device", device_ok, "'auto', 'cpu', 'cuda' or 'cuda:N'")
        self._check("precision", self.precision in PRECISIONS, "one of " + ", ".join(map(repr, PRECISIONS)))
        self._check("adam", self.adam in ADAM_KERNELS, "one of " + ", ".join(map(repr, ADAM_KERNELS)))
        self._check("compile", isinstance(self.compile, bool), "true or false")
        self._check("prefetch", isinstance(self.prefetch, int) and self.prefetch >= 0, "an integer >= 0")
        self._check("init_actor", isinstance(self.init_actor, str), "a path (a string)")
        self._check("actor_warmup_updates",
                    isinstance(self.actor_warmup_updates, int) and self.actor_warmup_updates >= 0, "an integer >= 0")

    def _check(self, name: str, ok: bool, requirement: str) -> None:
        value = getattr(self, name)
        # NaN passes no comparison, so `ok` is already False for it.
        if not ok or (isinstance(value, float) and math.isnan(value)):
            raise ValueError(f"{type(self).__name__}.{name} must be {requirement}, got {value!r}")


@dataclass(frozen=True, kw_only=True)
class SACConfig(AgentConfig):
    """Soft Actor-Critic (Haarnoja et al. 2018), the paper's learner."""

    autotune_alpha: bool = True
    """Learn the entropy temperature alpha so the policy entropy tracks the target entropy."""

    alpha: float = 0.2
    """Entropy temperature: the fixed value when autotune_alpha is false, else the initial value."""

    lr_alpha: float = 3e-4
    """Adam learning rate of log(alpha) (used when autotune_alpha is true)."""

    target_entropy_per_dim: float = -1.0
    """Target entropy per action dimension: the target is this times act_dim (so -act_dim). Lower it
    (e.g. -3) for less exploration noise; a squashed Gaussian's entropy falls by 1 per e-fold of its
    standard deviation."""

    target_entropy_final: float = -1.0
    """Target entropy per action dimension at the end of the decay (used when
    target_entropy_decay_updates > 0): the target moves linearly from target_entropy_per_dim to this
    value over the first target_entropy_decay_updates updates, then stays. For a policy that must end
    steady (a periodic actuation driven through increments, where per-step noise integrates)."""

    target_entropy_decay_updates: int = 0
    """Updates over which the target entropy decays to target_entropy_final; 0 keeps it constant."""

    def __post_init__(self) -> None:
        super().__post_init__()
        self._check("alpha", self.alpha > 0, "> 0")
        self._check("lr_alpha", self.lr_alpha > 0, "> 0")
        self._check("target_entropy_per_dim", math.isfinite(self.target_entropy_per_dim), "finite")
        self._check("target_entropy_final", math.isfinite(self.target_entropy_final), "finite")
        self._check("target_entropy_decay_updates",
                    isinstance(self.target_entropy_decay_updates, int) and self.target_entropy_decay_updates >= 0,
                    "an integer >= 0")

    def target_entropy(self, updates: int, act_dim: int) -> float:
        """The target entropy of the temperature loss at update number ``updates`` (0-based):
        a function of the update count alone, so a resumed learner follows the same schedule."""
        per_dim = self.target_entropy_per_dim
        if self.target_entropy_decay_updates > 0:
            progress = min(updates / self.target_entropy_decay_updates, 1.0)
            per_dim += (self.target_entropy_final - per_dim) * progress
        return per_dim * act_dim


@dataclass(frozen=True, kw_only=True)
class DDPGConfig(AgentConfig):
    """Deep Deterministic Policy Gradient (Lillicrap et al. 2016)."""

    exploration_noise: float = 0.1
    """Std of the Gaussian noise added to the deterministic action when exploring (action units)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        self._check("exploration_noise", self.exploration_noise >= 0, ">= 0")


@dataclass(frozen=True, kw_only=True)
class TD3Config(DDPGConfig):
    """Twin Delayed DDPG (Fujimoto et al. 2018)."""

    policy_delay: int = 2
    """Critic updates per actor (and target network) update."""

    target_noise: float = 0.2
    """Std of the target policy smoothing noise added to the target action."""

    target_noise_clip: float = 0.5
    """Target policy smoothing noise is clipped to [-target_noise_clip, target_noise_clip]."""

    def __post_init__(self) -> None:
        super().__post_init__()
        self._check("policy_delay", self.policy_delay >= 1, ">= 1")
        self._check("target_noise", self.target_noise >= 0, ">= 0")
        self._check("target_noise_clip", self.target_noise_clip >= 0, ">= 0")
