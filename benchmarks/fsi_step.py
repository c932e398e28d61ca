"""Benchmark of the fin-ray FSI solver on one core: step, episode, pressure solve, memory.

    python benchmarks/fsi_step.py [--steps 200] [--full-episode]

For the default resolution (32 cells per ray length, 40 ray elements), twice it in
each direction (64, 80), and the default spacing on a uniform 6 L x 4 L grid (DCT
pressure solve instead of the dense one of stretched grids): wall time per numerical step (mean over ``--steps``
after a warm-up of 50 steps from the impulsive start), the 4000-step episode time
(measured with ``--full-episode`` at the default resolution, else extrapolated),
one pressure solve on the same grid (wall and CPU time: on a shared machine the CPU
time of this process is the fairer figure), and memory: the peak of the Python/numpy
allocations of building the simulation and its first 50 steps (tracemalloc, which is
off while timing) and the process's peak resident set (interpreter, numba, LLVM and
the earlier cases of the run included; the kernels are compiled in a child process
first, so compilation does not count). Writes
``benchmarks/results/fsi_step.{json,csv,png}``.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ[_var] = "1"  # one core, as an env worker runs

import argparse  # noqa: E402
import csv  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import resource  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import timeit  # noqa: E402
import tracemalloc  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from aptrl.solvers.fsi.simulation import FinRayConfig, FinRaySimulation  # noqa: E402

RESULTS = Path(__file__).parent / "results"
EPISODE_STEPS = 4000


def epsilon(step: int, dt: float) -> float:
    """A sinusoidal root offset of the paper's range (the cost does not depend on it)."""
    return 0.004 * np.sin(2 * np.pi * 2.0 * step * dt)


def measure(label: str, config: FinRayConfig, steps: int, full_episode: bool) -> dict:
    tracemalloc.start()  # memory of building and stepping; off while timing (it slows numpy)
    sim = FinRaySimulation(config)
    for k in range(50):
        sim.step(epsilon(k + 1, config.dt))
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    start, start_cpu = time.perf_counter(), time.process_time()
    passes = iterations = 0
    for k in range(50, 50 + steps):
        r = sim.step(epsilon(k + 1, config.dt))
        passes, iterations = passes + r.passes, iterations + r.iterations
    step_s = (time.perf_counter() - start) / steps
    step_cpu_s = (time.process_time() - start_cpu) / steps
    episode_s, episode_cpu_s, measured = step_s * EPISODE_STEPS, step_cpu_s * EPISODE_STEPS, False
    if full_episode:
        sim.reset()
        start, start_cpu = time.perf_counter(), time.process_time()
        for k in range(EPISODE_STEPS):
            sim.step(epsilon(k + 1, config.dt))
        episode_s, measured = time.perf_counter() - start, True
        episode_cpu_s = time.process_time() - start_cpu
    rhs = np.random.default_rng(0).standard_normal(sim.grid.shape)
    solve_s = min(timeit.repeat(lambda: sim.fluid.poisson.solve(rhs), number=50, repeat=5)) / 50
    cpu = timeit.Timer(lambda: sim.fluid.poisson.solve(rhs), timer=time.process_time)
    solve_cpu_s = min(cpu.repeat(number=50, repeat=5)) / 50
    return {
        "case": label,
        "cells_per_length": config.cells_per_length,
        "n_elements": config.n_elements,
        "grid": list(sim.grid.shape),
        "step_ms": 1e3 * step_s,
        "step_cpu_ms": 1e3 * step_cpu_s,
        "pressure_solve_ms": 1e3 * solve_s,
        "pressure_solve_cpu_ms": 1e3 * solve_cpu_s,
        "step_over_solve": step_s / solve_s,
        "step_over_solve_cpu": step_cpu_s / solve_cpu_s,
        "episode_s": episode_s,
        "episode_cpu_s": episode_cpu_s,
        "episode_measured": measured,
        "mean_coupling_passes": passes / steps,
        "mean_coupling_corrections": iterations / steps,
        "python_peak_mb": peak / 2**20,
        "process_peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--full-episode", action="store_true")
    args = parser.parse_args()
    # Compile (and cache) the numba kernels in a child first: a first run's compilation
    # (LLVM) would otherwise count ~60 MB towards this process's peak memory.
    warm_up = ("from aptrl.solvers.fsi.simulation import FinRaySimulation; s = FinRaySimulation(); "
               "[s.step(0.0) for _ in range(3)]")
    subprocess.run([sys.executable, "-c", warm_up], check=True)
    rows = [
        measure("default (stretched, dense FDM)", FinRayConfig(), args.steps, args.full_episode),
        measure("2x resolution", FinRayConfig(cells_per_length=64, n_elements=80), args.steps,
                False),
        # the same core spacing on a uniform 6 L x 4 L grid: DCT pressure solve, smaller domain
        measure("uniform 6Lx4L (DCT)", FinRayConfig(upstream=1.5, downstream=4.5,
                                                    half_height=2.0, stretch_ratio=1.0),
                args.steps, False),
    ]
    meta = {"machine": platform.processor() or platform.machine(),
            "cpus": os.cpu_count(), "python": platform.python_version(),
            "load_average_after": os.getloadavg(), "command": "python benchmarks/fsi_step.py"
            + (" --full-episode" if args.full_episode else "") + f" --steps {args.steps}"}
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "fsi_step.json").write_text(json.dumps({"meta": meta, "results": rows}, indent=2))
    with open(RESULTS / "fsi_step.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=[k for k in rows[0] if k != "grid"] + ["grid"])
        writer.writeheader()
        for row in rows:
            writer.writerow({**row, "grid": "x".join(map(str, row["grid"]))})
    for row in rows:
        print(json.dumps(row))
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    fig, ax = plt.subplots(figsize=(7, 4))
    labels = [f"{r['case'].split(' (')[0]}\n{r['grid'][0]}x{r['grid'][1]}" for r in rows]
    x = np.arange(len(rows))
    ax.bar(x - 0.2, [r["step_cpu_ms"] for r in rows], 0.4, label="one FSI step")
    ax.bar(x + 0.2, [4 * r["pressure_solve_cpu_ms"] for r in rows], 0.4,
           label="4 x pressure solve")
    ax.set_xticks(x, labels)
    ax.set_ylabel("CPU ms (one core)")
    ax.set_yscale("log")
    ax.set_title("fin-ray FSI step cost")
    ax.legend()
    fig.tight_layout()
    fig.savefig(RESULTS / "fsi_step.png", dpi=120)


if __name__ == "__main__":
    main()
