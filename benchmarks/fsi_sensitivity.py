"""Sensitivity of the fin-ray episode's totals to domain size, grid and time step.

    python benchmarks/fsi_sensitivity.py [--cycles 4] [--cases default,big_domain,...]
    python benchmarks/fsi_sensitivity.py --cycles 100 --cases default,big_domain --transient 5 --block 5 --jobs 2

The checks in ``tests/fsi/test_simulation.py`` (slow) compare first-cycle means, before the
separated wake at Re 3690 has amplified small differences. This script runs the whole
episode the RL env and the baseline use (four cycles from rest, the sinusoidal offset
0.004 sin(2 pi f t), which is the middle of the paper's grid) and reports, per case, the
mean thrust and fluid power of every cycle and of the episode, the episode efficiency
(sum thrust * v / sum power), and their differences from the default setup:

* ``big_domain``: the domain doubled, 56 L x 48 L instead of 28 L x 24 L (walls and outlet;
  target < 2 % on mean thrust); ``small_domain``: an earlier default, 11 L x 8 L with 5 %
  stretching; ``revision_2``: the default grid of solver revision 2 (core to 2.5 L downstream,
  10 % growth, 187 x 170 cells, against revision 3's 2 L and 40 %, 125 x 124);
  ``stretch_1.05``: the default domain with 5 % cell growth;
* ``coarse`` / ``fine``: 24 and 48 cells per L instead of 32 (with 30 / 60 ray elements);
* ``half_dt``: dt = 0.25 ms instead of 0.5 ms.

From the second cycle on the wake's state decides much of a cycle's thrust (net thrust is
a few % of the force scale P / v, and the separated wake amplifies small differences), so
four-cycle totals of two setups differ by more than their setups do; with ``--cycles N``
the mean over cycles ``--transient``+1..N and its standard error from means over blocks of
``--block`` cycles (cycle means are correlated; ``steady_*``) compare the setups'
statistics instead. Writes ``benchmarks/results/fsi_sensitivity.{json,csv}`` (4 cycles) or
``fsi_sensitivity_<N>cycles.{json,csv}``.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import csv  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import multiprocessing  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from aptrl.solvers.fsi.simulation import FinRayConfig, FinRaySimulation  # noqa: E402

RESULTS = Path(__file__).parent / "results"
BASE = FinRayConfig()
CASES = {
    "default": BASE,
    "big_domain": dataclasses.replace(BASE, upstream=16.0, downstream=40.0, half_height=24.0),
    "small_domain": dataclasses.replace(BASE, upstream=3.0, downstream=8.0, half_height=4.0,
                                        stretch_ratio=1.05),
    "revision_2": dataclasses.replace(BASE, core=(1.0, 2.5, 1.5), stretch_ratio=1.1),
    "stretch_1.05": dataclasses.replace(BASE, stretch_ratio=1.05),
    "coarse": dataclasses.replace(BASE, cells_per_length=24, n_elements=30),
    "fine": dataclasses.replace(BASE, cells_per_length=48, n_elements=60),
    "half_dt": dataclasses.replace(BASE, dt=2.5e-4),
}


def steady(values: np.ndarray, transient: int, block: int) -> tuple[float, float]:
    """Mean of the cycle means after ``transient`` cycles, and its standard error from the
    means of consecutive blocks of ``block`` cycles (NaN when fewer than two blocks)."""
    later = values[transient:]
    if later.size == 0:
        return float("nan"), float("nan")
    blocks = later[: later.size // block * block].reshape(-1, block).mean(axis=1)
    se = float(blocks.std(ddof=1) / np.sqrt(blocks.size)) if blocks.size > 1 else float("nan")
    return float(later.mean()), se


def episode(config: FinRayConfig, cycles: int, transient: int = 1, block: int = 1) -> dict:
    sim = FinRaySimulation(config)
    per_cycle = round(config.motion.period / config.dt)
    omega = 2 * np.pi * config.motion.frequency
    rows, substeps = [], 0
    t0 = time.process_time()
    for k in range(cycles * per_cycle):
        r = sim.step(0.004 * np.sin(omega * (k + 1) * config.dt))
        rows.append((r.thrust, r.power))
        substeps += r.substeps - 1
    data = np.array(rows).reshape(cycles, per_cycle, 2)
    thrust, power = data[..., 0].mean(axis=1), data[..., 1].mean(axis=1)
    (steady_thrust, thrust_se), (steady_power, power_se) = (steady(a, transient, block) for a in (thrust, power))
    return {
        "grid": list(sim.grid.shape),
        "steady_thrust": steady_thrust,
        "steady_thrust_se": thrust_se,
        "steady_power": steady_power,
        "steady_power_se": power_se,
        "cycle_thrust": thrust.tolist(),
        "cycle_power": power.tolist(),
        "mean_thrust": float(thrust.mean()),
        "mean_power": float(power.mean()),
        "efficiency": float(thrust.mean() * config.inflow_speed / power.mean()),
        "extra_substeps": substeps,
        "cpu_s": time.process_time() - t0,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cycles", type=int, default=4)
    p.add_argument("--cases", default=",".join(CASES))
    p.add_argument("--transient", type=int, default=1, help="cycles left out of the steady statistics")
    p.add_argument("--block", type=int, default=1, help="cycles per block of the standard error")
    p.add_argument("--jobs", type=int, default=1, help="cases run at once, one process (core) each")
    args = p.parse_args()
    names = args.cases.split(",")
    for name in names:
        if name not in CASES:
            p.error(f"unknown case {name!r}; choose from {', '.join(CASES)}")
    jobs = [(CASES[name], args.cycles, args.transient, args.block) for name in names]
    if args.jobs > 1:
        with multiprocessing.get_context("spawn").Pool(args.jobs) as pool:
            outcomes = pool.starmap(episode, jobs)
    else:
        outcomes = [episode(*job) for job in jobs]
    results = dict(zip(names, outcomes, strict=True))
    for name, r in results.items():
        print(name, json.dumps({k: v for k, v in r.items() if not k.startswith("cycle")}), flush=True)
    ref = results.get("default")
    rows = []
    for name, r in results.items():
        row = {"case": name, "grid": "x".join(map(str, r["grid"])), "mean_thrust": r["mean_thrust"],
               "mean_power": r["mean_power"], "efficiency": r["efficiency"], "cpu_s": r["cpu_s"],
               **{k: r[k] for k in ("steady_thrust", "steady_thrust_se", "steady_power", "steady_power_se")}}
        if ref is not None:
            row["thrust_change"] = r["mean_thrust"] / ref["mean_thrust"] - 1.0
            row["power_change"] = r["mean_power"] / ref["mean_power"] - 1.0
            pairs = zip(r["cycle_thrust"], ref["cycle_thrust"], strict=True)
            row["cycle_thrust_change"] = [a / b - 1.0 for a, b in pairs]
        rows.append(row)
    RESULTS.mkdir(exist_ok=True)
    meta = {"machine": platform.machine(), "cpus": os.cpu_count(), "cycles": args.cycles,
            "transient": args.transient, "block": args.block,
            "command": f"python benchmarks/fsi_sensitivity.py --cycles {args.cycles} --cases {args.cases} "
                       f"--transient {args.transient} --block {args.block} --jobs {args.jobs}"}
    stem = "fsi_sensitivity" if args.cycles == 4 else f"fsi_sensitivity_{args.cycles}cycles"
    (RESULTS / f"{stem}.json").write_text(json.dumps({"meta": meta, "cases": results, "rows": rows}, indent=1))
    with (RESULTS / f"{stem}.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=[k for k in rows[0] if k != "cycle_thrust_change"], extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    for row in rows:
        print(row)


if __name__ == "__main__":
    main()
