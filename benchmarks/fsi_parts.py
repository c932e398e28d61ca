"""Parts of a fin-ray step against their previous forms, in one process on one core.

    python benchmarks/fsi_parts.py           # ~1 min on a quiet 2-core machine

**fold**:
The fin ray's cross-stream direction is mirror-symmetric (the same cells above and below the
centreline, Neumann on both walls), so the pressure solver's dense eigenbasis there is applied
as two half-size products on folded data (``aptrl.solvers.fsi.poisson``, ``_fold_forward``):
half the operations of the full-grid forward and backward transforms of a step. This script
runs two simulations of the best-thrust sinusoid side by side in one process, one with the
fold (the solver's default) and one with it switched off (the same basis applied densely), in
alternating blocks of ``--block`` steps, and reports the CPU time per step of each side and
the median of the paired block ratios (folded / dense): adjacent blocks see the same load, so
the paired ratio is the figure on a shared machine, the medians of each side are context.

**cfl**: the CFL number with its blow-up check, one compiled pass over the faces
(``FluidSolver.cfl``), against the previous form (two numpy sums over the ghosted fields for
finiteness, then the compiled rate), alternating blocks of calls on a developed flow; the
values are equal.

Writes ``benchmarks/results/fsi_parts.json``.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ[_var] = "1"  # one core, as an env worker runs

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402

import numpy as np  # noqa: E402

from aptrl.machine import cpu_summary  # noqa: E402
from aptrl.provenance import git_commit  # noqa: E402
from aptrl.solvers.fsi import fluid  # noqa: E402
from aptrl.solvers.fsi.simulation import FinRaySimulation  # noqa: E402
from fsi_step import RESULTS, case_offset  # noqa: E402  (benchmarks/ is this script's path)


def offset(k: int, dt: float) -> float:  # the best-thrust sinusoid
    return case_offset("best_thrust", k, dt)


def paired(a, b, blocks: int, repeat: int, clock: Callable[[], float] = time.process_time) -> dict:
    """Time per call of ``a`` and ``b`` (``clock``: CPU time by default) in alternating blocks
    of ``repeat`` calls, ``a`` first in the even blocks: the medians, the paired ratios a / b,
    and every block's time per call (``a_s``, ``b_s``; also used by ``fsi_kernels.py``)."""
    times: dict[str, list[float]] = {"a": [], "b": []}
    for k in range(blocks):
        for name, f in (("a", a), ("b", b)) if k % 2 == 0 else (("b", b), ("a", a)):
            start = clock()
            for _ in range(repeat):
                f()
            times[name].append((clock() - start) / repeat)
    ta, tb = np.array(times["a"]), np.array(times["b"])
    return {"a_us_median": 1e6 * float(np.median(ta)), "b_us_median": 1e6 * float(np.median(tb)),
            "paired_ratio_median": float(np.median(ta / tb)),
            "paired_ratio_quartiles": [float(q) for q in np.quantile(ta / tb, [0.25, 0.75])],
            "a_s": times["a"], "b_s": times["b"]}


def cfl_check(sim: FinRaySimulation, blocks: int) -> dict:
    f, s = sim.fluid, sim.fluid.state

    def before() -> float:
        if not np.isfinite(np.add.reduce(s.u, axis=None) + np.add.reduce(s.v, axis=None)):
            return float("nan")
        return f.dt * fluid._courant_rate(s.u, s.v, f._inv_dx, f._inv_dy)

    if before() != f.cfl():
        raise SystemExit(f"the fused CFL {f.cfl()} differs from the previous form's {before()}")
    r = paired(f.cfl, before, blocks, 200)
    return {"fused_us_per_call": r["a_us_median"], "previous_us_per_call": r["b_us_median"],
            "paired_ratio_median": r["paired_ratio_median"], "paired_ratio_quartiles": r["paired_ratio_quartiles"],
            "cfl": f.cfl()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--blocks", type=int, default=40, help="blocks per side")
    parser.add_argument("--block", type=int, default=25, help="steps per block")
    args = parser.parse_args()
    dt = FinRaySimulation().config.dt
    folded, dense = FinRaySimulation(epsilon=offset(0, dt)), FinRaySimulation(epsilon=offset(0, dt))
    basis = dense.fluid.poisson._spectral
    if basis.fold is None:
        raise SystemExit("the default grid's spectral direction is not folded: nothing to compare")
    dense.fluid.poisson._spectral = dataclasses.replace(basis, fold=None)
    sides = {"folded": [folded, 0, []], "dense": [dense, 0, []]}

    def run(name: str, steps: int) -> float:
        side = sides[name]
        start = time.process_time()
        for _ in range(steps):
            side[1] += 1
            side[0].step(offset(side[1], dt))
        return (time.process_time() - start) / steps

    for name in sides:
        run(name, 20)  # warm-up: kernels compiled, caches filled
    for b in range(args.blocks):  # alternate which side goes first
        for name in (("folded", "dense") if b % 2 == 0 else ("dense", "folded")):
            sides[name][2].append(run(name, args.block))
    f, d = np.array(sides["folded"][2]), np.array(sides["dense"][2])
    thrust = [s[0].step(offset(s[1] + 1, dt)).thrust for s in sides.values()]
    result = {
        "meta": {"cpu": cpu_summary(), "command": "python benchmarks/fsi_parts.py", "load_average": os.getloadavg(),
                 "git_commit": git_commit(),
                 "blocks": args.blocks, "block_steps": args.block},
        "fold": {
            "folded_ms_per_step_median": 1e3 * float(np.median(f)),
            "dense_ms_per_step_median": 1e3 * float(np.median(d)),
            "paired_ratio_median": float(np.median(f / d)),
            "paired_ratio_quartiles": [float(q) for q in np.quantile(f / d, [0.25, 0.75])],
            # the same flow on both sides to round-off (the thrust of the next step)
            "next_step_thrust": {"folded": thrust[0], "dense": thrust[1]},
        },
        "cfl": cfl_check(folded, args.blocks),
    }
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "fsi_parts.json").write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
