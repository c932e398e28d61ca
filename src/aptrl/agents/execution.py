"""How a learner's update runs on its device: precision, Adam kernel, compilation, threads.

None of these options changes what an update computes, only how fast and in what
floating-point rounding:

- **precision**: ``bf16`` runs the matrix products of forward and backward passes under
  :func:`torch.autocast` in bfloat16. Parameters, gradients and Adam's moments stay
  float32 ("master weights"), and the losses and the policy's log-probabilities are
  computed from float32 network outputs, so only the matmul inputs are rounded.
- **adam**: torch's fused Adam kernel (one pass over all parameters of an optimiser),
  the multi-tensor ``foreach`` kernel, or the per-parameter loop. Same algorithm.
- **compile**: :func:`torch.compile` of the loss computations (forward and, through
  AOTAutograd, backward); with CUDA graphs on a GPU.
- **threads**: torch's intra-op threads of the learner process, settable while it runs.

Each option is checked against the machine when the agent is built, so an unsupported
choice fails at once with the reason, not after the first thousand environment steps.
"""

from __future__ import annotations

import contextlib
import platform
import sys
import warnings
from collections.abc import Callable, Iterable
from functools import cache
from typing import Any, TypeVar

import torch

from aptrl.agents.config import ADAM_KERNELS, PRECISIONS
from aptrl.machine import cpu_flags

F = TypeVar("F", bound=Callable[..., Any])


# ---------------------------------------------------------------------------- precision
@cache
def cpu_bf16_matmul() -> str | None:
    """The CPU's bfloat16 matrix-multiply support: ``"AMX-BF16"``, ``"AVX512-BF16"``,
    ``"ARM-BF16"``, or None when it has none.

    Without one of these, oneDNN emulates bfloat16 with float32 instructions plus
    conversions, which is slower than plain float32: such CPUs are refused bf16.
    Read from the kernel's CPU flags; where those are unreadable (not Linux), from
    torch's own CPU feature probes.
    """
    flags = cpu_flags()
    if flags:
        if "amx_bf16" in flags:
            return "AMX-BF16"
        if "avx512_bf16" in flags:
            return "AVX512-BF16"
        if platform.machine().lower() in ("aarch64", "arm64") and "bf16" in flags:
            return "ARM-BF16"
        return None
    probes = (("AMX-BF16", "_is_amx_tile_supported"), ("AVX512-BF16", "_is_avx512_bf16_supported"))
    for name, probe in probes:
        fn = getattr(torch.cpu, probe, None)
        if fn is not None and fn():
            return name
    return None


def resolve_precision(precision: str, device: torch.device) -> torch.dtype | None:
    """The autocast dtype of ``precision`` on ``device``; None for plain float32.

    ``"auto"`` is float32 on every device for now. bf16 becomes its choice only once
    learning curves (three seeds) show bf16 within seed noise of float32, which has not
    been measured yet; ``"bf16"`` asks for it explicitly.

    Raises:
        ValueError: ``precision`` is not one of :data:`PRECISIONS`, or ``"bf16"`` on a
            device without bfloat16 matrix multiplies (named in the message).
    """
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    if precision != "bf16":
        return None
    if device.type == "cuda":
        if not torch.cuda.is_bf16_supported():
            raise ValueError(f"precision 'bf16': {torch.cuda.get_device_name(device)} has no bfloat16 support")
    elif device.type == "cpu":
        if cpu_bf16_matmul() is None:
            raise ValueError(
                "precision 'bf16': this CPU has no bfloat16 matrix multiply (neither AMX-BF16 nor AVX512-BF16); "
                "bf16 would be emulated and slower than fp32: use precision 'fp32'"
            )
    else:
        raise ValueError(f"precision 'bf16' is supported on CPU and CUDA learners, not on {device.type!r}")
    return torch.bfloat16


def autocast(device: torch.device, dtype: torch.dtype | None) -> contextlib.AbstractContextManager[Any]:
    """Autocast to ``dtype`` on ``device``'s type; a no-op context for float32 (``dtype`` None)."""
    if dtype is None:
        return contextlib.nullcontext()
    return torch.autocast(device.type, dtype=dtype)


# ---------------------------------------------------------------------------- Adam
def adam(params: Iterable[torch.Tensor], lr: float, kernel: str, device: torch.device) -> torch.optim.Adam:
    """Adam over ``params`` (all on ``device``) with the implementation ``kernel``.

    ``auto`` is ``fused`` on CPU and CUDA, the fastest measured (``benchmarks/learner.py``:
    about 4x the per-parameter loop on the CPU, where torch's default is that loop),
    and ``foreach`` on other devices.

    Raises:
        ValueError: an unknown ``kernel``.
    """
    if kernel not in ADAM_KERNELS:
        raise ValueError(f"adam must be one of {', '.join(ADAM_KERNELS)}, got {kernel!r}")
    if kernel == "auto":
        kernel = "fused" if device.type in ("cpu", "cuda") else "foreach"
    options = {"fused": {"fused": True}, "foreach": {"foreach": True}, "loop": {"foreach": False}}[kernel]
    return torch.optim.Adam(params, lr=lr, **options)  # type: ignore[arg-type]


# ---------------------------------------------------------------------------- compile
def compile_problem(device: torch.device) -> str | None:
    """Why :func:`torch.compile` cannot run on ``device`` here, or None when it can.

    Checks what fails before any graph is compiled: TorchDynamo's support of this
    Python, a C++ compiler for CPU kernels, Triton for GPU kernels.
    """
    try:
        import torch._dynamo

        if not torch._dynamo.is_dynamo_supported():
            return f"torch.compile does not support Python {sys.version.split()[0]} with torch {torch.__version__}"
    except Exception as exc:  # an import failure of torch's compiler stack
        return f"torch.compile is unavailable: {exc!r}"
    if device.type == "cpu":
        try:
            from torch._inductor.cpp_builder import get_cpp_compiler

            get_cpp_compiler()
        except Exception as exc:
            return f"torch.compile on the CPU needs a C++ compiler (g++ or $CXX); none was found ({exc!r})"
    elif device.type == "cuda":
        try:
            import triton  # noqa: F401
        except ImportError:
            return "torch.compile on CUDA needs the triton package"
    else:
        return f"compile is supported on CPU and CUDA learners, not on {device.type!r}"
    return None


CPU_COMPILE_IS_SLOWER = (
    "compile on a CPU learner: benchmarks/learner.py measured compiled SAC updates slower than eager ones "
    "on an AMX CPU (0.8-0.9x in fp32, 0.7-0.9x in bf16); compile is meant for CUDA learners (CUDA graphs)"
)


def compiled(fn: F, device: torch.device) -> F:
    """``fn`` through :func:`torch.compile`: CUDA graphs on a GPU, inductor's C++ on the CPU.

    The first call compiles (tens of seconds); a failure there is re-raised with the
    way out (``compile false``) in the message. On the CPU it warns: there compiled
    updates measured slower than eager ones (:data:`CPU_COMPILE_IS_SLOWER`), so the
    option stays for GPUs, where CUDA graphs remove the launch overhead of an update's
    ~100 small kernels (not measured here: no GPU was available).

    Raises:
        ValueError: :func:`compile_problem` names a reason it cannot work here.
    """
    problem = compile_problem(device)
    if problem is not None:
        raise ValueError(f"compile: {problem}; set compile to false")
    if device.type == "cpu":
        warnings.warn(CPU_COMPILE_IS_SLOWER, stacklevel=3)
    # "reduce-overhead" = CUDA graphs: an update is ~100 small kernels, launch-bound on a
    # GPU. On the CPU there is no launch overhead to remove; inductor fuses the
    # element-wise ops instead.
    if device.type == "cuda":
        fast = torch.compile(fn, mode="reduce-overhead", dynamic=False)
    else:
        # Inductor's C++ kernels keep the thread count of their compilation: a later
        # set_threads() reaches the matmuls (oneDNN) but not the fused element-wise
        # kernels. Its "cpp.dynamic_threads" option would follow the count, but with torch
        # 2.13 it halves reductions run on 2 threads (a wrong critic loss; see
        # tests/test_learner_speed.py), so it is not used.
        fast = torch.compile(fn, dynamic=False)
    first = [True]

    def call(*args: Any, **kwargs: Any) -> Any:
        if not first[0]:
            return fast(*args, **kwargs)
        try:
            out = fast(*args, **kwargs)
        except Exception as exc:
            message = f"torch.compile of the learner's update failed on {device}; set compile to false"
            raise RuntimeError(message) from exc
        first[0] = False
        return out

    return call  # type: ignore[return-value]


def cudagraph_step_begin(device: torch.device) -> None:
    """Tell CUDA-graph trees that a new update starts, so the previous update's graph
    outputs may be overwritten (a no-op elsewhere)."""
    if device.type == "cuda":
        torch.compiler.cudagraph_mark_step_begin()


# ---------------------------------------------------------------------------- threads
def set_threads(n: int) -> None:
    """Set torch's intra-op threads of this process to ``n`` (>= 1).

    Raises:
        ValueError: ``n`` < 1.
    """
    if int(n) != n or n < 1:
        raise ValueError(f"learner threads must be an integer >= 1, got {n!r}")
    if torch.get_num_threads() != n:
        torch.set_num_threads(int(n))
