"""What computer a result came from: the CPU's model and the features that change speed.

Timings are quoted beside the CPU that gave them (these machines vary: some have AMX and
AVX512-BF16, some do not), so run folders (:mod:`aptrl.provenance`), benchmarks and the
learner's precision check all read the CPU here.
"""

from __future__ import annotations

import os
import platform
from pathlib import Path

#: CPU flags that change what runs fast: bfloat16 matrix units and AVX-512
SPEED_FLAGS = ("amx_bf16", "amx_tile", "avx512_bf16", "avx512f")


def _first_processor(path: str) -> dict[str, str]:
    """Each key of ``/proc/cpuinfo`` (in lower case) with its first value: the first
    processor's, and the trailer's keys on aarch64 (``Hardware``); empty where unreadable.
    One read serves every question about the CPU."""
    try:
        text = Path(path).read_text()
    except OSError:
        return {}
    block: dict[str, str] = {}
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip():
            block.setdefault(key.strip().lower(), value.strip())
    return block


def _flags(block: dict[str, str]) -> frozenset[str]:
    return frozenset((block.get("flags") or block.get("features") or "").split())  # x86 / aarch64


def _model(block: dict[str, str]) -> str:
    for key in ("model name", "cpu model", "hardware"):
        if block.get(key):
            return block[key]
    return platform.processor() or platform.machine()


def _generation(block: dict[str, str]) -> str:
    family, model = block.get("cpu family", ""), block.get("model", "")
    return f"family {family} model {model}" if family and model.isdigit() else ""


def cpu_flags(path: str = "/proc/cpuinfo") -> frozenset[str]:
    """CPU feature flags of the first processor in ``/proc/cpuinfo`` (empty where unreadable)."""
    return _flags(_first_processor(path))


def cpu_model(path: str = "/proc/cpuinfo") -> str:
    """The CPU's model name (``/proc/cpuinfo``; elsewhere what :mod:`platform` knows)."""
    return _model(_first_processor(path))


def cpu_generation(path: str = "/proc/cpuinfo") -> str:
    """x86 ``family F model M`` of the first processor ("" elsewhere): hypervisors often mask
    the model name (``AMD EPYC``, ``Intel(R) Xeon(R) Processor``), and family and model tell
    the generations apart (AMD family 23 model 1 is a first-generation EPYC, 25 a third)."""
    return _generation(_first_processor(path))


def usable_cores() -> int:
    """Logical CPUs this process may run on (its affinity mask; a container or ``taskset``
    can allow fewer than the machine has)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not Linux
        return os.cpu_count() or 1


def cpu_summary(path: str = "/proc/cpuinfo") -> str:
    """One line to print beside a figure: model (with its x86 family and model number), usable
    cores and speed features, e.g. ``Intel(R) Xeon(R) Processor (family 6 model 143), 2 cores
    (amx_bf16, amx_tile, avx512_bf16, avx512f)`` or ``AMD EPYC (family 23 model 1), 2 cores
    (avx2; no AVX-512/AMX)``. Reads ``/proc/cpuinfo`` once."""
    block = _first_processor(path)
    flags = _flags(block)
    if not flags:
        features = "features unknown"
    else:
        features = ", ".join(f for f in SPEED_FLAGS if f in flags) or (
            "avx2; no AVX-512/AMX" if "avx2" in flags else "no AVX2/AVX-512/AMX")
    generation, model = _generation(block), _model(block)
    model = f"{model} ({generation})" if generation else model
    return f"{model}, {usable_cores()} cores ({features})"


#: the columns of the ``cpu`` line of ``/proc/stat``, in jiffies (``man 5 proc``)
STAT_FIELDS = ("user", "nice", "system", "idle", "iowait", "irq", "softirq", "steal")


def cpu_times(path: str = "/proc/stat") -> dict[str, int] | None:
    """The machine's CPU time so far by kind (``STAT_FIELDS``, jiffies over every core), or
    None where ``/proc/stat`` is unreadable (not Linux)."""
    try:
        with open(path) as f:
            first = f.readline().split()
    except OSError:
        return None
    if not first or first[0] != "cpu":
        return None
    values = [int(v) for v in first[1 : 1 + len(STAT_FIELDS)]]
    values += [0] * (len(STAT_FIELDS) - len(values))  # old kernels have no steal column
    return dict(zip(STAT_FIELDS, values))


def cpu_shares(before: dict[str, int] | None, after: dict[str, int] | None) -> dict[str, float] | None:
    """What the cores did between two :func:`cpu_times` reads, as fractions of all CPU time:
    ``busy`` (user, nice, system, irq, softirq), ``idle`` (with iowait) and ``steal`` (time
    the hypervisor gave another guest: on a shared VM, a share that a benchmark lost).
    None where either read is missing or no time passed."""
    if before is None or after is None:
        return None
    delta = {k: after[k] - before[k] for k in STAT_FIELDS}
    total = sum(delta.values())
    if total <= 0:
        return None
    busy = sum(delta[k] for k in ("user", "nice", "system", "irq", "softirq"))
    return {"busy": busy / total, "idle": (delta["idle"] + delta["iowait"]) / total, "steal": delta["steal"] / total}


def boot_id(path: str = "/proc/sys/kernel/random/boot_id") -> str | None:
    """This kernel's boot id (Linux; None elsewhere): a process id recorded in a run folder
    means that process only on the boot that recorded it."""
    try:
        return Path(path).read_text().strip() or None
    except OSError:
        return None
