"""Control steps per second of the KS environment: our numba kernel, our numpy reference,
and the authors' demo implementation, on one thread (CPU time per control step).

    python benchmarks/ks_solver.py [--demo PATH/TO/PIMBRL] [--out benchmarks/results]

One control step is 250 RK4 steps of the 64-point KS scheme (T = 0.25). Measured:

* ``env``: ``gymnasium.make("aptrl/KS-v0").step`` (numba), the cost a training worker sees;
* ``numba`` / ``numpy``: :meth:`aptrl.solvers.ks.KSSolver.step` on batches of 1, 8, 64;
* ``demo-torch``: the demo's ``ks.step`` (TorchScript, dense 64 x 64 matrix products,
  float32), its single-env path; ``demo-numpy``: its batched ``ks.step_p`` (numpy
  matrix products, float64) on batches of 1, 8, 64.

The demo lives in the PIMBRL repository (the APT-RL repository's submodule); pass its
checkout with ``--demo``; without one the demo rows are skipped. None of its code is
part of this project. Each case is timed ``--repeats`` times over enough calls to last
``--min-time`` seconds. The figures are CPU seconds of this (single-threaded) process,
best repeat, so that other load on a shared machine, which delays the process but does
not make it work more, does not enter; wall-clock figures and medians are kept too.
Writes ``ks_solver.json`` (all figures and the machine), ``ks_solver.csv`` (one row per
case) and ``ks_solver.png``.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

# One thread everywhere, set before numpy, numba or torch start their thread pools.
for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ[_var] = "1"

import numpy as np  # noqa: E402

from aptrl.machine import cpu_summary  # noqa: E402
from aptrl.provenance import git_commit  # noqa: E402

BATCHES = (1, 8, 64)


def time_call(fn: Callable[[], object], repeats: int, min_time: float) -> dict[str, float]:
    """Seconds per call of ``fn``: best and median over ``repeats`` timed runs, of the
    process's CPU time (primary: on a shared machine it excludes the time this process
    waits for a core) and of wall time."""
    fn()  # warm-up: compilation, caches, allocator
    start = time.perf_counter()
    fn()
    once = time.perf_counter() - start
    calls = max(1, int(min_time / max(once, 1e-9)))
    cpu, wall = [], []
    for _ in range(repeats):
        start_cpu, start_wall = time.process_time(), time.perf_counter()
        for _ in range(calls):
            fn()
        cpu.append((time.process_time() - start_cpu) / calls)
        wall.append((time.perf_counter() - start_wall) / calls)
    return {
        "cpu_seconds_per_call": min(cpu),
        "median_cpu_seconds_per_call": statistics.median(cpu),
        "wall_seconds_per_call": min(wall),
        "median_wall_seconds_per_call": statistics.median(wall),
    }


@contextlib.contextmanager
def demo_import(path: Path) -> Iterator[object]:
    """The demo's ``envs`` module, imported from ``path/src`` with ``path`` as the working
    directory (it loads ``ks_init.tensor`` by a relative path)."""
    cwd = os.getcwd()
    sys.path.insert(0, str(path / "src"))
    os.chdir(path)
    try:
        import envs  # type: ignore[import-not-found]

        yield envs
    finally:
        os.chdir(cwd)
        sys.path.remove(str(path / "src"))


def run(demo: Path | None, repeats: int, min_time: float) -> list[dict]:
    import gymnasium as gym

    import aptrl  # noqa: F401  (registers aptrl/KS-v0)
    from aptrl.solvers.ks import KSSolver, attractor_bank

    rows: list[dict] = []

    def record(impl: str, batch: int, fn: Callable[[], object]) -> None:
        timing = time_call(fn, repeats, min_time)
        best = timing["cpu_seconds_per_call"]
        rows.append(
            {
                "implementation": impl,
                "batch": batch,
                **timing,
                "us_per_env_step": 1e6 * best / batch,
                "env_steps_per_second": batch / best,
            }
        )
        print(f"{impl:>11} batch {batch:>3}: {1e6 * best / batch:12.1f} us per env-step", flush=True)

    solver = KSSolver()
    bank = attractor_bank(solver)
    rng = np.random.default_rng(0)

    env = gym.make("aptrl/KS-v0")
    env.reset(seed=0)
    action = np.zeros(4, dtype=np.float32)
    # Zero action keeps the state on the attractor however many steps are timed.
    record("env", 1, lambda: env.step(action))

    for impl in ("numba", "numpy"):
        stepper = KSSolver(backend=impl)
        for batch in BATCHES:
            u = bank[:batch].copy()
            a = rng.uniform(-0.5, 0.5, (batch, 4))
            record(impl, batch, lambda s=stepper, u=u, a=a: s.step(u, a))

    if demo is not None:
        import torch

        torch.set_num_threads(1)
        with demo_import(demo) as envs:
            ks = envs.ks(device="cpu")
            ks.reset()
            record("demo-torch", 1, lambda: ks.step(torch.zeros(4)))
            for batch in BATCHES:
                state = bank[:batch, :, None].copy()
                a = rng.uniform(-0.5, 0.5, (batch, 4))
                record("demo-numpy", batch, lambda s=state, a=a: ks.step_p(s, a))
    return rows


def ratios(rows: list[dict]) -> dict[str, float]:
    cost = {(r["implementation"], r["batch"]): r["us_per_env_step"] for r in rows}
    out = {
        "numba batch-1 over batch-64 cost per env-step": cost["numba", 1] / cost["numba", 64],
        "env (single) over numba batch-64 cost per env-step": cost["env", 1] / cost["numba", 64],
        "numpy batch-1 over batch-64 cost per env-step": cost["numpy", 1] / cost["numpy", 64],
    }
    if ("demo-torch", 1) in cost:
        out["demo-torch over env, single-env control step"] = cost["demo-torch", 1] / cost["env", 1]
        out["demo-torch over numba batch-1"] = cost["demo-torch", 1] / cost["numba", 1]
        out["demo-numpy batch-64 over numba batch-64"] = cost["demo-numpy", 64] / cost["numba", 64]
    return out


def machine() -> dict[str, str]:
    import numba
    import torch

    commit = git_commit()
    return {
        "cpu": cpu_summary(),
        "threads": "1",
        "python": platform.python_version(),
        "numpy": np.__version__,
        "numba": numba.__version__,
        "torch": torch.__version__,
        "git_commit": commit,
        "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        # Other work on a shared machine still slows CPU time a little (shared caches,
        # clock), and wall time a lot.
        "load_average_1min": f"{os.getloadavg()[0]:.2f}",
        "cpu_count": str(os.cpu_count()),
    }


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    impls = list(dict.fromkeys(r["implementation"] for r in rows))
    batches = sorted({r["batch"] for r in rows})
    cost = {(r["implementation"], r["batch"]): r["us_per_env_step"] for r in rows}
    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    width = 0.8 / len(batches)
    for j, batch in enumerate(batches):
        xs = [i + (j - (len(batches) - 1) / 2) * width for i, m in enumerate(impls)]
        ys = [cost.get((m, batch), np.nan) for m in impls]
        bars = ax.bar(xs, ys, width, label=f"batch {batch}")
        ax.bar_label(bars, fmt="%.0f", fontsize=7, padding=1)
    ax.set_xticks(range(len(impls)), impls)
    ax.set_yscale("log")
    ax.set_ylim(bottom=50.0)
    ax.set_ylabel("CPU time per env control step [us]")
    ax.set_title("KS control step (250 RK4 steps, 64 points), one thread")
    ax.legend(loc="upper left")
    ax.grid(axis="y", which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--demo", type=Path, help="checkout of the PIMBRL demo repository")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--min-time", type=float, default=0.3, help="seconds per timed repeat")
    args = parser.parse_args(argv)
    demo = args.demo
    if demo is not None and not (demo / "src" / "envs.py").exists():
        print(f"no demo checkout at {demo} (src/envs.py missing): skipping the demo rows")
        demo = None

    rows = run(demo, args.repeats, args.min_time)
    summary = ratios(rows)
    for name, value in summary.items():
        print(f"{name}: {value:.1f}x")

    args.out.mkdir(parents=True, exist_ok=True)
    report = {"machine": machine(), "ratios": summary, "rows": rows}
    (args.out / "ks_solver.json").write_text(json.dumps(report, indent=2) + "\n")
    with open(args.out / "ks_solver.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    plot(rows, args.out / "ks_solver.png")


if __name__ == "__main__":
    main()
